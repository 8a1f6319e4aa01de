"""Method against method over one or more sweep folders: the methods table (``waldo-bench compare``).

For each method, over the base cell of every folder (each factor at its base level, as
``summary["methods"]``): UAR, AR, the UAR of the five lowest visibility deciles (0-50 % visible:
where occlusion bites), the number of targets and the median latency per instance (the records'
``timings_s["total"]``, model preparation excluded). For the reference method (``waldo``) against
every other one: the paired difference on the same instances (records matched by folder and
instance key: the same scene, the same sensor cell), overall and over the five lowest deciles,
each with its 95 % stratified bootstrap interval (``tasks.sweep.summary.paired_difference``,
instances resampled within their decile), and the latency ratio (reference median / row median).
A difference whose interval contains 0 is a *tie*.

Deciles are the achieved ones (the target's visible fraction in the rendered scene, as UAR's): the
two records of a pair come from one scene, so they share it, and the overall paired difference is
the difference of the two methods' UARs on the paired instances.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from atomic_files import write_text_atomic
from tasks.errors import TasksError
from tasks.sweep.config import N_DECILES, ORACLE
from tasks.sweep.records import RecordStore, SweepRecord, sweep_records, write_json_atomic
from tasks.sweep.summary import (
    achieved_decile,
    base_levels,
    cell_of,
    factors_of,
    is_target,
    method_summary,
    paired_difference,
)

__all__ = [
    "LOW_DECILES", "compare_methods", "load_base_records", "methods_markdown", "protocol_lines", "write_comparison",
]

#: The "lowest five deciles": targets 0-50 % visible.
LOW_DECILES = tuple(range(N_DECILES // 2))


def load_base_records(folder: str | os.PathLike[str]) -> dict[str, list[SweepRecord]]:
    """A sweep folder's scored records of its base cell, by method (the oracle, scenes that could
    not be generated and fully hidden targets left out, as the sweep's summary does)."""
    path = Path(folder) / "records.jsonl"
    if not path.is_file():
        raise TasksError(f"{folder}: no records.jsonl; pass a folder written by `waldo-bench sweep --out {folder}`")
    records = [r for r in sweep_records(RecordStore(path)) if r.method != ORACLE and r.status != "no_scene" and is_target(r)]
    found: dict[str, set[Any]] = {}
    for r in records:
        for k, v in factors_of(r).items():
            found.setdefault(k, set()).add(v)
    base = cell_of(base_levels({k: sorted(v) for k, v in found.items()}))
    out: dict[str, list[SweepRecord]] = {}
    for r in records:
        if cell_of(factors_of(r)) == base:
            out.setdefault(r.method, []).append(r)
    return out


def _instance_key(rec: SweepRecord) -> str:
    """The record's key without its method: the scene and sensor cell it shares with the others."""
    key, method = rec.key, rec.method
    return key[: -len(method) - 1] if key.endswith("/" + method) else key


def _decile(rec: SweepRecord) -> int:
    return achieved_decile(rec)


def _median_latency(recs: Iterable[SweepRecord]) -> float | None:
    totals = [t["total"] for t in (r.timings_s for r in recs) if t and t.get("total") is not None]
    return float(np.median(totals)) if totals else None


#: stages in pipeline order for "where the time goes"; others follow alphabetically
_STAGE_ORDER = ("preparation", "backbone", "prior", "coarse", "coarse_prior_free", "hypotheses", "dense_sampling")
#: timings that are no stage of an instance's estimate
_NOT_STAGES = ("total", "model_preparation")


def _stage_means(recs: Iterable[SweepRecord]) -> dict[str, float]:
    """Mean seconds per instance in each timed stage (a stage an instance skipped counts 0), over
    the records with timings; model preparation (once per object) and the total are left out."""
    timed = [t for t in (r.timings_s for r in recs) if t and t.get("total") is not None]
    stages = sorted({k for t in timed for k in t if k not in _NOT_STAGES},
                    key=lambda k: (_STAGE_ORDER.index(k) if k in _STAGE_ORDER else len(_STAGE_ORDER), k))
    return {k: float(np.mean([t.get(k, 0.0) for t in timed])) for k in stages} if timed else {}


def _low_uar(summary: Mapping[str, Any]) -> float | None:
    """Mean AR over the lowest five achieved deciles that hold targets."""
    ars = [d["ar"] for i, d in enumerate(summary["per_decile"]) if i in LOW_DECILES and d is not None]
    return float(np.mean(ars)) if ars else None


