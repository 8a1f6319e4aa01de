"""BOP pose results CSV (read / write) and the scores JSON.

Results CSV (BOP19 format, docs/bop_challenge_2019.md of bop_toolkit)::

    scene_id,im_id,obj_id,score,R,t,time
    1,0,3,0.92,r11 r12 r13 r21 r22 r23 r31 r32 r33,tx ty tz,0.53

``R`` is row-major and space separated, ``t`` in millimetres, ``time`` in seconds per image
(-1 when unknown). The header is required. The file is UTF-8 (a leading byte-order mark is
accepted).

Checks on reading, each raising ``tasks.errors.ResultsFormatError`` that names the file and the
1-based line: a file that is not UTF-8 text, a wrong header, a row without 7 fields, non-numeric
values, R without 9 or t without 3 numbers, NaN or inf anywhere in a pose, an R entry beyond 1
or a t component beyond ``MAX_TRANSLATION_MM`` (checked before any product, so 1e308 cannot
overflow), R not orthonormal with det +1 (tolerance ``R_TOLERANCE`` on ``|R R^T - I|``), and
(when ``known_obj_ids`` is given) an obj_id with no model.

Warning, not an error (logged once per file, naming the first such line): translations that look
like metres, i.e. ``|t| < METRES_SUSPECT_MM`` (5 mm) while the camera sees objects hundreds of
millimetres away. Such a row is kept as written (scores will be near zero); multiply t by 1000.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from atomic_files import atomic_open, write_text_atomic
from tasks.errors import ResultsFormatError
from tasks.scoring.pose_checks import METRES_SUSPECT_MM, R_TOLERANCE, magnitude_problem
from tasks.scoring.recall import PoseScores, ScoredPose

__all__ = [
    "RESULTS_HEADER",
    "R_TOLERANCE",
    "METRES_SUSPECT_MM",
    "read_results_csv",
    "write_results_csv",
    "write_scores_json",
    "read_scores_json",
]

logger = logging.getLogger(__name__)

RESULTS_HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


def _numbers(text: str, count: int, what: str, where: str) -> np.ndarray:
    parts = text.split()
    if len(parts) != count:
        raise ResultsFormatError(
            f"{where}: {what} needs {count} space-separated numbers, got {len(parts)} ({text!r})"
        )
    try:
        values = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise ResultsFormatError(f"{where}: {what} has a non-numeric value ({text!r})") from None
    if not np.all(np.isfinite(values)):
        raise ResultsFormatError(
            f"{where}: {what} contains NaN or inf ({text!r}); write a finite pose or drop the row"
        )
    return values


def read_results_csv(
    path: str | os.PathLike[str], known_obj_ids: Iterable[int] | None = None
) -> list[ScoredPose]:
    """Read a BOP results CSV into ``ScoredPose`` rows (see the module docstring for the checks).

    Args:
        known_obj_ids: obj_ids that have models; a row naming another raises. None: no check.
    """
    path = Path(path)
    if path.is_dir():
        raise ResultsFormatError(f"{path} is a directory; expected a results CSV file (pass the CSV your estimator wrote)")
    if not path.is_file():
        raise ResultsFormatError(f"{path}: results file does not exist; pass the CSV your estimator wrote")
    try:
        return _read_results_rows(path, known_obj_ids)
    except UnicodeDecodeError as exc:
        raise ResultsFormatError(
            f"{path}: not a UTF-8 text CSV (byte {exc.object[exc.start:exc.start + 1]!r} at offset {exc.start}); "
            "pass the BOP results CSV your estimator wrote"
        ) from None
    except csv.Error as exc:  # e.g. a NUL byte
        raise ResultsFormatError(f"{path}: not a text CSV ({exc}); pass the BOP results CSV your estimator wrote") from None


def _text_lines(lines: Iterable[str], path: Path) -> Iterable[str]:
    # the csv module reads NUL bytes as text; no text CSV holds one
    for number, line in enumerate(lines, 1):
        if "\x00" in line:
            raise ResultsFormatError(
                f"{path}:{number}: not a text CSV (a NUL byte); pass the BOP results CSV your estimator wrote"
            )
        yield line


def _read_results_rows(path: Path, known_obj_ids: Iterable[int] | None) -> list[ScoredPose]:
    known = None if known_obj_ids is None else {int(o) for o in known_obj_ids}
    rows: list[ScoredPose] = []
    metres_lines: list[int] = []
    # utf-8-sig: spreadsheet tools often start a saved CSV with a byte-order mark
    with open(path, newline="", encoding="utf-8-sig") as fh:
        reader = csv.reader(_text_lines(fh, path))
        header = next(reader, None)
        if header is None or tuple(h.strip() for h in header) != RESULTS_HEADER:
            raise ResultsFormatError(
                f"{path}:1: header is {header!r}; expected {','.join(RESULTS_HEADER)} (BOP19 results format)"
            )
        for fields in reader:
            line = reader.line_num
            if not fields or all(not f.strip() for f in fields):
                continue  # blank lines are harmless
            where = f"{path}:{line}"
            if len(fields) != len(RESULTS_HEADER):
                raise ResultsFormatError(
                    f"{where}: row has {len(fields)} fields, expected {len(RESULTS_HEADER)} ({','.join(RESULTS_HEADER)})"
                )
            try:
                scene_id, im_id, obj_id = (int(fields[i].strip()) for i in range(3))
            except ValueError:
                raise ResultsFormatError(
                    f"{where}: scene_id, im_id and obj_id must be integers, got {fields[:3]}"
                ) from None
            try:
                score = float(fields[3])
                time_s = float(fields[6]) if fields[6].strip() else -1.0
            except ValueError:
                raise ResultsFormatError(
                    f"{where}: score and time must be numbers, got {fields[3]!r}, {fields[6]!r}"
                ) from None
            if not math.isfinite(score):
                raise ResultsFormatError(f"{where}: score is {fields[3]!r}; write a finite confidence")
            if known is not None and obj_id not in known:
                raise ResultsFormatError(
                    f"{where}: obj_id {obj_id} has no model in the dataset (known obj_ids: {sorted(known)})"
                )
            R = _numbers(fields[4], 9, "R", where).reshape(3, 3)
            t_mm = _numbers(fields[5], 3, "t", where)
            problem = magnitude_problem(R, t_mm)
            if problem is not None:
                raise ResultsFormatError(f"{where}: {problem}")
            deviation = float(np.abs(R @ R.T - np.eye(3)).max())
            if deviation > R_TOLERANCE or np.linalg.det(R) < 0:
                raise ResultsFormatError(
                    f"{where}: R is not a rotation (max |R R^T - I| = {deviation:.2g}, det = {np.linalg.det(R):.3g}); "
                    "write an orthonormal, right-handed matrix row-major"
                )
            if float(np.linalg.norm(t_mm)) < METRES_SUSPECT_MM:
                metres_lines.append(line)
            rows.append(ScoredPose(scene_id, im_id, obj_id, score, R, t_mm, time_s))
    if metres_lines:
        logger.warning(
            "%s:%d: translation |t| < %.0f mm on %d row(s): t looks like metres, but BOP results are in mm; "
            "multiply t by 1000 (rows kept as written)",
            path,
            metres_lines[0],
            METRES_SUSPECT_MM,
            len(metres_lines),
        )
    return rows


def write_results_csv(path: str | os.PathLike[str], rows: Iterable[ScoredPose]) -> None:
    """Write ``rows`` as a BOP results CSV (atomically: a temporary file renamed into place)."""
    path = Path(path)
    with atomic_open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(RESULTS_HEADER)
        for r in rows:
            R = " ".join(f"{v:.9g}" for v in np.asarray(r.R_cam_obj, dtype=np.float64).ravel())
            t = " ".join(f"{v:.9g}" for v in np.asarray(r.t_cam_obj_mm, dtype=np.float64).ravel())
            writer.writerow(
                [int(r.scene_id), int(r.im_id), int(r.obj_id), f"{r.score:.9g}", R, t, f"{r.time_s:.6g}"]
            )


def write_scores_json(
    path: str | os.PathLike[str], scores: PoseScores | dict[str, Any], extra: dict[str, Any] | None = None
) -> None:
    """Write scores (``PoseScores`` or a ready dict) as indented JSON, with optional extra keys (e.g. settings)."""
    content = scores.to_json() if isinstance(scores, PoseScores) else dict(scores)
    if extra:
        content.update(extra)
    path = Path(path)
    write_text_atomic(path, json.dumps(content, indent=2, allow_nan=False) + "\n")


def read_scores_json(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a scores JSON written by ``write_scores_json``."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ResultsFormatError(f"{path}: cannot read scores JSON ({exc})") from None
