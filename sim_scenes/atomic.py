"""Atomic file writes, safe with several processes writing the same path at once.

Every writer uses its own temporary name in the target's folder (hidden, ``.<name>.<pid>.<random>.tmp``)
and renames it over the target with ``os.replace``, so a reader sees the old file, the new file or
no file, never half of one, and two writers of the same entry never share a temporary file (the
last rename wins; for content-keyed caches both wrote the same bytes). A failed write removes its
temporary file. ``sim_scenes/atomic.py`` and ``waldo/atomic.py`` are the same code
(the two packages never import each other); ``tests`` checks they stay identical.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

__all__ = ["temp_path_for", "atomic_open", "write_bytes_atomic", "write_text_atomic", "save_npz_atomic", "save_npy_atomic"]


def temp_path_for(path: str | os.PathLike[str]) -> Path:
    """A temporary name beside ``path``, unique to this process and call (matches ``.*.tmp``)."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:12]}.tmp")


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "wb", fsync: bool = False, **kwargs: Any) -> Iterator[IO[Any]]:
    """Open a fresh temporary file beside ``path``; on a clean exit it replaces ``path`` atomically.

    ``mode`` is ``"wb"`` or ``"w"`` (text; ``kwargs`` go to ``open``, e.g. ``encoding``, ``newline``).
    ``fsync`` forces the bytes to disk before the rename (durable against power loss, slower).
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode {mode!r}; use 'w' or 'wb'")
    path = Path(path)
    tmp = temp_path_for(path)
    fh = open(tmp, mode.replace("w", "x"), **kwargs)  # exclusive: never reuse another writer's file
    try:
        with fh:
            yield fh
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes, fsync: bool = False) -> None:
    with atomic_open(path, "wb", fsync=fsync) as fh:
        fh.write(data)


def write_text_atomic(path: str | os.PathLike[str], text: str, encoding: str = "utf-8", fsync: bool = False) -> None:
    with atomic_open(path, "w", fsync=fsync, encoding=encoding) as fh:
        fh.write(text)


def save_npz_atomic(path: str | os.PathLike[str], compressed: bool = False, **arrays: Any) -> None:
    """``np.savez`` (or ``savez_compressed``) to ``path`` exactly (written to an open file, so numpy
    appends no ``.npz``)."""
    import numpy as np

    with atomic_open(path, "wb") as fh:
        (np.savez_compressed if compressed else np.savez)(fh, **arrays)


def save_npy_atomic(path: str | os.PathLike[str], array: Any) -> None:
    import numpy as np

    with atomic_open(path, "wb") as fh:
        np.save(fh, array)
