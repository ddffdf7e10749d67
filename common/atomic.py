"""Atomic file writes: a temp file in the same directory, fsync, ``os.replace``, then an fsync of
the directory. A reader sees the old file or the new one, never a torn one; a failed write leaves
the old file alone and no temp file behind. Checkpoints, demonstrations, datasets, eval outputs,
figures and generated trajectories are all written through :func:`atomic_write`."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable


def fsync_dir(directory) -> None:
    """Make a rename inside ``directory`` durable, where the platform allows it."""
    try:
        dir_fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)


def atomic_write(path: str | Path, write: Callable[[BinaryIO], None], *, mode: int = 0o644,
                 tmp_prefix: str | None = None) -> Path:
    """Call ``write(fh)`` on a temp file next to ``path``, then move it into place durably.

    ``tmp_prefix`` names the temp file (default ``.<name>.``), for readers that recognise and clear
    their own strays (checkpoints do)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=tmp_prefix or f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)   # mkstemp makes 0600; outputs are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_bytes(path: str | Path, data: bytes, *, mode: int = 0o644) -> Path:
    return atomic_write(path, lambda fh: fh.write(data), mode=mode)


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))
