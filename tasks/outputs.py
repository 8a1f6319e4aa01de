"""Output paths checked before any work starts, so a long run never fails at its last step."""

from __future__ import annotations

import os
from pathlib import Path

from tasks.errors import TasksError

__all__ = ["check_output_path"]


def check_output_path(out: Path, overwrite: bool, what: str = "--out") -> None:
    """Fail before any work when ``out`` cannot be written: a directory, a parent that is a file or
    not writable, or an existing file without ``overwrite``."""
    out = Path(out)
    if out.is_dir():
        raise TasksError(f"{what} {out} is a directory; pass the path of a file (in it or elsewhere)")
    if out.exists() and not overwrite:
        raise TasksError(f"{what} {out} already exists; pass --overwrite to replace it, or choose another path")
    parent = out.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise TasksError(f"{what} {out}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise TasksError(f"{what} {out}: the folder {parent} is not writable")

