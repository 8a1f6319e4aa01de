"""Grasp planners side by side on the same scenes: pick success per visibility decile
(``waldo-bench compare --picks``).

A sweep's ``--grasp-planner`` is one of its outcome settings, so two planners are two sweep
folders of the same plan (same seed, deciles, counts, objects, clutter, image size and robot):
their scenes, estimates and oracle picks are the same, and only the methods' picks differ. This
module checks that, then sets each folder's method picks (labelled "method + planner") per
visibility decile beside the oracle (the built-in planner on the true pose), and gives the paired
difference of every later folder's pick success against the first folder's, per method, with its
95 % bootstrap interval stratified by decile (``tasks.sweep.summary.paired_difference``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from atomic_files import write_text_atomic
from tasks.errors import TasksError
from tasks.sweep.compare import _instance_key, load_base_records
from tasks.sweep.config import N_DECILES
from tasks.sweep.records import write_json_atomic
from tasks.sweep.summary import achieved_decile, paired_difference

__all__ = ["compare_picks", "picks_markdown", "write_picks"]

#: the settings that must agree for two folders to hold the same scenes
_SAME_SCENES = ("seed", "deciles", "per_decile", "objects", "meshes", "natural", "width", "height", "distractors", "robot")


def _read_json(path: Path, what: str) -> dict[str, Any]:
    if not path.is_file():
        raise TasksError(f"{path.parent}: no {path.name}; pass a folder written by `waldo-bench sweep --pick --out {path.parent}` ({what})")
    return json.loads(path.read_text(encoding="utf-8"))


def _planner(config: Mapping[str, Any]) -> str:
    return str(config.get("grasp_planner") or "pose")


def compare_picks(folders: Sequence[str | os.PathLike[str]], seed: int = 0) -> dict[str, Any]:
    """The pick comparison of sweep folders that hold the same scenes (module docstring)."""
    paths = [Path(f) for f in folders]
    if len(paths) < 2:
        raise TasksError("--picks compares grasp planners: pass two or more sweep folders of the same plan, one per planner")
    configs = [_read_json(p / "sweep_config.json", "its settings") for p in paths]
    summaries = [_read_json(p / "summary.json", "its summary") for p in paths]
    for p, c in zip(paths[1:], configs[1:], strict=True):
        differ = [k for k in _SAME_SCENES if c.get(k) != configs[0].get(k)]
        if differ:
            raise TasksError(
                f"{p} and {paths[0]} differ in {', '.join(differ)}: their scenes are not the same; "
                "sweep every planner with the same settings but --grasp-planner"
            )
        if not c.get("pick"):
            raise TasksError(f"{p} ran without --pick: it holds no grasps to compare")
    rows: list[dict[str, Any]] = []
    for p, c, s in zip(paths, configs, summaries, strict=True):
        for method, m in (s.get("methods") or {}).items():
            if m.get("pick"):
                rows.append({"label": f"{method} + {_planner(c)}", "folder": str(p), "method": method,
                             "planner": _planner(c), "pick": m["pick"]})
    oracle = summaries[0].get("oracle_pick")
    base = load_base_records(paths[0])
    differences = []
    for p, c in zip(paths[1:], configs[1:], strict=True):
        other = load_base_records(p)
        for method, recs in base.items():
            mine = {_instance_key(r): (achieved_decile(r), r.pick) for r in recs if r.pick is not None}
            theirs = {_instance_key(r): r.pick for r in other.get(method, []) if r.pick is not None}
            keys = sorted(mine.keys() & theirs.keys())
            if not keys:
                continue
            diff = paired_difference(
                [float(theirs[k]["success"]) for k in keys], [float(mine[k][1]["success"]) for k in keys],
                [mine[k][0] for k in keys], seed=seed,
            )
            differences.append({"method": method, "planner": _planner(c), "against": _planner(configs[0]), **diff})
    return {"folders": [str(p) for p in paths], "rows": rows, "oracle_pick": oracle, "differences": differences,
            "settings": {k: configs[0].get(k) for k in _SAME_SCENES}}


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def picks_markdown(comparison: Mapping[str, Any], command: str = "") -> str:
    """The pick comparison as markdown: settings, the per-decile table, the paired differences."""
    s = comparison["settings"]
    clutter = s.get("distractors")
    clutter = ", ".join(map(str, clutter)) if isinstance(clutter, list) else clutter
    lines = ["# Grasp planners on the same scenes", "",
             f"- Sweeps: {', '.join(comparison['folders'])}; seed {s.get('seed')}, {s.get('per_decile')} scenes per decile, "
             f"{clutter} distractors, robot {s.get('robot') or 'floating'}; the same scenes, estimates and oracle "
             "picks in every folder, only the planner of the methods' picks differs.",
             "- The oracle is the built-in planner on the ground-truth pose. Deciles are the target's achieved visibility.",
             "- Paired differences: the later planner minus the first on the same scenes, 95 % bootstrap interval "
             "stratified by decile; an interval containing 0 is a tie."]
    if command:
        lines.append(f"- Command: `{command}`")
    labels = [f"{10 * d}-{10 * (d + 1)}%" for d in range(N_DECILES)]
    lines += ["", "| grasp from | overall | " + " | ".join(labels) + " |", "|" + "---|" * (2 + N_DECILES)]
    rows = [(r["label"], r["pick"]) for r in comparison["rows"]]
    rows += [("oracle (GT pose)", comparison["oracle_pick"])] if comparison.get("oracle_pick") else []
    for label, p in rows:
        cells = [_fmt(None if d is None else d.get("success_rate")) for d in p.get("per_decile", [None] * N_DECILES)]
        lines.append(f"| {label} | {_fmt(p.get('success_rate'))} | " + " | ".join(cells) + " |")
    if comparison["differences"]:
        lines += ["", "| method | planner - first planner | pick success difference [95 % CI] | pairs |", "|---|---|---|---|"]
        for d in comparison["differences"]:
            lo, hi = d["ci95"]
            tie = "tie: " if lo is not None and lo <= 0.0 <= hi else ""
            lines.append(f"| {d['method']} | {d['planner']} - {d['against']} | {tie}{d['diff']:+.3f} [{lo:+.3f}, {hi:+.3f}] | {d['n_pairs']} |")
    return "\n".join(lines) + "\n"


def write_picks(out_dir: str | os.PathLike[str], comparison: Mapping[str, Any], command: str = "") -> tuple[Path, Path]:
    """``picks.json`` and ``picks.md`` under ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out / "picks.json", out / "picks.md"
    write_json_atomic(json_path, {**comparison, "command": command})
    write_text_atomic(md_path, picks_markdown(comparison, command))
    return json_path, md_path
