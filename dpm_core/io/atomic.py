"""Atomic file writes: a temporary name beside the target, renamed into place on success."""

from __future__ import annotations

import contextlib
import os
import socket
import tempfile
from pathlib import Path
from typing import Iterator

_UMASK = os.umask(0o022)
os.umask(_UMASK)  # read once (os.umask can only be read by setting it)
TMP_MARK = ".tmp-"  # hidden temporaries are named ``.<name>.tmp-<host>-<pid>-XXXX<suffix>``


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path``.

    The temporary name keeps the final suffix (``.tmp-XXXX.parquet``) so writers
    that infer the format from the name still work. On error it is removed and
    whatever was at ``path`` before is untouched; a killed process leaves only the
    hidden temporary (``clean_temporaries`` removes those).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    owner = f"{socket.gethostname().replace('-', '_')}-{os.getpid()}-"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}{TMP_MARK}{owner}",
                               suffix=suffix if suffix is not None else path.suffix)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; a final file gets the usual mode
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def temporary_owner(path: Path) -> tuple[str, int] | None:
    """``(host, pid)`` of the process that made a temporary of :func:`atomic_path`, or None if
    ``path`` is not one."""
    name = Path(path).name
    if not name.startswith(".") or TMP_MARK not in name:
        return None
    host, _, rest = name.split(TMP_MARK, 1)[1].partition("-")
    pid = rest.split("-", 1)[0]
    return (host, int(pid)) if pid.isdigit() else None


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