def _verdict(diff: Mapping[str, Any]) -> str:
    lo, hi = diff["ci95"]
    if lo is None:
        return "no pairs"
    if lo <= 0.0 <= hi:
        return "tie"
    return "better" if lo > 0 else "worse"


def compare_methods(
    folders: Sequence[str | os.PathLike[str]], methods: Sequence[str], reference: str = "waldo", seed: int = 0
) -> dict[str, Any]:
    """The comparison (see the module docstring) of ``methods`` over ``folders``; ``reference``
    must be among ``methods``. Bootstrap draws derive from ``seed``: the same records give the same
    intervals. A method missing from every folder raises ``TasksError`` naming the folders' methods."""
    if reference not in methods:
        raise TasksError(f"the reference method {reference!r} is not among --methods {list(methods)}; add it or pass --reference")
    by_method: dict[str, list[tuple[str, SweepRecord]]] = {m: [] for m in methods}
    configs = []
    for folder in folders:
        records = load_base_records(folder)
        for m in methods:
            by_method[m].extend((str(folder), r) for r in records.get(m, []))
        cfg_path = Path(folder) / "sweep_config.json"
        configs.append(json.loads(cfg_path.read_text(encoding="utf-8")) if cfg_path.is_file() else {})
        configs[-1]["folder"] = str(folder)
        configs[-1]["methods_found"] = sorted(records)
    missing = [m for m in methods if not by_method[m]]
    if missing:
        found = sorted({m for c in configs for m in c["methods_found"]})
        raise TasksError(f"no records of {missing} in {[str(f) for f in folders]}; the folders hold {found}")

    rows: dict[str, Any] = {}
    for m in methods:
        recs = [r for _, r in by_method[m]]
        s = method_summary(recs)
        rows[m] = {"uar": s["uar"], "ar": s["ar"], "uar_low5": _low_uar(s), "n_targets": len(recs),
                   "n_no_estimate": s["n_no_estimate"], "median_latency_s": _median_latency(recs),
                   "stage_mean_s": _stage_means(recs)}
    ref = {(f, _instance_key(r)): r for f, r in by_method[reference]}
    ref_latency = rows[reference]["median_latency_s"]
    for m in methods:
        if m == reference:
            continue
        pairs = [(ref[(f, _instance_key(r))], r) for f, r in by_method[m] if (f, _instance_key(r)) in ref]
        paired = {}
        for name, sel in (("all", pairs), ("low5", [p for p in pairs if _decile(p[0]) in LOW_DECILES])):
            diff = paired_difference([float(a.correctness or 0.0) for a, _ in sel],
                                     [float(b.correctness or 0.0) for _, b in sel],
                                     [_decile(a) for a, _ in sel], seed=seed)
            paired[name] = {**diff, "verdict": _verdict(diff)}
        latency = rows[m]["median_latency_s"]
        rows[m]["vs_reference"] = {
            **paired, "latency_ratio": None if not latency or ref_latency is None else ref_latency / latency,
        }
    return {"reference": reference, "methods": list(methods), "rows": rows, "folders": configs,
            "low_deciles": list(LOW_DECILES), "bootstrap_seed": seed}


