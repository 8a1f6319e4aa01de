"""Append-only, crash-safe JSONL record store: the backbone of resumable sweeps.

Each record is one JSON object on one line with a unique ``key``. A line is appended with a
single ``write`` + ``flush`` + ``fsync``, so a crash leaves at worst one torn last line; on open
the store drops such a line (after copying the file aside) instead of failing or counting it.
Re-adding an existing key is refused, so nothing is ever counted twice. A file that holds one key
on several lines (an edit, or a program other than the store appending) keeps the *first* line of
each key, the one a resumed run relied on, and warns naming the key and the lines when they differ;
the file itself is left as it is.

A sweep's records are ``SweepRecord`` values: the worker builds them, the store writes
``SweepRecord.to_dict()`` and every reader gets ``SweepRecord.from_dict()``. The store itself takes
any JSON object with a ``key`` (the declutter episodes use it too). The record's schema version is
``SWEEP_RECORD_SCHEMA``; version 1, today's, is written without a version key (so the lines of every
sweep folder written before the version existed are version-1 records as they stand); a later
version writes ``"schema": N`` and readers refuse a version they do not know. The store writes
every line with sorted keys, so the order of ``to_dict()``'s keys never reaches the file.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from atomic_files import atomic_open
from tasks.errors import TasksError

__all__ = [
    "SWEEP_RECORD_SCHEMA",
    "DuplicateRecordError",
    "RecordStore",
    "SweepRecord",
    "SweepRecordSchemaError",
    "sweep_records",
    "write_json_atomic",
]

_log = logging.getLogger(__name__)


class DuplicateRecordError(TasksError, KeyError):
    """A record whose key is already in the store."""


class SweepRecordSchemaError(TasksError):
    """A sweep record of a schema version this version of waldo-bench does not know."""


#: The version of ``SweepRecord``'s JSON form. Version 1 lines carry no ``schema`` key.
SWEEP_RECORD_SCHEMA = 1

#: JSON keys whose field name says its unit
_JSON_KEY = {"width_px": "width"}
#: fields written only once the scene was generated (status other than "no_scene")
_SCENE = ("obj_id", "obj_name", "visib_fract", "achieved_decile", "width_px", "diameter_mm", "scene_s", "timings_s",
          "R", "t_mm", "score", "correctness")
#: fields written only for a scored estimate (R not None)
_SCORED = ("symmetries_digest", "vsd_errors", "mssd_mm", "mspd_px", "ar_vsd", "ar_mssd", "ar_mspd")
#: fields written only when set
_OPTIONAL = ("detection", "pick")
_TUPLES = ("requested_visibility", "R", "t_mm", "vsd_errors")


@dataclass(frozen=True)
class SweepRecord:
    """One (scene, sensor cell, method) outcome of a sweep: one line of ``records.jsonl``.

    A scene that could not be generated has only the plan's fields (status ``no_scene``); a miss
    (no estimate, or one that cannot be scored) has the scene's fields with ``R``, ``t_mm`` and
    ``score`` None and correctness 0; a scored estimate has its BOP19 errors and recalls too.
    """

    key: str
    instance_id: str
    method: str
    decile: int | None  # the requested decile; None in a natural-visibility sweep
    index: int
    scene_seed: int
    requested_visibility: tuple[float, ...] | None  # the requested band (lo, hi); None: natural
    target: str | None
    factors: Mapping[str, Any] | None  # None in records written before factors existed
    status: str  # "ok", "no_scene", "no_estimate", "not_detected", "timeout", ...
    reason: str
    obj_id: int | None = None
    obj_name: str | None = None
    visib_fract: float | None = None  # the target's achieved visible fraction
    achieved_decile: int | None = None  # tasks.scoring.visibility_decile(visib_fract)
    width_px: int | None = None
    diameter_mm: float | None = None
    scene_s: float | None = None
    timings_s: Mapping[str, float] | None = None
    detection: Mapping[str, Any] | None = None  # detector masks only: score, iou, detections
    R: tuple[float, ...] | None = None  # row-major R_cam_obj
    t_mm: tuple[float, ...] | None = None  # t_cam_obj
    score: float | None = None
    correctness: float | None = None
    symmetries_digest: str | None = None
    vsd_errors: tuple[float, ...] | None = None
    mssd_mm: float | None = None
    mspd_px: float | None = None
    ar_vsd: float | None = None
    ar_mssd: float | None = None
    ar_mspd: float | None = None
    pick: Mapping[str, Any] | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)  # keys written by other versions, kept as read
    schema: int = SWEEP_RECORD_SCHEMA

    @property
    def has_scene(self) -> bool:
        return self.obj_id is not None

    def to_dict(self) -> dict[str, Any]:
        """The record's JSON object (the line the store writes; see the class docstring)."""
        out: dict[str, Any] = dict(self.extra)
        for f in fields(self):
            name = f.name
            value = getattr(self, name)
            if name in ("extra", "schema"):
                continue
            if name in _SCENE and not self.has_scene:
                continue
            if (name in _SCORED and self.R is None) or (name in _OPTIONAL and value is None):
                continue
            out[_JSON_KEY.get(name, name)] = list(value) if name in _TUPLES and value is not None else value
        if self.schema != 1:
            out["schema"] = self.schema
        return out

    @classmethod
    def from_dict(cls, record: Mapping[str, Any], source: str | os.PathLike[str] = "a sweep record") -> SweepRecord:
        """The record of a JSON object; ``source`` (the file) names it in errors. Keys a record of an
        older version lacks are None; keys this version does not know are kept in ``extra``."""
        schema = record.get("schema", 1)
        if schema != SWEEP_RECORD_SCHEMA:
            raise SweepRecordSchemaError(
                f"{source}: record {record.get('key')!r} has schema version {schema!r}, but this waldo-bench reads "
                f"version {SWEEP_RECORD_SCHEMA}; read it with the waldo-bench that wrote it (upgrade this one), "
                "or run the sweep again into a new --out folder"
            )
        known = {_JSON_KEY.get(f.name, f.name): f.name for f in fields(cls) if f.name not in ("extra", "schema")}
        missing = [k for k in ("key", "instance_id", "method") if k not in record]
        if missing:
            raise TasksError(f"{source}: record {record.get('key')!r} lacks {missing}; it is no sweep record "
                             "(a records.jsonl written by `waldo-bench sweep` holds every one)")
        kwargs: dict[str, Any] = {}
        for k, name in known.items():
            value = record.get(k)
            kwargs[name] = tuple(value) if name in _TUPLES and value is not None else value
        kwargs["reason"] = kwargs["reason"] or ""
        return cls(**kwargs, extra={k: v for k, v in record.items() if k not in known and k != "schema"})


def sweep_records(records: Iterable[Mapping[str, Any]], source: str | os.PathLike[str] = "a sweep record") -> list[SweepRecord]:
    """``SweepRecord.from_dict`` of every JSON object of ``records`` (a ``RecordStore``: its path names it)."""
    where = getattr(records, "path", source)
    return [SweepRecord.from_dict(r, where) for r in records]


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
