"""Export a Mitsuba 3 scene XML as the project's scene YAML plus PLY meshes and EXR textures.

    python -m pipeline.export_scene scene.xml out_dir/ [--param name=value ...] [--lenient]

Writes ``out_dir/scene.yaml``, ``out_dir/meshes/*.ply`` (world-space meshes baked by the
importer, with per-vertex u, v where a bump map needs them) and ``out_dir/textures/*.exr`` (bump
maps' height textures as Mitsuba reads them: sRGB-decoded unless raw, luminance), so what was understood can be read, edited and loaded with ``scenes.file=``.
Bad input: ``error: <one line>`` on stderr, exit 2, nothing written (the whole scene is
imported before the first file is written).
"""

from __future__ import annotations

import argparse
import logging
import sys

from dpm_core.scene.mitsuba import load_mitsuba, write_imported
from .errors import UserError, exit_on_user_error


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m pipeline.export_scene", description=__doc__.splitlines()[0])
    ap.add_argument("scene", help="Mitsuba 3 scene XML")
    ap.add_argument("out_dir", help="folder for scene.yaml and meshes/")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="override a <default name=...> of the scene (repeatable)")
    ap.add_argument("--lenient", action="store_true", help="skip unsupported elements with a warning")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s: %(message)s")
    with exit_on_user_error():
        params = {}
        for item in args.param:
            name, sep, value = item.partition("=")
            if not sep or not name:
                raise UserError(f"--param: expected NAME=VALUE, got {item!r}")
            params[name] = value
        ms = load_mitsuba(args.scene, params=params, lenient=args.lenient)
        written = write_imported(ms, args.out_dir)
        print(f"{args.scene}: {len(ms.scene.shapes)} shapes, {len(ms.scene.lights)} lights, "
              f"{len(ms.meshes)} meshes, {len(ms.textures)} textures, {len(ms.warnings)} warnings -> {args.out_dir} "
              f"({len(written)} files)", file=sys.stderr)


if __name__ == "__main__":
    main()
