"""The machinery every stage shares: entry point, run folder, per-scene resume,
manifests.

Layout under the output root ``paths.out``::

    scenes/<scene_id>/...              per-scene artifacts of every stage
    scenes/<scene_id>/_manifest.json   per-scene record, one entry per stage
    stages/<stage>/_manifest.json      the stage's manifest, written last
    logs/<job>/                        Hydra's config copy and log of each run

A scene's entry for a stage holds the stage's config hash, the hashes of the
inputs it read and the names of the outputs it wrote. A scene whose entry
matches the current config and inputs, and whose outputs exist, is skipped;
``force=true`` redoes it. Because the entry is written after the outputs, a
killed stage resumes at the first unfinished scene.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from omegaconf import DictConfig, OmegaConf

from dpm_core.scene import Mesh, dump_scene, load_scene
from . import artifacts, config
from .errors import UserError, exit_on_user_error

CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")


def entry_point(run: Callable[[DictConfig], Any]) -> Callable[[], Any]:
    """Wrap a stage's ``run(cfg)`` as its Hydra command-line entry point: the config is
    validated once (:func:`.config.validate`) before ``run`` sees it, and bad input of any
    kind ends in one line on stderr and exit code 2."""
    import hydra

    register_configs()

    @hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
    @functools.wraps(run)
    def main(cfg: DictConfig) -> None:
        import warp as wp

        wp.config.log_level = wp.LOG_WARNING  # no greeting or per-module compile chatter in stage logs
        with exit_on_user_error():
            run(config.validate(cfg))

    return main


def register_configs() -> None:
    """The groups' defaults (dataclasses) and the ``dpm_pid`` / ``dpm_logs`` resolvers of the log folders."""
    config.register()
    if not OmegaConf.has_resolver("dpm_pid"):
        OmegaConf.register_new_resolver("dpm_pid", lambda: os.getpid())
    if not OmegaConf.has_resolver("dpm_logs"):
        OmegaConf.register_new_resolver("dpm_logs", _log_root)


def _log_root(out: str) -> str:
    """``<paths.out>/logs``, where Hydra puts each run's folder. Hydra makes that folder before any
    stage code runs, so a ``paths.out`` that is a file is reported here, in one line (exit 2),
    not as Hydra's NotADirectoryError."""
    with exit_on_user_error():   # SystemExit passes through Hydra's handler of exceptions
        return str(out_folder(out) / "logs")


def out_folder(out) -> Path:
    """``paths.out`` as an absolute path; a UserError if it exists and is not a folder."""
    p = Path(str(out)).expanduser().resolve()
    if p.exists() and not p.is_dir():
        raise UserError(f"paths.out: {p} exists and is not a folder")
    return p


def stage_device(cfg: DictConfig) -> str:
    """``cfg.device`` resolved (auto -> cuda if present); a bad value is a user error."""
    from dpm_core.device import resolve_device

    try:
        return resolve_device(cfg.device)
    except ValueError as e:
        raise UserError(str(e)) from None


def scene_ids(out: Path) -> list[str]:
    """Scene folders of the run: every ``scenes/<id>/`` with a ``scene.yaml``. A folder whose
    manifest records a scene but whose ``scene.yaml`` is gone is an error, not a silent skip."""
    root = out / "scenes"
    if not root.is_dir():
        return []
    ids = []
    for d in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if (d / "scene.yaml").is_file():
            ids.append(d.name)
        elif "scenes" in (artifacts.read_json(d / "_manifest.json") or {}):
            raise UserError(f"{d / 'scene.yaml'}: missing, but {d / '_manifest.json'} records the scene "
                            f"(rerun the scenes stage, or delete the folder)")
    return ids


