"""Stage `scenes` through its real Hydra entry point: errors, resume, skip, force, fan-out."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from pipeline_helpers import ROOT, run_cli
from scene.test_scene_file import OBJ, ROOT_SCENE

pytestmark = pytest.mark.integration  # runs the real CLI in subprocesses


def _files(root: Path) -> dict[str, bytes]:
    """Every final (non-hidden, non-manifest, non-log) file under root, by relative path."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.relative_to(root).parts[0] != "logs"
            and not any(part.startswith((".", "_")) for part in p.relative_to(root).parts)}


@pytest.mark.parametrize("edit,message", [
    (lambda d: d["shapes"][1].update(radius=-1), "shapes[1].radius: must be > 0, got -1"),
    (lambda d: d["shapes"][1].update(radius=[1]), "shapes[1].radius: expected a number"),
    (lambda d: d["shapes"][1].update(radius=".nan"), None),
    (lambda d: d["shapes"][0]["material"].update(albedo=[2, 0, 0]), "shapes[0].material.albedo: must be in [0, 1]"),
    (lambda d: d["shapes"][1]["material"].update(ior=0.9), "shapes[1].material.ior: must be > 1, got 0.9"),
    (lambda d: d["camera"].update(lens="fisheye"), "camera.lens: unknown key"),
    (lambda d: d["shapes"].append({"type": "mesh", "file": "nope.obj"}), "shapes[2].file: mesh file not found"),
    (lambda d: d["shapes"].append({"type": "mesh", "file": "../../etc/x.obj"}), "shapes[2].file: must be a path inside"),
])
def test_cli_rejects_bad_scene(tmp_path, edit, message):
    d = yaml.safe_load(yaml.safe_dump(ROOT_SCENE))
    edit(d)
    text = yaml.safe_dump(d)
    if message is None:  # a real NaN in the file, as YAML spells it
        text = text.replace("'.nan'", ".nan")
        message = "shapes[1].radius: must be finite, got nan"
    src = tmp_path / "bad_scene.yaml"
    src.write_text(text)
    out = tmp_path / "run"
    proc = run_cli("pipeline.scenes", f"scenes.file={src}", f"paths.out={out}", check=False)
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip()
    assert "Traceback" not in err
    assert err.count("\n") == 0, err          # one line
    assert f"{src}: {message}" in err
    assert not (out / "scenes").exists()      # nothing written


def test_cli_rejects_bad_config(tmp_path):
    proc = run_cli("pipeline.scenes", "procedural.count=0", f"paths.out={tmp_path}", check=False)
    assert proc.returncode == 2 and "procedural.count: must be in [1, 1e+07], got 0" in proc.stderr
    proc = run_cli("pipeline.scenes", "scenes.shard=5", "scenes.num_shards=2", f"paths.out={tmp_path}", check=False)
    assert proc.returncode == 2 and "scenes.shard: must be in [0, scenes.num_shards=2), got 5" in proc.stderr
    proc = run_cli("pipeline.scenes", "procedural.max_shapes=0", f"paths.out={tmp_path}", check=False)
    assert proc.returncode == 2 and "min_shapes/max_shapes" in proc.stderr


def test_user_scene_with_mesh_is_self_contained(tmp_path):
    src_dir = tmp_path / "src"
    src_dir.mkdir()
    (src_dir / "quad.obj").write_text(OBJ)
    d = yaml.safe_load(yaml.safe_dump(ROOT_SCENE))
    d["shapes"].append({"type": "mesh", "file": "quad.obj", "scale": 0.5})
    (src_dir / "my_scene.yaml").write_text(yaml.safe_dump(d))
    out = tmp_path / "run"
    run_cli("pipeline.scenes", f"scenes.file={src_dir / 'my_scene.yaml'}", f"paths.out={out}")
    from dpm_core.scene import load_scene
    s = load_scene(out / "scenes" / "my_scene" / "scene.yaml")   # meshes resolve inside the run folder
    assert s.shapes[2].file.startswith("meshes/")
    assert (out / "scenes" / "my_scene" / s.shapes[2].file).read_text() == OBJ
    assert (out / "stages" / "scenes" / "_manifest.json").exists()


def test_manifest_skip_and_force(tmp_path):
    args = ("procedural.count=3", f"paths.out={tmp_path}")
    first = run_cli("pipeline.scenes", *args)
    assert "3 written, 0 up to date" in first.stdout
    scene = tmp_path / "scenes" / "p0_00001" / "scene.yaml"
    mtime = scene.stat().st_mtime_ns
    second = run_cli("pipeline.scenes", *args)
    assert "0 written, 3 up to date" in second.stdout
    assert scene.stat().st_mtime_ns == mtime
    forced = run_cli("pipeline.scenes", *args, "force=true")
    assert "3 written" in forced.stdout
    assert scene.stat().st_mtime_ns != mtime
    # A config change that alters the scenes redoes them; the manifest says why it is current.
    changed = run_cli("pipeline.scenes", *args, "procedural.p_bump=0.1")
    assert "3 written" in changed.stdout
    m = json.loads((tmp_path / "stages" / "scenes" / "_manifest.json").read_text())
    for key in ("stage", "config", "config_hash", "inputs", "code_version", "seed", "device", "wall_s", "packages"):
        assert key in m
    assert m["config"]["procedural"]["p_bump"] == 0.1
    # A scene whose file was deleted is redone on the next run.
    scene.unlink()
    again = run_cli("pipeline.scenes", *args, "procedural.p_bump=0.1")
    assert "1 written, 2 up to date" in again.stdout


def test_killed_stage_resumes_to_identical_files(tmp_path):
    n = 400
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    cmd = [sys.executable, "-m", "pipeline.scenes", f"procedural.count={n}", f"paths.out={killed}"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(list((killed / "scenes").glob("*/_manifest.json"))) < 20:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    done = len(list((killed / "scenes").glob("*/_manifest.json")))
    assert 20 <= done < n, "the stage was not killed mid-way"
    assert not (killed / "stages" / "scenes" / "_manifest.json").exists()
    resumed = run_cli("pipeline.scenes", f"procedural.count={n}", f"paths.out={killed}")
    assert f"{n - done} written, {done} up to date" in resumed.stdout
    run_cli("pipeline.scenes", f"procedural.count={n}", f"paths.out={clean}")
    assert _files(killed) == _files(clean)


def test_submitit_local_fan_out(tmp_path):
    run_cli("pipeline.scenes", "-m", "hydra/launcher=local", "procedural.count=4", "scenes.num_shards=2",
            "scenes.shard=range(0,2)", f"paths.out={tmp_path}")
    got = sorted(p.name for p in (tmp_path / "scenes").iterdir())
    assert got == [f"p0_{i:05d}" for i in range(4)]
    shards = sorted(p.name for p in (tmp_path / "stages" / "scenes").glob("_manifest.shard-*"))
    assert shards == ["_manifest.shard-0-of-2.json", "_manifest.shard-1-of-2.json"]
    for i, name in enumerate(shards):
        m = json.loads((tmp_path / "stages" / "scenes" / name).read_text())
        assert sorted(m["scenes"]) == [f"p0_{j:05d}" for j in range(4) if j % 2 == i]
    # The same scenes as one unsharded job would write.
    one = tmp_path / "one"
    run_cli("pipeline.scenes", "procedural.count=4", f"paths.out={one}")
    assert _files(one / "scenes") == _files(tmp_path / "scenes")
