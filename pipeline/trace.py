"""Stage ``trace``: per scene, the camera G-buffer and the light-specular photon sets.

Reads ``scenes/<id>/scene.yaml``; writes ``gbuffer.exr`` (layers position.XYZ,
normal.XYZ, albedo.RGB, mask.Y), ``preview.png`` (albedo | normals) and one
``photons/<paths>_<seed>.parquet`` per configured set (``trace.sets``: each
role -- train, eval -- gets ``seeds`` independent sets of ``paths`` emitted
paths). The scene's manifest entry lists the files of each role; later stages
read that list rather than globbing. Usage::

    python -m pipeline.trace trace.sets.eval.paths=800000 device=cuda
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from dpm_core.io import PhotonWriter, write_exr
from dpm_core.render import build_device_scene, gbuffer_preview, iter_photon_chunks, render_gbuffer
from dpm_core.scene import load_scene
from .config import path_settings
from .images import write_png
from .stage import Stage, derive_seed, entry_point, for_each_scene, log, stage_device

NAME = "trace"


def photon_sets(cfg: DictConfig) -> list[tuple[str, int, int]]:
    """``(role, paths, k)`` for every photon set a scene gets."""
    out = []
    for role, spec in cfg.trace.sets.items():
        out += [(str(role), int(spec.paths), k) for k in range(int(spec.seeds))]
    return out


def run(cfg: DictConfig) -> None:
    device = stage_device(cfg)
    t = cfg.trace
    path_kw = path_settings(cfg)
    sets = photon_sets(cfg)
    hashed = {"trace": {**OmegaConf.to_container(t, resolve=True), **path_kw}, "seed": int(cfg.seed),
              "device": device}
    stage = Stage(NAME, cfg, hashed, device=device)

    def work(scene_id: str, d: Path) -> tuple[list[str], dict]:
        dscene = build_device_scene(load_scene(d / "scene.yaml"), device)
        h = dscene.scene_hash
        gb = render_gbuffer(dscene, max_depth=int(t.camera_depth))
        write_exr(d / "gbuffer.exr", {"position.XYZ": gb.position, "normal.XYZ": gb.normal,
                                      "albedo.RGB": gb.albedo, "mask.Y": gb.mask},
                  {"scene_hash": h, "camera_depth": int(t.camera_depth)})
        write_png(d / "preview.png", gbuffer_preview(gb))
        outputs = ["gbuffer.exr", "preview.png"]
        files: dict[str, list[str]] = {}
        stored: dict[str, int] = {}
        for role, paths, k in sets:
            seed = derive_seed(cfg.seed, scene_id, NAME, role, k)
            name = f"photons/{paths}_{seed}.parquet"
            with PhotonWriter(d / name, n_emitted=paths, seed=seed, scene_hash=h) as w:
                for chunk in iter_photon_chunks(dscene, paths, seed, chunk_paths=int(t.chunk_paths), **path_kw):
                    w.write(chunk)
            files.setdefault(role, []).append(name)
            stored[name] = w.rows
            outputs.append(name)
        log(NAME, f"{scene_id}: {int(gb.mask.sum())} shading points, "
                  + ", ".join(f"{n}: {c} photons" for n, c in stored.items()))
        return outputs, {"scene_hash": h, "photon_sets": files, "stored_photons": stored}

    done, skipped = for_each_scene(stage, lambda d: {"scene": d / "scene.yaml"}, work)
    stage.finish()
    log(NAME, f"{done} traced, {skipped} up to date -> {stage.out / 'scenes'}")


main = entry_point(run)

if __name__ == "__main__":
    main()
