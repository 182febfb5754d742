"""Crash-safe file writes shared by the learner's stores (recordings, registry, demonstration sets)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["atomic_write", "sweep_temporaries"]


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so a crash leaves the old content or the new, never a mix."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def sweep_temporaries(folder: Path) -> list[Path]:
    """Remove the temporary files a writer killed inside :func:`atomic_write` left in ``folder``
    (``.<name>.<random>.tmp``; SIGKILL runs no cleanup) and return them. Only for a folder whose
    one writer is starting: a live writer's temporary file would go too."""
    removed = []
    for path in sorted(Path(folder).glob(".*.tmp")):
        try:
            path.unlink()
        except FileNotFoundError:
            continue
        removed.append(path)
    return removed
