"""Digests of the pipeline's artifacts, to show that a refactor changed no byte of them.

Runs the smoke experiment and every scene of ``data/scenes/`` (at the smoke experiment's sizes)
through ``trace`` and ``gt`` on the CPU into a scratch folder, then prints one JSON object
``{relative path: sha256}`` for every photon file, G-buffer and ground-truth image. Run it on two
commits and compare::

    git worktree add /tmp/old <commit> && (cd /tmp/old && python tools/artifact_digests.py > /tmp/old.json)
    python tools/artifact_digests.py > /tmp/new.json && diff /tmp/old.json /tmp/new.json
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PATTERNS = ("*/photons/*.parquet", "*/gbuffer.exr", "*/gt.exr")


def run(args: list[str]) -> None:
    subprocess.run([sys.executable, "-m", "pipeline.run", *args], cwd=ROOT, check=True,
                   stdout=subprocess.DEVNULL)


def main() -> None:
    out = Path(tempfile.mkdtemp(prefix="dpm-digests-"))
    run(["experiment=smoke", "stages=[scenes,trace,gt]", f"paths.out={out}/smoke"])
    for f in sorted((ROOT / "data" / "scenes").glob("*.yaml")):
        run(["experiment=smoke", "stages=[trace,gt]", f"scenes.file={f}", f"paths.out={out}/user"])
    digests = {}
    for pattern in PATTERNS:
        for p in sorted(out.glob(f"*/scenes/{pattern}")):
            digests[str(p.relative_to(out))] = hashlib.sha256(p.read_bytes()).hexdigest()
    json.dump(dict(sorted(digests.items())), sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
