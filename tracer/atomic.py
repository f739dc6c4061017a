"""Atomic file output: a file is either its old self or its complete new self, never partial.

``atomic_path(path)`` yields a temporary path in the destination's folder (so the final rename
stays on one file system); the caller writes the file there; on leaving the ``with`` block the
temporary file is flushed to disk (fsync) and renamed over ``path`` with ``os.replace``, which
POSIX and Windows both perform atomically. On an exception the temporary file is removed and
``path`` is left as it was. A process killed mid-write leaves at most a stray temporary file
(named ``.NAME.*.tmp``), never a truncated ``path``.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text"]


def _fsync_file(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(folder: str) -> None:
    """Make the rename itself durable (POSIX); a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path, suffix: str = ".tmp"):
    """Yield a temporary path beside ``path``; on success fsync it and ``os.replace`` it onto
    ``path``, on an exception remove it. ``suffix`` ends the temporary name (a writer that
    picks its format by extension can be given the right one)."""
    path = Path(path)
    folder = str(path.parent) if str(path.parent) else "."
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=suffix)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # the mode an ordinary open() would give (mkstemp: 0600)
    except (AttributeError, OSError):  # no fchmod (Windows)
        pass
    os.close(fd)
    try:
        yield tmp
        _fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(folder)


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))
