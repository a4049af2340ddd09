"""Artifacts: atomic writes, content hashes and manifests.

Every file a stage produces is written to a temporary name in the destination
folder and renamed into place, so a killed job never leaves a half-written file
under a final name. Manifests are JSON and are written last.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

from dpm_core.io.atomic import atomic_path, write_text_atomic  # noqa: F401  (re-exported for stages)

_PACKAGES = ("warp-lang", "torch", "numpy", "pyarrow", "hydra-core", "omegaconf", "OpenEXR", "PyYAML")


def write_json_atomic(path: str | os.PathLike, data: Any) -> None:
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True, default=str) + "\n")


def read_json(path: str | os.PathLike) -> dict | None:
    """The JSON object at ``path``, or None if it is missing or unreadable
    (a manifest that cannot be read is treated as absent: the work is redone)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def file_hash(path: str | os.PathLike, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()[:16]


def config_hash(data: Any) -> str:
    """Hash of a plain-data config (dicts, lists, scalars), independent of key order."""
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]


def code_version() -> str:
    """``git describe`` of the checkout this code runs from (``-dirty`` when it has
    uncommitted changes), or the package version outside a checkout."""
    here = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=12"], cwd=here,
                             capture_output=True, text=True, timeout=10)
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        pass
    import dpm_core

    return dpm_core.__version__


def package_versions() -> dict[str, str]:
    out = {}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out