def _fmt(x: float | None, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _fmt_diff(d: Mapping[str, Any]) -> str:
    if d["diff"] is None:
        return "-"
    lo, hi = d["ci95"]
    text = f"{d['diff']:+.3f} [{lo:+.3f}, {hi:+.3f}]"
    return f"tie ({text})" if d["verdict"] == "tie" else text


def _count(values: Iterable[int]) -> str:
    lo, hi = min(values), max(values)
    return str(lo) if lo == hi else f"{lo}-{hi}"


#: How the protocol names a split's default target pool.
_SPLIT_POOLS = {"test": "the default unseen test-split pool", "val": "the validation-split pool (objects 301..309)"}


def protocol_lines(comparison: Mapping[str, Any], note: str = "") -> list[str]:
    """The table's protocol, read from the folders' saved sweep configs (plus ``note``)."""
    cfgs = comparison["folders"]

    def values(key: str) -> str:
        vals = []
        for c in cfgs:
            v = c.get(key)
            v = ", ".join(map(str, v)) if isinstance(v, list) else str(v)
            if v not in vals:
                vals.append(v)
        return " / ".join(vals)

    n = {m: r["n_targets"] for m, r in comparison["rows"].items()}
    objects = values("objects")
    # a folder written before the split option drew its targets from the test split
    splits = list(dict.fromkeys(str(c.get("split") or "test") for c in cfgs))
    pool = " / ".join(_SPLIT_POOLS.get(s, f"the {s}-split pool") for s in splits)
    lines = [
        f"- Sweeps: {', '.join(c['folder'] for c in cfgs)}; seeds {values('seed')}; deciles {values('deciles')} "
        f"at {values('per_decile')} instances each (one occlusion target per scene, {values('distractors')} distractors).",
        f"- Split: {' / '.join(splits)}" + (
            "; validation objects: a selection input, not a test result." if "val" in splits else "."),
        f"- Targets: {pool if objects in ('', 'None') else objects}; "
        f"{_count(n.values())} targets per method (achieved visibility deciles; fully hidden targets "
        "are no targets).",
        f"- Masks: {values('masks')} (ground-truth visible masks where gt); depth noise {values('depth_noise')}, "
        f"mask noise {values('mask_noise')}; {values('width')}x{values('height')} images.",
        "- Tuning: nothing was tuned on these targets. fpfh-icp's settings and the registration prior (runs, recipe, "
        "normals), first chosen with test-split objects among the data, were tuned again on the validation split "
        "(objects 301-309, split='val') in 0.3.0: fpfh-icp runs 8 hypotheses and the prior 5 runs, the only knobs whose "
        "paired interval lay above 0 (docs/design-decisions.md, \"Validation tuning of fpfh-icp and the prior\").",
        f"- Paired differences: {comparison['reference']} minus the row, on the same instances (folder + instance key), "
        "with 95 % stratified bootstrap intervals (2,000 resamples within each achieved decile); an interval "
        "containing 0 is a tie. Low-5: deciles 0-4 (0-50 % visible). Latency: median of the per-instance "
        f"total (model preparation excluded); ratio = {comparison['reference']} / row.",
    ]
    if note:
        lines.append(f"- Note: {note}")
    return lines


def methods_markdown(comparison: Mapping[str, Any], note: str = "", command: str = "") -> str:
    """The methods table as markdown, the protocol first."""
    ref = comparison["reference"]
    out = ["# Methods: what waldo's network earns", "", "## Protocol", "", *protocol_lines(comparison, note)]
    if command:
        out += [f"- Command: `{command}`"]
    out += ["", "## Table", "",
            f"| method | UAR | AR | UAR low-5 | n | median latency (s) | {ref} - row (UAR) | {ref} - row (low-5) | "
            f"latency {ref} / row |",
            "|---|---|---|---|---|---|---|---|---|"]
    for m in comparison["methods"]:
        r = comparison["rows"][m]
        vs = r.get("vs_reference")
        cells = ["(reference)", "", ""] if vs is None else [
            _fmt_diff(vs["all"]), _fmt_diff(vs["low5"]), _fmt(vs["latency_ratio"], 2)]
        out.append(f"| {m} | {_fmt(r['uar'])} | {_fmt(r['ar'])} | {_fmt(r['uar_low5'])} | {r['n_targets']} | "
                   f"{_fmt(r['median_latency_s'], 2)} | " + " | ".join(cells) + " |")
    out += _stage_table(comparison)
    return "\n".join(out) + "\n"


def _stage_table(comparison: Mapping[str, Any]) -> list[str]:
    """Where the time goes: mean seconds per instance per stage, for the methods that time stages."""
    staged = [m for m in comparison["methods"] if len(comparison["rows"][m].get("stage_mean_s") or {}) > 1]
    if not staged:
        return []
    stages: list[str] = []
    for m in staged:
        stages += [k for k in comparison["rows"][m]["stage_mean_s"] if k not in stages]
    stages.sort(key=lambda k: (_STAGE_ORDER.index(k) if k in _STAGE_ORDER else len(_STAGE_ORDER), k))
    out = ["", "## Where the time goes", "",
           "Mean seconds per instance in each stage (0 where an instance skipped it; model preparation, once per "
           "object, left out). The registration prior runs in a thread beside the backbone, so the stages sum to "
           "more than the wall time.", "",
           "| method | " + " | ".join(stages) + " |", "|" + "---|" * (1 + len(stages))]
    for m in staged:
        means = comparison["rows"][m]["stage_mean_s"]
        out.append(f"| {m} | " + " | ".join(_fmt(means.get(k), 3) if k in means else "-" for k in stages) + " |")
    return out


def write_comparison(
    out_dir: str | os.PathLike[str], comparison: Mapping[str, Any], note: str = "", command: str = ""
) -> tuple[Path, Path]:
    """``methods.json`` and ``methods.md`` under ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out / "methods.json", out / "methods.md"
    write_json_atomic(json_path, {**comparison, "note": note, "command": command})
    write_text_atomic(md_path, methods_markdown(comparison, note, command))
    return json_path, md_path