def derive_seed(*parts: object) -> int:
    """A 31-bit seed from any parts (base seed, scene id, role, index): stable
    across runs and machines, and different for every distinct tuple."""
    digest = hashlib.sha256(repr(tuple(str(p) for p in parts)).encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def import_user_scene(out: Path, src: Path, params: dict | None = None,
                      lenient: bool = False) -> tuple[str, list[str]]:
    """Copy a user scene file (validated), its meshes and bump textures into ``out/scenes/<stem>/``.

    Returns ``(scene_id, written files)``. Files are rewritten only when their
    bytes change, so downstream input hashes stay put on a rerun. A Mitsuba 3 XML file is
    imported (``params``: its ``$name`` overrides; ``lenient``: skip unsupported elements with a
    warning) into the project's YAML with its meshes baked into PLY files.
    """
    scene_id = src.stem
    out_dir = out / "scenes" / scene_id
    if src.suffix.lower() == ".xml":
        from dpm_core.scene.mitsuba import load_mitsuba, write_imported

        ms = load_mitsuba(src, params=dict(params or {}), lenient=lenient)  # everything checked first
        for w in ms.warnings:
            log("scenes", f"warning: {w}")
        return scene_id, write_imported(ms, out_dir)
    scene = load_scene(src)  # validates: errors name the file and the key path
    outputs, shapes = ["scene.yaml"], []
    def copy(rel: str, name: str) -> str:
        data = (Path(scene.root) / rel).read_bytes()
        if not (out_dir / name).is_file() or (out_dir / name).read_bytes() != data:
            with artifacts.atomic_path(out_dir / name) as tmp:
                tmp.write_bytes(data)
        outputs.append(name)
        return name

    for i, s in enumerate(scene.shapes):
        if isinstance(s, Mesh):
            s = dataclasses.replace(s, file=copy(s.file, f"meshes/{i:03d}_{Path(s.file).name}"))
        if getattr(s, "bump_map", None) is not None:  # a bitmap bump map's texture, beside the meshes
            name = copy(s.bump_map.file, f"textures/{i:03d}_{Path(s.bump_map.file).name}")
            s = dataclasses.replace(s, bump_map=dataclasses.replace(s.bump_map, file=name))
        shapes.append(s)
    text = dump_scene(dataclasses.replace(scene, shapes=tuple(shapes)))
    target = out_dir / "scene.yaml"
    if not target.is_file() or target.read_text() != text:
        artifacts.write_text_atomic(target, text)
    return scene_id, outputs


def user_scene_options(cfg: DictConfig) -> dict:
    """``scenes.params`` and ``scenes.lenient``, the import options of a Mitsuba XML user file."""
    return {"params": OmegaConf.to_container(cfg.scenes.params, resolve=True) or {},
            "lenient": bool(cfg.scenes.lenient)}


def user_scene_hashed(cfg: DictConfig, src: Path) -> dict:
    """What decides the ``scenes`` stage's output for a user file."""
    return {"file": str(src), **(user_scene_options(cfg) if src.suffix.lower() == ".xml" else {})}


def select_scenes(stage: "Stage") -> list[str]:
    """The scene ids this job works on: the user file's (imported on the fly,
    so any stage can start from ``scenes.file=...``), or this shard of the
    scenes already in the run folder."""
    if stage.cfg.scenes.file is not None:
        src = Path(str(stage.cfg.scenes.file)).expanduser().resolve()
        scene_id, outputs = import_user_scene(stage.out, src, **user_scene_options(stage.cfg))
        if stage.name != "scenes":  # the scenes stage records its own run
            Stage("scenes", stage.cfg, user_scene_hashed(stage.cfg, src)).record_scene(
                scene_id, {"source": src}, outputs, 0.0)
        return [scene_id]
    ids = select_shard(scene_ids(stage.out), stage.cfg)
    if not ids:
        raise UserError(f"{stage.out / 'scenes'}: no scenes to work on (run the scenes stage first, "
                        f"or pass scenes.file=...)")
    return ids


def for_each_scene(stage: "Stage", inputs: Callable[[Path], dict[str, Path]],
                   work: Callable[[str, Path], tuple[list[str], dict]]) -> tuple[int, int]:
    """Run ``work(scene_id, scene_dir) -> (outputs, extra)`` on every selected
    scene whose record is not current; record each one as it finishes.
    Returns ``(done, skipped)``."""
    done = skipped = 0
    for sid in select_scenes(stage):
        d = stage.scene_dir(sid)
        inp = inputs(d)
        for key, p in inp.items():
            if not p.exists():
                raise UserError(f"{p}: missing input '{key}' of stage {stage.name} (run the earlier stages first)")
        verify_inputs(stage, sid, inp)
        if stage.scene_done(sid, inp):
            stage.skipped(sid)
            skipped += 1
            continue
        t0 = time.time()
        outputs, extra = work(sid, d)
        stage.record_scene(sid, inp, outputs, time.time() - t0, **extra)
        done += 1
    return done, skipped


def verify_inputs(stage: "Stage", scene_id: str, inputs: dict[str, Path]) -> None:
    """Every input that an earlier stage wrote must still be what it wrote: a truncated,
    bit-flipped or replaced file is an error naming it, never silently used."""
    d = stage.scene_dir(scene_id)
    records = artifacts.read_json(d / "_manifest.json") or {}
    for p in inputs.values():
        try:
            rel = str(p.resolve().relative_to(d.resolve()))
        except ValueError:
            continue  # outside the scene folder (a user's source file)
        for producer, rec in records.items():
            outputs = rec.get("outputs") if isinstance(rec, dict) else None
            if producer != stage.name and isinstance(outputs, dict) and rel in outputs:
                if artifacts.file_digest(p) != outputs[rel]:
                    raise UserError(f"{p}: changed since stage {producer} wrote it (damaged or edited); "
                                    f"rerun {producer} (with force=true to redo it)")


def select_shard(items: list, cfg: DictConfig) -> list:
    """The items of this job's shard: ``items[i]`` with ``i % num_shards == shard``."""
    shard, n = cfg.scenes.shard, int(cfg.scenes.num_shards)
    if shard is None:
        return list(items)
    if not 0 <= int(shard) < n:
        raise UserError(f"scenes.shard: must be in [0, scenes.num_shards={n}), got {shard}")
    return [x for i, x in enumerate(items) if i % n == int(shard)]


@dataclass
class Stage:
    """One stage's run: the folder, the config slice that decides its outputs,
    and the bookkeeping for resume and manifests."""

    name: str
    cfg: DictConfig
    hashed: dict  # the config values that determine this stage's outputs
    out: Path = field(init=False)
    config_hash: str = field(init=False)
    device: str = "cpu"
    _t0: float = field(default_factory=time.time)
    _scenes: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.out = out_folder(self.cfg.paths.out)
        self.config_hash = artifacts.config_hash(self.hashed)
        removed = artifacts.clean_temporaries(self.out)
        if removed:
            log(self.name, f"removed {len(removed)} temporary file(s) of killed runs")

    @property
    def force(self) -> bool:
        return bool(self.cfg.force)

    @property
    def stage_dir(self) -> Path:
        return self.out / "stages" / self.name

    def scene_dir(self, scene_id: str) -> Path:
        return self.out / "scenes" / scene_id

    # ------------------------------------------------------------- per scene
    def scene_done(self, scene_id: str, inputs: dict[str, Path]) -> bool:
        """True if this scene's outputs for this stage are current: the record matches the
        config and the inputs' hashes, and every output has the size and hash recorded when it
        was written (a truncated, bit-flipped, replaced or deleted output means redo)."""
        if self.force:
            return False
        d = self.scene_dir(scene_id)
        rec = (artifacts.read_json(d / "_manifest.json") or {}).get(self.name)
        if not rec or rec.get("config_hash") != self.config_hash or not rec.get("complete", True):
            return False
        if rec.get("inputs") != {k: artifacts.file_hash(p) for k, p in inputs.items()}:
            return False
        outputs = rec.get("outputs")
        if not isinstance(outputs, dict):
            return False  # a record from before outputs were hashed
        bad = [o for o, digest in outputs.items() if artifacts.file_digest(d / o) != digest]
        if bad:
            log(self.name, f"{scene_id}: {', '.join(bad)} changed or missing since it was written; redoing")
            return False
        return True

    def record_scene(self, scene_id: str, inputs: dict[str, Path], outputs: list[str], wall_s: float,
                     **extra: Any) -> None:
        """Write this stage's entry in the scene's manifest (after its outputs), with the size
        and hash of every output, so a later run can tell an intact output from a damaged one."""
        d = self.scene_dir(scene_id)
        path = d / "_manifest.json"
        data = artifacts.read_json(path) or {}
        data[self.name] = {
            "config_hash": self.config_hash,
            "inputs": {k: artifacts.file_hash(p) for k, p in inputs.items()},
            "outputs": {o: artifacts.file_digest(d / o) for o in sorted(outputs)}, "device": self.device,
            "wall_s": round(wall_s, 4), **extra,
        }
        artifacts.write_json_atomic(path, data)
        self._scenes[scene_id] = data[self.name]

    def skipped(self, scene_id: str) -> None:
        rec = (artifacts.read_json(self.scene_dir(scene_id) / "_manifest.json") or {}).get(self.name, {})
        self._scenes[scene_id] = {**rec, "skipped": True}

    # ----------------------------------------------------------------- stage
    def manifest_name(self) -> str:
        shard = self.cfg.scenes.shard
        return "_manifest.json" if shard is None else f"_manifest.shard-{shard}-of-{self.cfg.scenes.num_shards}.json"

    def finish(self, **extra: Any) -> Path:
        """Write the stage manifest, last of all the stage's files."""
        manifest = {
            "stage": self.name,
            "config": OmegaConf.to_container(self.cfg, resolve=True),
            "config_hash": self.config_hash,
            "hashed_config": self.hashed,
            "inputs": {sid: rec.get("inputs", {}) for sid, rec in self._scenes.items()},
            "scenes": self._scenes,
            "code_version": artifacts.code_version(),
            "seed": int(self.cfg.seed),
            "device": self.device,
            "host": socket.gethostname(),
            "wall_s": round(time.time() - self._t0, 3),
            "argv": sys.argv,
            "packages": artifacts.package_versions(),
            **extra,
        }
        path = self.stage_dir / self.manifest_name()
        artifacts.write_json_atomic(path, manifest)
        return path


def log(stage: str, msg: str) -> None:
    print(f"[{stage}] {msg}", flush=True)
