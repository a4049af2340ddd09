"""A few malformed scenes through the real entry point (``python -m pipeline.scenes``): exit 2,
one ``error: `` line on stderr, no traceback, and a run folder that already holds a good
import of the same scene id left byte for byte as it was (the validation happens before
anything is written). The in-process fuzz suite covers the many other cases."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
TETRA_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
MESH_SHAPE = "- type: mesh\n  file: meshes/t.obj\n  scale: 0.3\n  translate: [0.0, 0.2, 0.0]\n"
BUMP_SHAPE = ("- type: quad\n  corner: [-0.5, 0.01, 0.5]\n  edge_u: [1.0, 0.0, 0.0]\n  edge_v: [0.0, 0.0, -1.0]\n"
              "  material: {type: mirror}\n  bump_map: {file: tex/h.png, scale: 0.1}\n")


def _scenes(src: Path, out: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "HYDRA_FULL_ERROR": "0"}
    return subprocess.run([sys.executable, "-m", "pipeline.scenes", f"scenes.file={src}", f"paths.out={out}"],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


def _snapshot(root: Path) -> dict[str, bytes]:
    # logs/ is Hydra's record of each invocation (its own issue): everything else must stay put.
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.relative_to(root).parts[0] != "logs"}


@pytest.fixture(scope="module")
def good_run(tmp_path_factory):
    """A valid scene with a mesh and a bitmap bump map (data/scenes/glass_ball.yaml plus a
    tetrahedron and a bumped mirror quad), imported once."""
    from PIL import Image

    base = tmp_path_factory.mktemp("good")
    src = base / "src"
    (src / "meshes").mkdir(parents=True)
    (src / "tex").mkdir()
    (src / "meshes" / "t.obj").write_text(TETRA_OBJ)
    Image.new("L", (4, 3), 128).save(src / "tex" / "h.png")
    text = (REPO / "data" / "scenes" / "glass_ball.yaml").read_text().replace("lights:",
                                                                             MESH_SHAPE + BUMP_SHAPE + "lights:")
    (src / "room.yaml").write_text(text)
    proc = _scenes(src / "room.yaml", base / "out")
    assert proc.returncode == 0, proc.stderr
    assert (base / "out" / "scenes" / "room" / "meshes" / "007_t.obj").is_file()
    copied = base / "out" / "scenes" / "room" / "textures" / "008_h.png"  # the texture travels with the scene
    assert copied.read_bytes() == (src / "tex" / "h.png").read_bytes()
    assert "file: textures/008_h.png" in (base / "out" / "scenes" / "room" / "scene.yaml").read_text()
    return base


@pytest.mark.parametrize("case,damage,expect", [
    ("mesh-index", lambda src: (src / "meshes" / "t.obj").write_text(TETRA_OBJ + "f 1 2 99\n"),
     "room.yaml: shapes[7].file: meshes/t.obj: face 4 index 99 out of range (1..4)"),
    ("duplicate-camera", lambda src: (src / "room.yaml").write_text(
        (src / "room.yaml").read_text() + "camera:\n  eye: [0.0, 1.0, 2.0]\n  look_at: [0.0, 0.0, 0.0]\n"),
     "room.yaml: camera: duplicate key at line"),
    ("power-1e300", lambda src: (src / "room.yaml").write_text(
        (src / "room.yaml").read_text().replace("power: [60.0, 60.0, 60.0]", "power: [1.0e+300, 60.0, 60.0]")),
     "room.yaml: lights[0].power: must be <= 1e+12 W per channel"),
    ("texture-garbage", lambda src: (src / "tex" / "h.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really"),
     "room.yaml: shapes[8].bump_map.file: tex/h.png: cannot decode PNG"),
    ("texture-missing", lambda src: (src / "tex" / "h.png").unlink(),
     "room.yaml: shapes[8].bump_map.file: texture file not found: 'tex/h.png'"),
])
def test_cli_bad_scene_leaves_the_run_folder_alone(tmp_path, good_run, case, damage, expect):
    shutil.copytree(good_run / "src", tmp_path / "src")
    shutil.copytree(good_run / "out", tmp_path / "out")
    before = _snapshot(tmp_path / "out")
    damage(tmp_path / "src")
    proc = _scenes(tmp_path / "src" / "room.yaml", tmp_path / "out")
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    err = proc.stderr.strip()
    assert "Traceback" not in proc.stderr and err.count("\n") == 0, err
    assert err.startswith("error: ") and expect in err, err
    assert _snapshot(tmp_path / "out") == before
