"""Sweep reports: summary JSON -> markdown tables and PNG plots.

The summary layout (written by the sweep, read here)::

    {"methods": {NAME: {"uar": float, "ar": float, "ar_vsd": ..., "ar_mssd": ..., "ar_mspd": ...,
                        "per_decile": [ {count, ar, ar_vsd, ar_mssd, ar_mspd} | None ] * 10,
                        "pick": {"success_rate": float | None,
                                 "per_decile": [ {count, success_rate} | None ] * 10},
                        "latency_s": {"median": float, "p90": float}}},
     "oracle_pick": {"success_rate": float | None, "per_decile": [...]},
     "base_factors": {factor: level}, "levels": {factor: [levels]},
     "factors": {FACTOR: {"levels": [...], "base_level": x,
                          "methods": {NAME: {"per_level": [{level, n_instances, uar, ar, pick_success}],
                                             "decile_ar": [[AR | None] * 10 per level],
                                             "paired_vs_base": [{level, diff, ci95, n_pairs, pick?}]}}}},
     "config": {...}}

``methods`` is the sweep's base cell (every factor at its base level); ``factors`` holds one
entry per factor swept at more than one level (the other factors at their base levels).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless; must precede pyplot
import matplotlib.pyplot as plt  # noqa: E402

__all__ = ["DECILE_LABELS", "factor_report", "level_text", "markdown_report", "write_plots"]

DECILE_LABELS = [f"{10 * d}-{10 * (d + 1)}%" for d in range(10)]


def _fmt(value: float | None, digits: int = 3) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def level_text(value: Any) -> str:
    """A factor level as text (numbers compactly, mask sources as they are)."""
    return f"{value:g}" if isinstance(value, int | float) else str(value)


def _signed(d: dict[str, Any] | None) -> str:
    if not d or d.get("diff") is None:
        return "–"
    lo, hi = d["ci95"]
    return f"{d['diff']:+.3f} [{lo:+.3f}, {hi:+.3f}]"


FACTOR_TITLES = {
    "depth_noise": "depth noise (0 = exact, 1 = default sensor model)",
    "mask_noise": "mask noise (corruption severity; 0 = ground-truth mask)",
    "distractors": "clutter (distractor objects per scene)",
    "masks": "mask source (gt = ground-truth visible mask, detector = rgbd-templates)",
}


def factor_report(summary: dict[str, Any]) -> str:
    """Per factor: UAR and pick success at each level, and the paired differences against the
    base level with their bootstrap 95 % intervals, as markdown ("" without factors)."""
    lines: list[str] = []
    base = summary.get("base_factors", {})
    cells = summary.get("cells", [])
    if len(cells) > 1:
        swept = [k for k, v in summary.get("levels", {}).items() if len(v) > 1]
        lines += ["", "## Every cell of the grid", "", "| method | " + " | ".join(swept) + " | UAR | AR | pick | instances |",
                  "|---|" + "---|" * (len(swept) + 4)]
        names = list(dict.fromkeys(m for c in cells for m in c["methods"]))
        for name in names:
            for c in cells:
                m = c["methods"].get(name)
                if m is None:
                    continue
                pick = (m.get("pick") or {}).get("success_rate")
                levels = " | ".join(level_text(c["factors"][k]) for k in swept)
                lines.append(f"| {name} | {levels} | {_fmt(m.get('uar'))} | {_fmt(m.get('ar'))} | {_fmt(pick, 2)} | {m['n_instances']} |")
    det_rows = [(c, name, m["detection"]) for c in cells for name, m in c["methods"].items() if m.get("detection")]
    if det_rows:
        c0, name0, _ = det_rows[0]
        lines += ["", "## Detector masks: detection recall per visibility decile", "",
                  "A target counts as detected when its object's best detection overlaps its visible mask with IoU >= 0.5 "
                  "(the detection every method then used; targets without a detection are misses, `not_detected`).", "",
                  "| cell | targets | recall | not detected | median IoU | " + " | ".join(DECILE_LABELS) + " |",
                  "|" + "---|" * (5 + len(DECILE_LABELS))]
        seen_cells = set()
        for c, _name, d in det_rows:
            key = tuple(sorted(c["factors"].items()))
            if key in seen_cells:
                continue  # every method of a cell saw the same detections
            seen_cells.add(key)
            label = ", ".join(f"{k} {level_text(v)}" for k, v in c["factors"].items() if k != "masks")
            per = " | ".join(_fmt(None if x is None else x["recall_iou50"], 2) for x in d["per_decile"])
            lines.append(f"| {label} | {d['count']} | {_fmt(d['recall_iou50'], 2)} | {d['not_detected']} | {_fmt(d['median_iou'], 2)} | {per} |")
    for factor, fs in summary.get("factors", {}).items():
        levels = fs["levels"]
        others = ", ".join(f"{k} {level_text(v)}" for k, v in base.items() if k != factor)
        lines += ["", f"## By {FACTOR_TITLES.get(factor, factor)}", "",
                  f"Other factors at their base levels ({others}). Differences are paired (the same instances at both "
                  f"levels), per requested decile averaged like UAR, against level {level_text(fs['base_level'])}; "
                  "[95 % bootstrap interval].", ""]
        head = " / ".join(level_text(lv) for lv in levels)
        lines += [f"| method | UAR at {factor} = {head} | pick at {head} |",
                  "|---|" + "---|" * 2]
        for name, fm in fs["methods"].items():
            uars = " / ".join(_fmt(lv["uar"]) for lv in fm["per_level"])
            picks = " / ".join(_fmt(lv["pick_success"], 2) for lv in fm["per_level"])
            lines.append(f"| {name} | {uars} | {picks} |")
        lines += ["", f"| method | {factor} | ΔUAR vs {level_text(fs['base_level'])} [95 % CI] | Δpick [95 % CI] | pairs |",
                  "|---|---|---|---|---|"]
        for name, fm in fs["methods"].items():
            for d in fm["paired_vs_base"]:
                if d["level"] == fs["base_level"]:
                    continue
                lines.append(f"| {name} | {level_text(d['level'])} | {_signed(d)} | {_signed(d.get('pick'))} | {d['n_pairs']} |")
    return "\n".join(lines) + ("\n" if lines else "")


def markdown_report(summary: dict[str, Any]) -> str:
    """Per-decile AR and UAR per method, and pick success beside the oracle, as markdown."""
    methods: dict[str, Any] = summary.get("methods", {})
    lines = ["## Pose recall per visibility decile (BOP AR = mean of VSD, MSSD, MSPD recall)", ""]
    header = "| method | UAR | AR | " + " | ".join(DECILE_LABELS) + " |"
    lines += [header, "|" + "---|" * (3 + len(DECILE_LABELS))]
    for name, m in methods.items():
        cells = [_fmt(None if d is None else d.get("ar")) for d in m.get("per_decile", [None] * 10)]
        lines.append(f"| {name} | {_fmt(m.get('uar'))} | {_fmt(m.get('ar'))} | " + " | ".join(cells) + " |")
    first: dict[str, Any] = next(iter(methods.values()), {})
    counts = first.get("per_decile", [None] * 10)
    lines.append("| *instances* | | | " + " | ".join("0" if d is None else str(d.get("count", 0)) for d in counts) + " |")
    lines += ["", "| method | AR_VSD | AR_MSSD | AR_MSPD | median s / instance | p90 s |", "|---|---|---|---|---|---|"]
    for name, m in methods.items():
        lat = m.get("latency_s") or {}
        lines.append(
            f"| {name} | {_fmt(m.get('ar_vsd'))} | {_fmt(m.get('ar_mssd'))} | {_fmt(m.get('ar_mspd'))} | "
            f"{_fmt(lat.get('median'))} | {_fmt(lat.get('p90'))} |"
        )
    picks = {name: m["pick"] for name, m in methods.items() if m.get("pick")}
    oracle = summary.get("oracle_pick")
    if picks or oracle:
        lines += ["", "## Pick success per visibility decile", "", "| grasp from | overall | " + " | ".join(DECILE_LABELS) + " |"]
        lines.append("|" + "---|" * (2 + len(DECILE_LABELS)))
        planner = (summary.get("config") or {}).get("grasp_planner")
        # with --grasp-planner the methods' picks use that planner; the oracle row is the built-in on the GT pose
        rows = [(f"{name} + {planner}" if planner else name, p) for name, p in picks.items()]
        rows += [("oracle (GT pose)", oracle)] if oracle else []
        for name, p in rows:
            cells = [_fmt(None if d is None else d.get("success_rate"), 2) for d in p.get("per_decile", [None] * 10)]
            lines.append(f"| {name} | {_fmt(p.get('success_rate'), 2)} | " + " | ".join(cells) + " |")
    if (summary.get("config") or {}).get("natural"):
        lines += ["", "## Natural visibility: AR against UAR", "",
                  "Scenes without occlusion control: visibility falls as the clutter makes it. AR pools the instances, "
                  "so the common well-visible ones dominate it; UAR weights every decile alike.", "",
                  "| method | AR | UAR | AR - UAR |", "|---|---|---|---|"]
        for name, m in methods.items():
            gap = None if m.get("ar") is None or m.get("uar") is None else m["ar"] - m["uar"]
            lines.append(f"| {name} | {_fmt(m.get('ar'))} | {_fmt(m.get('uar'))} | {_fmt(gap)} |")
    return "\n".join(lines) + "\n" + factor_report(summary)


def _decile_plot(curves: dict[str, list[float | None]], ylabel: str, ylim: tuple[float, float], title: str,
                 path: Path) -> Path:
    """One line per curve over the ten deciles (empty deciles skipped); the oracle dashed."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name, ys in curves.items():
        pts = [(x, y) for x, y in enumerate(ys) if y is not None]
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "--" if name.startswith("oracle") else "-", marker="o", label=name)
    ax.set_xticks(list(range(10)), DECILE_LABELS, rotation=45)
    ax.set_xlabel("target visibility (visib_fract decile)")
    ax.set_ylabel(ylabel)
    ax.set_ylim(*ylim)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_plots(summary: dict[str, Any], out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write recall-per-decile, pick-per-decile and AR-vs-UAR plots; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    methods = summary.get("methods", {})
    written: list[Path] = []

    curves = {name: [None if d is None else d.get("ar") for d in m.get("per_decile", [None] * 10)] for name, m in methods.items()}
    written.append(_decile_plot(curves, "AR (mean of VSD, MSSD, MSPD recall)", (0, 1), "Pose recall per visibility decile",
                                out / "recall_per_decile.png"))
    picks = {name: m["pick"] for name, m in methods.items() if m.get("pick")}
    if summary.get("oracle_pick"):
        picks["oracle (GT pose)"] = summary["oracle_pick"]
    if picks:
        curves = {name: [None if d is None else d.get("success_rate") for d in p.get("per_decile", [None] * 10)]
                  for name, p in picks.items()}
        written.append(_decile_plot(curves, "pick success rate", (0, 1.05), "Pick success per visibility decile",
                                    out / "pick_per_decile.png"))

    if methods:
        fig, ax = plt.subplots(figsize=(6, 4))
        names = list(methods)
        width = 0.38
        idx = range(len(names))
        ax.bar([i - width / 2 for i in idx], [methods[n].get("ar") or 0.0 for n in names], width, label="AR (pooled)")
        ax.bar([i + width / 2 for i in idx], [methods[n].get("uar") or 0.0 for n in names], width, label="UAR (per-decile mean)")
        ax.set_xticks(list(idx), names)
        ax.set_ylim(0, 1)
        ax.set_ylabel("recall")
        ax.legend()
        ax.set_title("AR beside UAR")
        fig.tight_layout()
        written.append(out / "ar_vs_uar.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)
    for factor, fs in summary.get("factors", {}).items():
        written += _factor_plots(factor, fs, out)
    return written


def _factor_plots(factor: str, fs: dict[str, Any], out: Path) -> list[Path]:
    """``uar_by_<factor>.png`` (UAR per level per method, with the paired intervals) and
    ``heatmap_<factor>.png`` (AR per achieved decile x level, one panel per method)."""
    import numpy as np

    levels = fs["levels"]
    names = list(fs["methods"])
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for name in names:
        fm = fs["methods"][name]
        ys = [lv["uar"] for lv in fm["per_level"]]
        base_uar = next((lv["uar"] for lv in fm["per_level"] if lv["level"] == fs["base_level"]), None)
        xs = levels if all(isinstance(v, int | float) for v in levels) else list(range(len(levels)))
        pts = [(x, y, d) for x, y, d in zip(xs, ys, fm["paired_vs_base"], strict=True) if y is not None]
        if not pts:
            continue
        err = None
        if base_uar is not None:
            lo = [max(0.0, y - (base_uar + d["ci95"][0])) if d.get("diff") is not None else 0.0 for _, y, d in pts]
            hi = [max(0.0, (base_uar + d["ci95"][1]) - y) if d.get("diff") is not None else 0.0 for _, y, d in pts]
            err = [lo, hi]
        ax.errorbar([p[0] for p in pts], [p[1] for p in pts], yerr=err, marker="o", capsize=3, label=name)
    ax.set_xlabel(FACTOR_TITLES.get(factor, factor))
    ax.set_ylabel("UAR")
    ax.set_ylim(0, 1)
    ax.set_xticks(range(len(levels)) if not all(isinstance(v, int | float) for v in levels) else levels,
                  [level_text(v) for v in levels])
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(f"UAR by {factor} (bars: paired 95 % interval vs level {level_text(fs['base_level'])})")
    fig.tight_layout()
    paths = [out / f"uar_by_{factor}.png"]
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, len(names), figsize=(2.6 * len(names) + 2.2, 3.8), squeeze=False)
    image = None
    for k, (ax, name) in enumerate(zip(axes[0], names, strict=True)):
        grid = np.array([[np.nan if v is None else v for v in row] for row in fs["methods"][name]["decile_ar"]], dtype=float)
        image = ax.imshow(grid.T, origin="lower", aspect="auto", vmin=0, vmax=1, cmap="viridis")
        ax.set_xticks(range(len(levels)), [level_text(lv) for lv in levels])
        ax.set_yticks(range(10), DECILE_LABELS if k == 0 else [], fontsize=7)  # the first panel labels the rows
        ax.set_xlabel(factor)
        ax.set_title(name)
        for (i, j), v in np.ndenumerate(grid):
            if np.isfinite(v):
                ax.text(i, j, f"{v:.2f}", ha="center", va="center", fontsize=6, color="w" if v < 0.6 else "k")
    axes[0][0].set_ylabel("achieved visibility decile")
    if image is not None:
        fig.colorbar(image, ax=axes[0].tolist(), label="AR")
    fig.suptitle(f"AR per decile x {factor} level")
    paths.append(out / f"heatmap_{factor}.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
