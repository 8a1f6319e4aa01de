"""Scores of a sweep's records: per factor cell and method AR / UAR / per-decile AR (by achieved
visibility), pick success and latency; per factor, UAR and picks at each level, a decile x level
AR grid, and paired differences against the factor's base level with bootstrap intervals.

The *base cell* holds each factor at its base level (exact depth, ground-truth mask, 3
distractors, where the sweep has them; else the factor's lowest level). ``summary["methods"]``
is the base cell, as in sweeps without factors; a factor's levels are compared with the other
factors at their base levels.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from tasks.errors import TasksError
from tasks.sweep.config import DEFAULT_DISTRACTORS, FACTORS, N_DECILES, ORACLE
from tasks.sweep.records import SweepRecord

__all__ = [
    "summarize_records", "paired_difference", "achieved_decile", "base_levels", "cell_of", "factors_of", "is_target",
    "method_summary", "BOOTSTRAP_RESAMPLES",
]

BOOTSTRAP_RESAMPLES = 2000
#: The level each factor is compared against, when the sweep has it.
_PREFERRED_BASE = {"distractors": DEFAULT_DISTRACTORS, "depth_noise": 0.0, "mask_noise": 0.0, "masks": "gt"}


def _instance_score(rec: SweepRecord, im_id: int) -> Any:
    """A ``tasks.scoring.InstanceScore`` rebuilt from a record's stored errors (misses are all-False)."""
    from tasks.scoring import InstanceScore
    from tasks.scoring.pose_errors import BOP_CORRECT_THRESHOLDS, VSD_TAUS
    from tasks.scoring.recall import correct_at_thresholds

    ths = BOP_CORRECT_THRESHOLDS
    if rec.obj_id is None or rec.visib_fract is None:
        raise TasksError(f"record {rec.key!r} has no scene (status {rec.status!r}): only a generated scene's records are scored")
    if rec.vsd_errors is not None:
        if rec.mssd_mm is None or rec.mspd_px is None or rec.diameter_mm is None or rec.width_px is None:
            raise TasksError(f"record {rec.key!r} has VSD errors but lacks mssd_mm, mspd_px, diameter_mm or width")
        vsd, mssd, mspd = correct_at_thresholds(
            np.asarray(rec.vsd_errors), rec.mssd_mm, rec.mspd_px, rec.diameter_mm, int(rec.width_px)
        )
    else:
        vsd = np.zeros((len(VSD_TAUS), len(ths)), dtype=bool)
        mssd = np.zeros(len(ths), dtype=bool)
        mspd = np.zeros(len(ths), dtype=bool)
    return InstanceScore(
        scene_id=-1 if rec.decile is None else int(rec.decile),
        im_id=im_id,
        gt_id=0,
        obj_id=int(rec.obj_id),
        visib_fract=float(rec.visib_fract),
        vsd_correct=vsd,
        mssd_correct=mssd,
        mspd_correct=mspd,
        has_estimate=rec.vsd_errors is not None,
    )


def achieved_decile(rec: SweepRecord) -> int:
    """The decile of a generated scene's achieved visibility: the one the worker stored, else (a
    record written without it) ``tasks.scoring.visibility_decile`` of its visible fraction."""
    if rec.achieved_decile is not None:
        return int(rec.achieved_decile)
    if rec.visib_fract is None:
        raise TasksError(f"record {rec.key!r} has no scene (status {rec.status!r}), so no achieved visibility")
    from tasks.scoring import visibility_decile

    return visibility_decile(rec.visib_fract)


def _pick_summary(recs: Sequence[SweepRecord]) -> dict[str, Any] | None:
    picks = [(achieved_decile(r), r.pick) for r in recs if r.pick is not None]
    if not picks:
        return None
    per_decile: list[dict[str, Any] | None] = []
    for d in range(N_DECILES):
        sel = [p for decile, p in picks if decile == d]
        per_decile.append(
            None if not sel else {"count": len(sel), "success_rate": float(np.mean([p["success"] for p in sel]))}
        )
    return {"count": len(picks), "success_rate": float(np.mean([p["success"] for _, p in picks])), "per_decile": per_decile}


