"""Artifact formats: Parquet photon files, EXR layers, atomic writes — real files."""

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dpm_core.photons import PhotonSet
from pipeline.artifacts import atomic_path, config_hash, write_text_atomic
from dpm_core.errors import ArtifactError
from dpm_core.io.exr import read_exr, write_exr
from dpm_core.io.photons import PhotonWriter, iter_photons, read_photons, write_photons


def _photons(n, n_emitted=1000, seed=1):
    rng = np.random.default_rng(seed)
    a = lambda: rng.standard_normal((n, 3)).astype(np.float32)  # noqa: E731
    return PhotonSet(a(), a(), np.abs(a()), a(), n_emitted, seed, "h")


def test_photon_round_trip_streamed(tmp_path):
    chunks = [_photons(n, seed=i) for i, n in enumerate([7, 0, 13])]
    with PhotonWriter(tmp_path / "p.parquet", n_emitted=3000, seed=5, scene_hash="abc", row_group_size=4) as w:
        for c in chunks:
            w.write(c)
    got = read_photons(tmp_path / "p.parquet")
    want = PhotonSet.concatenate(chunks)
    assert got.n_emitted == 3000 and got.seed == 5 and got.scene_hash == "abc"
    for c in ("position", "wi", "flux", "normal"):
        np.testing.assert_array_equal(getattr(got, c), getattr(want, c))
    batches = list(iter_photons(tmp_path / "p.parquet", batch_rows=5))
    assert sum(len(b) for b in batches) == 20 and all(b.n_emitted == 3000 for b in batches)
    np.testing.assert_array_equal(np.concatenate([b.flux for b in batches]), want.flux)


def test_empty_photon_set_keeps_n_emitted(tmp_path):
    write_photons(tmp_path / "e.parquet", PhotonSet.empty(n_emitted=12345))
    got = read_photons(tmp_path / "e.parquet")
    assert len(got) == 0 and got.n_emitted == 12345


def test_corrupt_photon_file_is_one_clear_error(tmp_path):
    p = tmp_path / "p.parquet"
    write_photons(p, _photons(100))
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(ArtifactError, match=f"{p}: not a readable Parquet photon file"):
        read_photons(p)
    p.write_bytes(b"garbage")
    with pytest.raises(ArtifactError, match="not a readable Parquet photon file"):
        read_photons(p)


def test_foreign_parquet_and_nan_rejected(tmp_path):
    p = tmp_path / "other.parquet"
    pq.write_table(pa.table({"x": [1.0, 2.0]}), p)
    with pytest.raises(ArtifactError, match="metadata.format: expected 'dpm-photons/1'"):
        read_photons(p)
    bad = _photons(10)
    bad.flux[3, 1] = np.nan
    with pytest.raises(ArtifactError, match="column flux: non-finite values; the photon set is not written"):
        write_photons(tmp_path / "nan.parquet", bad)
    assert not (tmp_path / "nan.parquet").exists()
    write_photons(tmp_path / "nan.parquet", _photons(10))   # a NaN made elsewhere is refused on reading
    t = pq.read_table(tmp_path / "nan.parquet")
    flux = t.column("flux").combine_chunks().flatten().to_numpy().copy()
    flux[4] = np.nan
    t = t.set_column(t.schema.get_field_index("flux"), t.schema.field("flux"),
                     pa.FixedSizeListArray.from_arrays(pa.array(flux), 3))
    pq.write_table(t, tmp_path / "nan.parquet")
    with pytest.raises(ArtifactError, match="column flux: non-finite"):
        read_photons(tmp_path / "nan.parquet")


def test_exr_layers_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    pos = rng.standard_normal((6, 5, 3)).astype(np.float32)
    mask = (rng.random((6, 5)) > 0.5).astype(np.float32)
    hdr = (10.0 ** rng.uniform(-20, 20, (6, 5, 3))).astype(np.float32)   # HDR over 40 decades
    write_exr(tmp_path / "g.exr", {"position.XYZ": pos[:, :, ::-1], "mask.Y": mask, "RGB": hdr},
              {"n_emitted": "123456789012"})
    layers, header = read_exr(tmp_path / "g.exr", ["position.XYZ", "mask.Y", "RGB"])
    # A strided (reversed) view was written correctly.
    np.testing.assert_array_equal(layers["position.XYZ"], pos[:, :, ::-1])
    np.testing.assert_array_equal(layers["mask.Y"], mask)
    np.testing.assert_array_equal(layers["RGB"], hdr)
    assert int(header["n_emitted"]) == 123456789012


def test_exr_errors_name_file_and_channel(tmp_path):
    img = np.ones((4, 4, 3), np.float32)
    img[1, 2, 0] = np.nan
    with pytest.raises(ArtifactError, match=r"n.exr: RGB: 1 non-finite values; not written"):
        write_exr(tmp_path / "n.exr", {"RGB": img})
    assert not (tmp_path / "n.exr").exists()
    import OpenEXR  # a NaN image made elsewhere is refused on reading

    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                      {c: np.ascontiguousarray(img[..., i]) for i, c in enumerate("RGB")}) as f:
        f.write(str(tmp_path / "n.exr"))
    with pytest.raises(ArtifactError, match=r"n.exr: channel R: 1 non-finite values"):
        read_exr(tmp_path / "n.exr", ["RGB"])
    with pytest.raises(ArtifactError, match=r"n.exr: channel albedo.R: missing"):
        read_exr(tmp_path / "n.exr", ["albedo.RGB"])
    (tmp_path / "x.exr").write_bytes(b"not an exr")
    with pytest.raises(ArtifactError, match=r"x.exr: cannot read EXR"):
        read_exr(tmp_path / "x.exr", ["RGB"])


def test_atomic_write_leaves_old_file_on_failure(tmp_path):
    p = tmp_path / "a.txt"
    write_text_atomic(p, "old")
    with pytest.raises(RuntimeError):
        with atomic_path(p) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert p.read_text() == "old"
    assert [x.name for x in tmp_path.iterdir()] == ["a.txt"]


def test_config_hash_ignores_key_order():
    assert config_hash({"a": 1, "b": [1, 2]}) == config_hash({"b": [1, 2], "a": 1})
    assert config_hash({"a": 1}) != config_hash({"a": 2})
