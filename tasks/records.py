"""Append-only, crash-safe JSONL record store: the backbone of resumable sweeps.

Each record is one JSON object on one line with a unique ``key``. A line is appended with a
single ``write`` + ``flush`` + ``fsync``, so a crash leaves at worst one torn last line; on open
the store drops such a line (after copying the file aside) instead of failing or counting it.
Re-adding an existing key is refused, so nothing is ever counted twice.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from tasks.errors import TasksError
from waldo.atomic import atomic_open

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
        if self.path.exists():
            self._load()

    def _load(self) -> None:
        raw = self.path.read_bytes()
        good_end = 0
        offset = 0
        for line in raw.splitlines(keepends=True):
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
                    line_no = raw[:offset].count(b"\n")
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
            self._records[record["key"]] = record
            good_end = offset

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
        with open(aside_path, "a", encoding="utf-8") as fh:
            for record in gone:
                fh.write(json.dumps(record, sort_keys=True, allow_nan=False) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        for record in gone:
            del self._records[record["key"]]
        with atomic_open(self.path, "w", fsync=True, encoding="utf-8") as fh:
            for record in self._records.values():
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
