"""Artifacts: atomic writes, content hashes and manifests.

Every file a stage produces is written to a temporary name in the destination
folder and renamed into place, so a killed job never leaves a half-written file
under a final name. Manifests are JSON and are written last.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import subprocess
import time
from importlib import metadata
from pathlib import Path
from typing import Any

from dpm_core.io.atomic import TMP_MARK, atomic_path, temporary_owner, write_text_atomic  # noqa: F401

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


def file_digest(path: str | os.PathLike) -> dict | None:
    """``{"bytes": size, "sha256": hash}`` of a file, None if it is missing (sha256 runs at
    ~0.9 GB/s on the 2-core dev box: a paper-scale scene's outputs cost well under a second)."""
    try:
        return {"bytes": os.path.getsize(path), "sha256": file_hash(path)}
    except OSError:
        return None


def clean_temporaries(root: Path) -> list[Path]:
    """Remove the hidden temporaries (``.<name>.tmp-<host>-<pid>-...``) that killed runs left
    under ``root``: those of this host whose process is gone, and other hosts' (a cluster
    sharing the folder) older than a day. A live concurrent run's temporaries are kept."""
    removed = []
    if not root.is_dir():
        return removed
    host, now = socket.gethostname().replace("-", "_"), time.time()
    for p in root.rglob(f".*{TMP_MARK}*"):
        owner = temporary_owner(p)
        if owner is None:
            continue
        h, pid = owner
        if (h == host and not _alive(pid)) or (h != host and now - p.stat().st_mtime > 86400):
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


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
