"""Stage `trace` through the real CLI: artifacts, metadata, determinism."""

import pytest
import json

import numpy as np

from pipeline_helpers import run_cli
from dpm_core.io.exr import read_exr
from dpm_core.io.photons import read_photons
from mirror_caustic import POWER, RHO
from test_gt_stage import MIRROR_SCENE, _scene_file

pytestmark = pytest.mark.integration  # runs the real CLI in subprocesses

ARGS = ("stages=[trace]", "device=cpu", "trace.sets.train.paths=3000", "trace.sets.train.seeds=2",
        "trace.sets.eval.paths=5000", "trace.sets.eval.seeds=1", "trace.chunk_paths=1024")


def _square_form_factor(half: float, c: float) -> float:
    """Fraction of a small Lambertian emitter's flux reaching a parallel square of half-width
    ``half`` centred at distance ``c`` (point-to-rectangle form factor, four corner terms)."""
    X = half / c
    s = np.sqrt(1 + X * X)
    return 4 * (1 / (2 * np.pi)) * 2 * (X / s) * np.arctan(X / s)


def test_trace_writes_gbuffer_previews_and_photon_sets(tmp_path):
    src = _scene_file(tmp_path)
    out = tmp_path / "a"
    run_cli("pipeline.run", f"scenes.file={src}", f"paths.out={out}", *ARGS)
    d = out / "scenes" / "mirror_closed_form"
    layers, header = read_exr(d / "gbuffer.exr", ["position.XYZ", "normal.XYZ", "albedo.RGB", "mask.Y"])
    H, W = MIRROR_SCENE["camera"]["height"], MIRROR_SCENE["camera"]["width"]
    assert layers["position.XYZ"].shape == (H, W, 3) and layers["mask.Y"].shape == (H, W)
    np.testing.assert_allclose(layers["normal.XYZ"].reshape(-1, 3), [[0, 1, 0]] * (H * W), atol=1e-6)
    assert (d / "preview.png").stat().st_size > 0
    rec = json.loads((d / "_manifest.json").read_text())["trace"]
    files = rec["photon_sets"]
    assert len(files["train"]) == 2 and len(files["eval"]) == 1
    for role, paths in (("train", 3000), ("eval", 5000)):
        for name in files[role]:
            assert name.startswith(f"photons/{paths}_")
            ps = read_photons(d / name)
            assert ps.n_emitted == paths and ps.scene_hash == rec["scene_hash"]
            assert len(ps) == rec["stored_photons"][name]
            # Light-specular photons only: every path went light -> mirror -> floor.
            np.testing.assert_allclose(ps.position[:, 1], 0.0, atol=1e-4)
            assert (ps.wi[:, 1] > 0).all()
            first_hit = np.isclose(ps.flux, POWER * RHO, rtol=1e-5).all(1)
            assert first_hit.mean() > 0.99
            # A path stores a photon iff its cosine-lobe direction, mirrored, reaches the 20 m
            # floor: seen from the mirrored light (height 3) that is the point-to-square form factor.
            frac = first_hit.sum() / paths
            want = _square_form_factor(half=10.0, c=2 * 2.0 - 1.0)
            sigma = np.sqrt(want * (1 - want) / paths)
            assert abs(frac - want) < 4 * sigma + 0.005, (frac, want)   # 0.005: the light's own size
    assert len(set(files["train"])) == 2   # each set has its own seed


def test_trace_same_seed_same_bytes(tmp_path):
    src = _scene_file(tmp_path)
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    run_cli("pipeline.run", f"scenes.file={src}", f"paths.out={a}", *ARGS)
    run_cli("pipeline.run", f"scenes.file={src}", f"paths.out={b}", *ARGS)
    run_cli("pipeline.run", f"scenes.file={src}", f"paths.out={c}", *ARGS, "seed=1")
    da, db, dc = (x / "scenes" / "mirror_closed_form" for x in (a, b, c))
    fa = sorted(p.relative_to(da) for p in (da / "photons").iterdir())
    assert fa == sorted(p.relative_to(db) for p in (db / "photons").iterdir())
    for f in fa:
        assert (da / f).read_bytes() == (db / f).read_bytes()
    assert (da / "gbuffer.exr").read_bytes() == (db / "gbuffer.exr").read_bytes()
    assert set(fa).isdisjoint(p.relative_to(dc) for p in (dc / "photons").iterdir())
    # A rerun is a no-op.
    again = run_cli("pipeline.run", f"scenes.file={src}", f"paths.out={a}", *ARGS)
    assert "0 traced, 1 up to date" in again.stdout


def test_bad_device_is_a_one_line_error(tmp_path):
    import warp as wp

    src = _scene_file(tmp_path)
    proc = run_cli("pipeline.trace", f"scenes.file={src}", f"paths.out={tmp_path}", "device=tpu", check=False)
    assert proc.returncode == 2 and "device: expected auto, cpu or cuda[:N], got 'tpu'" in proc.stderr
    wp.init()
    if wp.get_cuda_device_count() == 0:   # the CI machines: asking for a GPU must not fall back silently
        proc = run_cli("pipeline.trace", f"scenes.file={src}", f"paths.out={tmp_path}", "device=cuda", check=False)
        assert proc.returncode == 2 and "'cuda' requested but no CUDA device is visible" in proc.stderr
    proc = run_cli("pipeline.trace", f"scenes.file={src}", f"paths.out={tmp_path}", "photons.max_stored=0",
                   check=False)
    assert proc.returncode == 2 and "photons.max_stored: must be in [1, 64], got 0" in proc.stderr