def _detection_summary(recs: Sequence[SweepRecord]) -> dict[str, Any] | None:
    """Detector masks: recall (a detection with mask IoU >= 0.5 against the visible mask) overall
    and per achieved decile, and how many targets had no detection at all (None: GT masks)."""
    det = [(achieved_decile(r), r.detection) for r in recs if r.detection is not None]
    if not det:
        return None

    def hit(found: Mapping[str, Any]) -> bool:
        return (found.get("iou") or 0.0) >= 0.5

    per_decile: list[dict[str, Any] | None] = []
    for d in range(N_DECILES):
        sel = [found for decile, found in det if decile == d]
        per_decile.append(None if not sel else {"count": len(sel), "recall_iou50": float(np.mean([hit(f) for f in sel]))})
    return {
        "count": len(det),
        "recall_iou50": float(np.mean([hit(f) for _, f in det])),
        "not_detected": sum(f.get("score") is None for _, f in det),
        "median_iou": float(np.median([f.get("iou") or 0.0 for _, f in det])),
        "per_decile": per_decile,
    }


def method_summary(recs: Sequence[SweepRecord]) -> dict[str, Any]:
    """One method's scores over ``recs``: AR / UAR (per-decile AR by achieved visibility), misses,
    picks, detections and latency (median / p90 of ``timings_s["total"]``)."""
    from tasks.scoring import summarize

    recs = sorted(recs, key=lambda r: r.key)
    scores = summarize([_instance_score(r, i) for i, r in enumerate(recs)], preset="uar",
                       n_estimates=sum(r.status == "ok" for r in recs))
    js = scores.to_json()
    latencies = [t["total"] for t in (r.timings_s for r in recs) if t and t.get("total") is not None]
    return {
        "n_instances": len(recs),
        "n_no_estimate": sum(r.status != "ok" for r in recs),
        **{k: js[k] for k in ("ar", "ar_vsd", "ar_mssd", "ar_mspd", "uar", "uar_vsd", "uar_mssd", "uar_mspd")},
        "per_decile": [None if d["count"] == 0 else {k: d[k] for k in ("count", "ar", "ar_vsd", "ar_mssd", "ar_mspd")}
                       for d in js["per_decile"]],
        "empty_deciles": js["empty_deciles"],
        "pick": _pick_summary(recs),
        "detection": _detection_summary(recs),
        "latency_s": None if not latencies else {"median": float(np.median(latencies)), "p90": float(np.percentile(latencies, 90))},
    }


def is_target(rec: SweepRecord) -> bool:
    """Whether a generated scene's target counts under the UAR / BOP rules (a visible pixel); records
    without a visible fraction count."""
    return rec.visib_fract is None or float(rec.visib_fract) > 0.0


def factors_of(rec: SweepRecord) -> dict[str, Any]:
    """A record's factors; records of versions before factors were exact-sensor, 3-distractor ones."""
    f = rec.factors
    if f is None:
        return dict(_PREFERRED_BASE)
    out = {k: f.get(k) for k in FACTORS}
    if out["masks"] is None and out["depth_noise"] is not None:  # written before the mask source was a factor
        out["masks"] = "gt"
    return out


def cell_of(f: Mapping[str, Any]) -> tuple[Any, ...]:
    """The factor cell of a record's ``factors`` (``factors_of``), in ``FACTORS`` order."""
    return tuple(f[k] for k in FACTORS)


def base_levels(levels: Mapping[str, Sequence[Any]]) -> dict[str, Any]:
    """Each factor's base level: its preferred one when present, else its lowest."""
    return {k: (_PREFERRED_BASE[k] if _PREFERRED_BASE[k] in levels[k] else min(levels[k])) for k in FACTORS if levels.get(k)}


def paired_difference(
    a: Sequence[float], b: Sequence[float], strata: Sequence[int], resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0
) -> dict[str, Any]:
    """UAR-style paired difference mean_d mean_i(a_i - b_i) over strata d (deciles), with a
    stratified bootstrap 95 % percentile interval (instances resampled within their decile)."""
    a_arr, b_arr, s_arr = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64), np.asarray(strata)
    if len(a_arr) == 0:
        return {"diff": None, "ci95": [None, None], "n_pairs": 0}
    diff = a_arr - b_arr
    groups = [diff[s_arr == s] for s in np.unique(s_arr)]
    point = float(np.mean([g.mean() for g in groups]))
    rng = np.random.default_rng(seed)
    boot = np.zeros(resamples)
    for g in groups:
        idx = rng.integers(0, len(g), size=(resamples, len(g)))
        boot += g[idx].mean(axis=1)
    boot /= len(groups)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return {"diff": point, "ci95": [float(lo), float(hi)], "n_pairs": int(len(diff))}


