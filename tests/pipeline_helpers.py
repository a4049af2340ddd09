"""Shared test helpers: run the real Hydra entry points as a user would.

(Not a conftest: tests/density and tests/render have their own conftest modules, and
`from conftest import ...` would pick whichever was imported first.)
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


ROOT = Path(__file__).resolve().parent.parent


def run_cli(module: str, *overrides: str, check: bool = True, timeout: float = 600) -> subprocess.CompletedProcess:
    """``python -m <module> <overrides>`` from the repo root; returns the process."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "HYDRA_FULL_ERROR": "0"}
    proc = subprocess.run([sys.executable, "-m", module, *overrides], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{module} {' '.join(overrides)} exited {proc.returncode}:\n"
                             f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc
