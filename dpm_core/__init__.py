"""dpm_core: the density-estimation library behind the DPM pipeline.

Pure computation over arrays and dataclasses: the scene model, Warp kernels for
tracing and gathering, classical and progressive density estimators, and the
network. Nothing in here reads a Hydra config or knows the run-folder layout.
"""

__version__ = "0.1.0"
