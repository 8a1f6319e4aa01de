"""What each sensor condition costs each method, paired on the same scenes (``waldo-bench compare --losses``).

A sensor sweep evaluates every scene in every cell of its sensor factors (depth noise, mask noise,
mask source), so a condition's cost is paired: for each method and each *condition* (a cell that
differs from the base cell in exactly one sensor factor: depth noise 0.5 alone, mask noise 0.5
alone, detector masks alone; crossed cells are left out), the loss is the condition's UAR minus
the base cell's on the scenes where the method has both, with its 95 % stratified bootstrap
interval (``tasks.sweep.summary.paired_difference``: instances resampled within their achieved
decile). For the reference method against every other one, the *difference of losses* on the
scenes where both have both cells: the reference's loss minus the row's, per scene
``(ref_cond - ref_base) - (row_cond - row_base)``; >= 0 means the reference loses no more than the
row. An interval containing 0 is a tie. And the reference against every other row within each cell
(the base and each condition): the paired difference of the two on the same scenes.

``best_of``: methods whose per-scene best (by the ground truth, in each cell) is added as a row,
``"best of A / B"``: what a perfect choice between them would score, e.g. waldo's two halves
(``waldo-nonet``, the prior alone, and ``waldo-noprior``, the network alone), so that the
reference minus it is what the reference's own ranking gives away.

Scenes are matched by folder and instance id, at the base level of the non-sensor factors
(distractors). A miss counts as correctness 0, as in UAR; a scene that could not be generated and
a fully hidden target are left out, as the sweep's summary does. Reads records only.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from atomic_files import write_text_atomic
from tasks.errors import TasksError
from tasks.sweep.config import ORACLE
from tasks.sweep.records import RecordStore, sweep_records, write_json_atomic
from tasks.sweep.summary import achieved_decile, base_levels, factors_of, is_target, paired_difference

__all__ = ["SENSOR_FACTORS", "compare_losses", "losses_markdown", "write_losses"]

#: the factors a condition may change (the rest stay at their base level)
SENSOR_FACTORS = ("depth_noise", "mask_noise", "masks")


def _condition_name(factor: str, level: Any) -> str:
    if factor == "depth_noise":
        return f"depth noise {level:g}"
    if factor == "mask_noise":
        return f"mask noise {level:g}"
    return f"{level} masks"


def _read(folders: Sequence[str | os.PathLike[str]]) -> tuple[dict[tuple[Any, ...], float], dict[tuple[str, str], int], dict[str, Any], dict[str, set[Any]]]:
    """(scores by (folder, instance, cell, method), achieved decile by (folder, instance), base levels, levels found)."""
    scores: dict[tuple[Any, ...], float] = {}
    deciles: dict[tuple[str, str], int] = {}
    levels: dict[str, set[Any]] = {}
    rows = []
    for folder in folders:
        path = Path(folder) / "records.jsonl"
        if not path.is_file():
            raise TasksError(f"{folder}: no records.jsonl; pass a folder written by `waldo-bench sweep --out {folder}`")
        for r in sweep_records(RecordStore(path)):
            if r.method == ORACLE or r.status == "no_scene" or not is_target(r):
                continue
            f = factors_of(r)
            for k, v in f.items():
                if v is not None:
                    levels.setdefault(k, set()).add(v)
            rows.append((str(folder), r, f))
    base = base_levels({k: sorted(v, key=str) for k, v in levels.items()})
    for folder, r, f in rows:
        if any(f.get(k) != base.get(k) for k in base if k not in SENSOR_FACTORS):
            continue  # another distractor level: another scene
        cell = tuple(f.get(k) for k in SENSOR_FACTORS)
        scores[(folder, r.instance_id, cell, r.method)] = float(r.correctness or 0.0)
        deciles[(folder, r.instance_id)] = achieved_decile(r)
    return scores, deciles, base, levels


def _uar(values: Sequence[float], strata: Sequence[int]) -> float | None:
    by: dict[int, list[float]] = {}
    for v, s in zip(values, strata, strict=True):
        by.setdefault(s, []).append(v)
    return float(sum(sum(v) / len(v) for v in by.values()) / len(by)) if by else None


def compare_losses(
    folders: Sequence[str | os.PathLike[str]], methods: Sequence[str], reference: str = "waldo", seed: int = 0,
    best_of: Sequence[str] = (),
) -> dict[str, Any]:
    """The losses (see the module docstring) of ``methods`` over the sensor sweeps in ``folders``,
    with the per-scene best of ``best_of`` as one more row when given."""
    if reference not in methods:
        raise TasksError(f"--reference {reference!r} is not among --methods {','.join(methods)}; add it")
    if len(best_of) == 1:
        raise TasksError(f"--best-of {best_of[0]}: name at least two methods to take the per-scene best of")
    scores, deciles, base, levels = _read(folders)
    found = sorted({m for (_, _, _, m) in scores})
    missing = [m for m in [*methods, *best_of] if m not in found]
    if missing:
        raise TasksError(f"methods {missing} have no records in {', '.join(map(str, folders))}; they hold {found}")
    methods = list(methods)
    if best_of:
        name = "best of " + " / ".join(best_of)
        keys = {(f, i, c) for (f, i, c, m) in scores if m == best_of[0]}
        for f, i, c in keys:
            if all((f, i, c, m) in scores for m in best_of):
                scores[(f, i, c, name)] = max(scores[(f, i, c, m)] for m in best_of)
        methods.append(name)
    base_cell = tuple(base.get(k) for k in SENSOR_FACTORS)
    conditions = []
    for i, k in enumerate(SENSOR_FACTORS):
        for level in sorted(levels.get(k, ()), key=str):
            if level != base.get(k):
                changed = list(base_cell)
                changed[i] = level
                conditions.append((_condition_name(k, level), tuple(changed)))
    if not conditions:
        raise TasksError(f"{', '.join(map(str, folders))}: only the base sensor cell was swept; "
                         "sweep more than one level of depth_noise, mask_noise or masks")
    scenes = sorted(deciles)

    def values(method: str, cell: tuple[Any, ...], keep: list[tuple[str, str]]) -> list[float]:
        return [scores[(*s, cell, method)] for s in keep]

    def both(method: str, cell: tuple[Any, ...]) -> list[tuple[str, str]]:
        return [s for s in scenes if (*s, base_cell, method) in scores and (*s, cell, method) in scores]

    out_methods: dict[str, Any] = {}
    for m in methods:
        base_keep = [s for s in scenes if (*s, base_cell, m) in scores]
        row: dict[str, Any] = {"base": {"uar": _uar(values(m, base_cell, base_keep), [deciles[s] for s in base_keep]), "n": len(base_keep)}}
        for name, cell in conditions:
            keep = both(m, cell)
            strata = [deciles[s] for s in keep]
            row[name] = {
                "uar": _uar(values(m, cell, keep), strata),
                "loss": paired_difference(values(m, cell, keep), values(m, base_cell, keep), strata, seed=seed),
            }
        out_methods[m] = row
    diffs: dict[str, Any] = {}
    for m in methods:
        if m == reference:
            continue
        diffs[m] = {}
        for name, cell in conditions:
            row_scenes = set(both(m, cell))
            keep = [s for s in both(reference, cell) if s in row_scenes]
            ref_loss = [a - b for a, b in zip(values(reference, cell, keep), values(reference, base_cell, keep), strict=True)]
            row_loss = [a - b for a, b in zip(values(m, cell, keep), values(m, base_cell, keep), strict=True)]
            diffs[m][name] = paired_difference(ref_loss, row_loss, [deciles[s] for s in keep], seed=seed)
    gaps: dict[str, Any] = {}
    for m in methods:
        if m == reference:
            continue
        gaps[m] = {}
        for name, cell in [("base", base_cell), *conditions]:
            keep = [s for s in scenes if (*s, cell, reference) in scores and (*s, cell, m) in scores]
            gaps[m][name] = paired_difference(values(reference, cell, keep), values(m, cell, keep), [deciles[s] for s in keep], seed=seed)
    return {
        "folders": [str(f) for f in folders], "methods": list(methods), "reference": reference,
        "best_of": list(best_of), "difference_per_cell": gaps,
        "base_cell": dict(zip(SENSOR_FACTORS, base_cell, strict=True)), "conditions": [n for n, _ in conditions],
        "scenes": len(scenes), "per_method": out_methods, "difference_of_losses": diffs, "bootstrap_seed": seed,
    }


def _fmt(d: Mapping[str, Any]) -> str:
    if d["diff"] is None:
        return "no pairs"
    lo, hi = d["ci95"]
    text = f"{d['diff']:+.3f} [{lo:+.3f}, {hi:+.3f}]"
    return f"tie ({text})" if lo <= 0.0 <= hi else text


def losses_markdown(result: Mapping[str, Any], note: str = "", command: str = "") -> str:
    """The losses table (protocol first), as ``write_losses`` writes it."""
    conds = result["conditions"]
    ref = result["reference"]
    lines = ["# What each sensor condition costs, paired on the same scenes", ""]
    lines += [f"- Sweeps: {', '.join(f'`{f}`' for f in result['folders'])}; {result['scenes']} scenes; "
              "base cell " + ", ".join(f"{k} {v}" for k, v in result["base_cell"].items()) + ".",
              "- A loss is the condition's UAR minus the base cell's on the scenes where the method has both "
              "(95 % bootstrap interval stratified by achieved decile); crossed cells are left out.",
              f"- Difference of losses: `{ref}`'s loss minus the row's on the same scenes (>= 0: `{ref}` loses "
              "no more). An interval containing 0 is a tie."]
    if note:
        lines.append(f"- {note}")
    if command:
        lines.append(f"- Made by `{command}`.")
    lines += ["", "## UAR per cell (the same scenes in every cell)", "",
              "| method | base | " + " | ".join(conds) + " |", "|---|---|" + "---|" * len(conds)]
    for m, row in result["per_method"].items():
        cells = ["-" if row[c]["uar"] is None else f"{row[c]['uar']:.3f}" for c in conds]
        base = row["base"]["uar"]
        lines.append(f"| `{m}` | {'-' if base is None else f'{base:.3f}'} | " + " | ".join(cells) + " |")
    lines += ["", "## Loss: the condition minus the base cell, same scenes [95 % CI]", "",
              "| method | " + " | ".join(conds) + " |", "|---|" + "---|" * len(conds)]
    for m, row in result["per_method"].items():
        lines.append(f"| `{m}` | " + " | ".join(_fmt(row[c]["loss"]) for c in conds) + " |")
    lines += ["", f"## Difference of losses: `{ref}`'s loss minus the row's", "",
              "| row | " + " | ".join(conds) + " |", "|---|" + "---|" * len(conds)]
    for m, row in result["difference_of_losses"].items():
        lines.append(f"| `{ref}` - `{m}` | " + " | ".join(_fmt(row[c]) for c in conds) + " |")
    lines += ["", f"## `{ref}` minus the row within each cell, same scenes", "",
              "| row | base | " + " | ".join(conds) + " |", "|---|---|" + "---|" * len(conds)]
    for m, row in result["difference_per_cell"].items():
        lines.append(f"| `{ref}` - `{m}` | " + " | ".join(_fmt(row[c]) for c in ["base", *conds]) + " |")
    return "\n".join(lines) + "\n"


def write_losses(result: Mapping[str, Any], out: str | os.PathLike[str], note: str = "", command: str = "") -> tuple[Path, Path]:
    """``losses.json`` and ``losses.md`` under ``out`` (atomic writes)."""
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    js, md = out_dir / "losses.json", out_dir / "losses.md"
    write_json_atomic(js, dict(result))
    write_text_atomic(md, losses_markdown(result, note, command))
    return js, md
