"""Atomic file writes, safe with several processes writing the same path at once, and the cache
folder that most of them go to.

Every writer uses its own temporary name in the target's folder (hidden, ``.<name>.<pid>.<random>.tmp``)
and renames it over the target with ``os.replace``, so a reader sees the old file, the new file or
no file, never half of one, and two writers of the same entry never share a temporary file (the
last rename wins; for content-keyed caches both wrote the same bytes). A failed write removes its
temporary file and raises an ``OSError`` that names the target (a full disk's ``write`` names no
file by itself). ``folder_problem`` tells why a folder cannot take files, before any work is spent
on them; ``cache_folder_problem`` says it for the cache (``$WALDO_BENCH_CACHE`` or
``~/.cache/waldo-bench``), naming where its location came from.

A package of its own so that ``sim_scenes``, ``waldo`` and ``tasks`` share one implementation
while ``sim_scenes`` and ``waldo`` never import each other; it imports none of them (numpy only
when an array is saved).
"""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

__all__ = [
    "CACHE_VARIABLE",
    "default_cache_root",
    "cache_folder_problem",
    "temp_path_for",
    "folder_problem",
    "atomic_open",
    "write_bytes_atomic",
    "write_text_atomic",
    "save_npz_atomic",
    "save_npy_atomic",
]

#: The environment variable that moves the cache of derived data.
CACHE_VARIABLE = "WALDO_BENCH_CACHE"


def default_cache_root() -> Path:
    """``$WALDO_BENCH_CACHE`` or ``~/.cache/waldo-bench``: the root of the caches of derived data."""
    env = os.environ.get(CACHE_VARIABLE)
    return Path(env) if env else Path.home() / ".cache" / "waldo-bench"


def temp_path_for(path: str | os.PathLike[str]) -> Path:
    """A temporary name beside ``path``, unique to this process and call (matches ``.*.tmp``)."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:12]}.tmp")


def folder_problem(folder: str | os.PathLike[str]) -> str | None:
    """Why files cannot be written in ``folder`` (created when missing), or None when they can:
    it is a file, it lies under a file, or the nearest existing folder is not writable."""
    folder = Path(folder)
    existing = next((p for p in (folder, *folder.parents) if p.exists()), None)
    if existing is None:
        return None
    if not existing.is_dir():
        return "is a file, not a folder" if existing == folder else f"lies under {existing}, which is a file, not a folder"
    if not os.access(existing, os.W_OK | os.X_OK):  # also EROFS: a read-only file system
        return "is not writable" if existing == folder else f"cannot be created: {existing} is not writable"
    return None


def cache_folder_problem(folder: str | os.PathLike[str], given_as: str | None = None) -> str | None:
    """The error message when the cache ``folder`` cannot take files, else None. ``given_as`` names
    the argument it came from (e.g. ``"--template-cache"``); otherwise it is the default cache, from
    ``$WALDO_BENCH_CACHE`` when that is set."""
    folder = Path(folder)
    problem = folder_problem(folder)
    if problem is None:
        return None
    env = os.environ.get(CACHE_VARIABLE)
    if given_as is not None:
        where, fix = f"{given_as} {folder}", f"pass a writable folder as {given_as}"
    elif env:
        inside = "" if folder == Path(env) else f" (cache folder {folder})"
        where, fix = f"{CACHE_VARIABLE}={env}{inside}", f"point {CACHE_VARIABLE} at a writable folder or unset it"
    else:
        where, fix = f"the cache folder {folder}", f"set {CACHE_VARIABLE} to a writable folder"
    return f"{where} {problem}; {fix} (it keeps derived meshes, collision hulls, symmetries and templates between runs)"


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
    try:
        fh = open(tmp, mode.replace("w", "x"), **kwargs)  # exclusive: never reuse another writer's file
    except OSError as exc:
        raise _naming(exc, path) from exc
    try:
        with fh:
            yield fh
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, OSError):
            raise _naming(exc, path) from exc
        raise


def _naming(exc: OSError, path: Path) -> OSError:
    """``exc`` as an error about ``path`` (the target, not the temporary file), same type and errno."""
    if exc.errno is None:
        return exc
    return OSError(exc.errno, exc.strerror, str(path))  # maps the errno to its subclass (PermissionError...)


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
