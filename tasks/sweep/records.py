"""Append-only, crash-safe JSONL record store: the backbone of resumable sweeps.

Each record is one JSON object on one line with a unique ``key``. A line is appended with a
single ``write`` + ``flush`` + ``fsync``, so a crash leaves at worst one torn last line; on open
the store drops such a line (after copying the file aside) instead of failing or counting it.
Re-adding an existing key is refused, so nothing is ever counted twice. A file that holds one key
on several lines (an edit, or a program other than the store appending) keeps the *first* line of
each key, the one a resumed run relied on, and warns naming the key and the lines when they differ;
the file itself is left as it is.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from atomic_files import atomic_open
from tasks.errors import TasksError

__all__ = ["RecordStore", "DuplicateRecordError", "write_json_atomic"]

_log = logging.getLogger(__name__)


class DuplicateRecordError(TasksError, KeyError):
    """A record whose key is already in the store."""


def write_json_atomic(path: str | os.PathLike[str], payload: Any, indent: int | None = 2) -> None:
    """Write JSON to ``path`` via a temporary file and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "w", fsync=True, encoding="utf-8") as fh:
        json.dump(payload, fh, indent=indent, sort_keys=True)
        fh.write("\n")


class RecordStore:
    """JSONL file of records keyed by ``record["key"]``."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._records: dict[str, dict[str, Any]] = {}
        self._ignored: list[dict[str, Any]] = []  # later lines of a key: kept in the file, not counted
        if self.path.exists():
            self._load()

    def _load(self) -> None:
        raw = self.path.read_bytes()
        good_end = 0
        offset = 0
        first_line: dict[str, int] = {}
        repeats: dict[str, list[int]] = {}  # key -> later lines holding another record
        same = 0
        for line_no, line in enumerate(raw.splitlines(keepends=True), start=1):
            offset += len(line)
            text = line.strip()
            if not text:
                good_end = offset
                continue
            try:
                record = json.loads(text)
            except json.JSONDecodeError:
                record = None
            if not isinstance(record, dict) or "key" not in record or not line.endswith(b"\n"):
                if offset < len(raw):
                    raise TasksError(
                        f"{self.path}: line {line_no} is corrupt but not the last line; "
                        "the file was edited by hand or by another program. Fix or remove that line."
                    )
                backup = self.path.with_suffix(self.path.suffix + ".torn")
                shutil.copyfile(self.path, backup)
                _log.warning("%s: dropping a torn last line from an interrupted run (copy kept at %s)", self.path, backup)
                with open(self.path, "r+b") as fh:
                    fh.truncate(good_end)
                break
            key = record["key"]
            if key in self._records:
                if record == self._records[key]:
                    same += 1
                else:
                    repeats.setdefault(key, []).append(line_no)
                self._ignored.append(record)
            else:
                self._records[key] = record
                first_line[key] = line_no
            good_end = offset
        for key, lines in list(repeats.items())[:5]:
            _log.warning(
                "%s: key %r holds different records on lines %s; the first (line %d) is kept and the rest ignored: "
                "delete the lines you do not want", self.path, key, ", ".join(map(str, [first_line[key], *lines])), first_line[key],
            )
        if len(repeats) > 5:
            _log.warning("%s: %d more keys are repeated with other records; the first line of each is kept", self.path, len(repeats) - 5)
        if same:
            _log.info("%s: %d repeated lines are identical to an earlier one of their key; counted once", self.path, same)

    def __contains__(self, key: object) -> bool:
        return key in self._records

    def __len__(self) -> int:
        return len(self._records)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return iter(list(self._records.values()))

    def get(self, key: str) -> dict[str, Any] | None:
        return self._records.get(key)

    def set_aside(self, keys: set[str], aside_path: str | os.PathLike[str]) -> int:
        """Move the records of ``keys`` out of the store: appended to ``aside_path`` (kept, never
        overwritten), then the store's file rewritten without them atomically. Returns how many."""
        gone = [self._records[k] for k in keys if k in self._records]
        if not gone:
            return 0
        # a key's ignored repeats go with it: left behind, one would become the key's first line
        ignored_gone = [r for r in self._ignored if r["key"] in keys]
        self._ignored = [r for r in self._ignored if r["key"] not in keys]
        with open(aside_path, "a", encoding="utf-8") as fh:
            for record in gone + ignored_gone:
                fh.write(json.dumps(record, sort_keys=True, allow_nan=False) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        for record in gone:
            del self._records[record["key"]]
        with atomic_open(self.path, "w", fsync=True, encoding="utf-8") as fh:
            for record in [*self._records.values(), *self._ignored]:
                fh.write(json.dumps(record, sort_keys=True, allow_nan=False) + "\n")
        return len(gone)

    def add(self, record: dict[str, Any]) -> None:
        """Append one record durably; raises DuplicateRecordError for a key already present."""
        key = record.get("key")
        if not isinstance(key, str) or not key:
            raise TasksError(f"record has no string 'key' field: {sorted(record)}")
        if key in self._records:
            raise DuplicateRecordError(f"record key {key!r} is already in {self.path}")
        line = json.dumps(record, sort_keys=True, allow_nan=False) + "\n"
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())
        self._records[key] = record
