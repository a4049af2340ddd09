"""File formats of the pipeline's artifacts, readable from a notebook with ``dpm_core`` alone.

* :mod:`.exr` -- G-buffer and ground-truth images (OpenEXR, named layers);
* :mod:`.photons` -- photon sets (Parquet, one row per photon);
* :mod:`.atomic` -- the write-to-temporary-then-rename every writer uses.

Scene files (YAML) and meshes (OBJ/PLY) are read by :mod:`dpm_core.scene`. Readers validate
what they read and raise :class:`dpm_core.errors.ArtifactError` naming the file and the field.
"""

from .atomic import atomic_path, write_text_atomic
from .exr import read_exr, write_exr
from .photons import PhotonWriter, iter_photons, read_photons, write_photons

__all__ = ["atomic_path", "write_text_atomic", "read_exr", "write_exr", "PhotonWriter",
           "iter_photons", "read_photons", "write_photons"]