def summarize_records(
    records: Iterable[SweepRecord], methods: Sequence[str], levels: Mapping[str, Sequence[Any]] | None = None
) -> dict[str, Any]:
    """The sweep's summary (see the module docstring) of ``records`` (``tasks.sweep.records.sweep_records``
    of a store). ``levels``: the sweep's factor levels (default: those found in the records)."""
    seen: set[tuple[Any, ...]] = set()
    skipped: set[str] = set()
    hidden: set[str] = set()
    by_cell: dict[tuple[Any, ...], dict[str, list[SweepRecord]]] = {}
    oracle: dict[int, list[SweepRecord]] = {}
    found: dict[str, set[Any]] = {k: set() for k in FACTORS}
    for rec in records:
        f = factors_of(rec)
        ident = (rec.instance_id, cell_of(f), rec.method)
        if ident in seen:  # one record per (instance, cell, method), the first written
            continue
        seen.add(ident)
        if rec.status == "no_scene":
            skipped.add(rec.instance_id)
            continue
        if not is_target(rec):
            hidden.add(rec.instance_id)
            continue
        if rec.method == ORACLE:
            oracle.setdefault(int(f["distractors"]), []).append(rec)
            found["distractors"].add(f["distractors"])
            continue
        for k in FACTORS:
            found[k].add(f[k])
        by_cell.setdefault(cell_of(f), {}).setdefault(rec.method, []).append(rec)
    levels = {k: tuple(sorted(levels[k] if levels else found[k])) for k in FACTORS}
    base: dict[str, Any] = base_levels(levels) if all(levels.values()) else dict(_PREFERRED_BASE)
    scored = [m for m in methods if m != ORACLE]

    cells = []
    for cell in sorted(by_cell):
        cell_methods = {m: method_summary(by_cell[cell][m]) for m in scored if by_cell[cell].get(m)}
        cells.append({"factors": dict(zip(FACTORS, cell, strict=True)), "methods": cell_methods})
    base_cell = cell_of(base)
    out: dict[str, Any] = {
        "methods": next((c["methods"] for c in cells if cell_of(c["factors"]) == base_cell), {}),
        "base_factors": base,
        "levels": {k: list(v) for k, v in levels.items()},
        "cells": cells,
        "scenes_not_generated": sorted(skipped),
        "fully_hidden_targets": sorted(hidden),
        "oracle_pick": _pick_summary(oracle.get(int(base.get("distractors", DEFAULT_DISTRACTORS)), [])),
        "factors": {},
    }
    for k in FACTORS:
        if len(levels[k]) > 1:
            out["factors"][k] = _factor_summary(k, levels[k], base, by_cell, scored, oracle)
    return out


def _factor_summary(
    name: str, levels: Sequence[Any], base: Mapping[str, Any], by_cell: Mapping[tuple[Any, ...], Mapping[str, list[SweepRecord]]],
    methods: Sequence[str], oracle: Mapping[int, list[SweepRecord]],
) -> dict[str, Any]:
    def cell_at(level: Any) -> tuple[Any, ...]:
        return cell_of({**base, name: level})

    out: dict[str, Any] = {"levels": list(levels), "base_level": base[name], "methods": {}}
    for m in methods:
        per_level, grid, paired = [], [], []
        base_recs = {r.instance_id: r for r in by_cell.get(cell_at(base[name]), {}).get(m, [])}
        for level in levels:
            recs = by_cell.get(cell_at(level), {}).get(m, [])
            s = method_summary(recs) if recs else None
            per_level.append({
                "level": level, "n_instances": len(recs), "uar": None if s is None else s["uar"],
                "ar": None if s is None else s["ar"],
                "pick_success": None if s is None or not s["pick"] else s["pick"]["success_rate"],
            })
            grid.append([None if s is None or d is None else d["ar"] for d in (s["per_decile"] if s else [None] * N_DECILES)])
            pairs = [(r, base_recs[r.instance_id]) for r in recs if r.instance_id in base_recs]
            # strata: the requested decile (the same at every level); natural sweeps: the base
            # level's achieved decile
            strata = [b.decile if b.decile is not None else achieved_decile(b) for _, b in pairs]
            diff = paired_difference([float(r.correctness or 0.0) for r, _ in pairs],
                                     [float(b.correctness or 0.0) for _, b in pairs], strata)
            if any(r.pick is not None for r, _ in pairs):
                diff["pick"] = paired_difference([float(bool((r.pick or {}).get("success"))) for r, _ in pairs],
                                                 [float(bool((b.pick or {}).get("success"))) for _, b in pairs], strata)
            paired.append({"level": level, **diff})
        out["methods"][m] = {"per_level": per_level, "decile_ar": grid, "paired_vs_base": paired}
    if name == "distractors" and oracle:
        out["oracle_pick"] = [{"level": lv, "success_rate": (_pick_summary(oracle.get(int(lv), [])) or {}).get("success_rate")}
                              for lv in levels]
    return out
