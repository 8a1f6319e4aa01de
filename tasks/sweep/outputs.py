"""Output paths checked before any work starts, so a long run never fails at its last step."""

from __future__ import annotations

import os
from pathlib import Path

from tasks.errors import TasksError

__all__ = ["check_output_path", "check_output_folder"]

#: Characters that writes add to an output's name: the longest file written beside it
#: (``.bop19.scores.json``) and the atomic writer's temporary name (``.NAME.<pid>.<12 hex>.tmp``).
_NAME_RESERVE = len(".bop19.scores.json") + len("..4194304.0123456789ab.tmp")


def _name_max(folder: Path) -> int:
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError):
        return 255


def _nearest_existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_output_path(out: Path, overwrite: bool, what: str = "--out") -> None:
    """Fail before any work when ``out`` cannot be written: a directory, a parent that is a file or
    not writable, a name too long for the file system, or an existing file without ``overwrite``."""
    out = Path(out)
    _check_names(out, what, reserve=_NAME_RESERVE)  # first: stat() itself fails on an overlong name
    if out.is_dir():
        raise TasksError(f"{what} {out} is a directory; pass the path of a file (in it or elsewhere)")
    if out.exists() and not overwrite:
        raise TasksError(f"{what} {out} already exists; pass --overwrite to replace it, or choose another path")
    parent = _nearest_existing(out.parent)
    if not parent.is_dir():
        raise TasksError(f"{what} {out}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise TasksError(f"{what} {out}: the folder {parent} is not writable")


def check_output_folder(out: Path, what: str = "--out") -> None:
    """Fail before any work when the folder ``out`` cannot be made or written: it is a file or lies
    under one, the nearest existing folder is not writable, or a name is too long."""
    out = Path(out)
    _check_names(out, what)  # first: stat() itself fails on an overlong name
    existing = _nearest_existing(out)
    if not existing.is_dir():
        where = "is a file" if existing == out else f"lies under {existing}, which is a file"
        raise TasksError(f"{what} {out} {where}; it must be a folder: choose a new or existing folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        where = "is not writable" if existing == out else f"cannot be created: {existing} is not writable"
        raise TasksError(f"{what} {out} {where}; choose a writable location")


def _check_names(out: Path, what: str, reserve: int = 0) -> None:
    """Every name in ``out`` must fit the file system's limit; the last one with ``reserve`` more
    bytes (the files written beside it and the temporary names of atomic writes)."""
    parts = out.parts
    limit = _name_max(Path(parts[0]) if out.is_absolute() else Path.cwd())
    for i, part in enumerate(parts):
        extra = reserve if i == len(parts) - 1 else 0
        size = len(part.encode())
        if size + extra > limit:
            room = f", and this one needs room for the files written beside it and their temporary names ({limit - extra} at most)"
            raise TasksError(
                f"{what} {out}: the name {part[:24]}... has {size} bytes; the file system allows {limit} per "
                f"name{room if extra else ''}: choose a shorter name"
            )
