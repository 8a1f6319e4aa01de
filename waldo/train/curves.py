"""A run's curves: ``curves.csv`` (per-step losses and accuracy proxies), ``validation.csv``
(per evaluation and set, the validation diagnostics) and ``curves.png`` plotting both; every file
written atomically, so a reader never sees half of one.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from atomic_files import atomic_open

__all__ = [
    "CURVE_COLUMNS",
    "VALIDATION_COLUMNS",
    "write_curves",
    "read_curves",
    "write_validation",
    "read_validation",
    "plot_curves",
]

#: Columns of curves.csv, in order.
CURVE_COLUMNS: tuple[str, ...] = (
    "step",
    "lr",
    "loss",
    "loss_coarse",
    "loss_dense",
    "row_acc_coarse",
    "fg_match_acc_coarse",
    "bg_acc_coarse",
    "fg_frac_coarse",
    "row_acc_dense",
    "fg_match_acc_dense",
    "bg_acc_dense",
    "fg_frac_dense",
    "visib_fract",
    "step_s",
    "data_wait_s",
)


def write_curves(path: Path, rows: list[list[float]]) -> None:
    """curves.csv: the header ``CURVE_COLUMNS``, then one row per step (6 significant digits)."""
    with atomic_open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CURVE_COLUMNS)
        for row in rows:
            w.writerow([int(row[0])] + [f"{v:.6g}" for v in row[1:]])


def read_curves(path: str | Path) -> dict[str, np.ndarray]:
    """curves.csv as column name -> (steps,) float array."""
    with Path(path).open() as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    data = np.array([[float(v) for v in r] for r in body], dtype=np.float64).reshape(-1, len(header))
    return {name: data[:, i] for i, name in enumerate(header)}


#: The validation diagnostics written per set into validation.csv (and plotted), last block of each stage.
VALIDATION_COLUMNS: tuple[str, ...] = (
    "coarse_corr_acc", "coarse_bal_acc", "coarse_occ_auc", "coarse_loss_frac",
    "dense_corr_acc", "dense_bal_acc", "dense_occ_auc", "dense_loss_frac",
    "coarse_corr_acc_no_prior", "coarse_corr_acc_prior_only", "coarse_occ_auc_no_prior",
)


def write_validation(path: Path, rows: list[dict[str, Any]]) -> None:
    """validation.csv: one row per (step, set) with every metric of every block and its SE."""
    keys = sorted({k for r in rows for k in r} - {"step", "set"})
    with atomic_open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "set", *keys])
        for r in rows:
            w.writerow([int(r["step"]), r["set"], *(f"{float(r.get(k, math.nan)):.6g}" for k in keys)])


def read_validation(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """validation.csv as set name -> column -> (evaluations,) array (``step`` included)."""
    with Path(path).open() as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    out: dict[str, dict[str, list[float]]] = {}
    for r in body:
        d = out.setdefault(r[1], {k: [] for k in header if k != "set"})
        for k, v in zip(header, r, strict=True):
            if k != "set":
                d[k].append(float(v))
    return {name: {k: np.asarray(v) for k, v in cols.items()} for name, cols in out.items()}


def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    if len(y) < 2 or window <= 1:
        return y
    ok = np.isfinite(y)
    y0 = np.where(ok, y, 0.0)
    k = np.ones(window)
    num = np.convolve(y0, k, mode="full")[: len(y)]
    den = np.convolve(ok.astype(float), k, mode="full")[: len(y)]
    return np.where(den > 0, num / np.maximum(den, 1), np.nan)


#: The fourth panel: what the network matches without the prior, with it, and what the prior alone gives.
_CORR_CURVES: tuple[tuple[str, str, str], ...] = (
    ("coarse_corr_acc_no_prior", "tab:blue", "network, prior withheld"),
    ("coarse_corr_acc_prior", "tab:red", "network with prior"),
    ("coarse_corr_acc_prior_only", "tab:grey", "prior alone"),
)


def plot_curves(csv_path: str | Path, png_path: str | Path, title: str = "") -> Path:
    """Plot losses and accuracy proxies (raw, faint, and a trailing moving average) to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = read_curves(csv_path)
    steps = c["step"]
    window = max(1, len(steps) // 20)
    val_path = Path(csv_path).with_name("validation.csv")
    val = read_validation(val_path) if val_path.is_file() else {}
    # metrics version 4: the network with and without the prior beside the prior alone
    three = any("coarse_corr_acc_no_prior" in cols for cols in val.values())
    panels = 2 + bool(val) + three
    fig, axes = plt.subplots(1, panels, figsize=(5.5 * panels, 4))
    ax1, ax2 = axes[0], axes[1]
    for name, colour in (("loss", "k"), ("loss_coarse", "tab:blue"), ("loss_dense", "tab:orange")):
        ax1.plot(steps, c[name], color=colour, alpha=0.2, lw=0.8)
        ax1.plot(steps, _smooth(c[name], window), color=colour, label=name)
    ax1.set_xlabel("step")
    ax1.set_ylabel("loss (sum over blocks)")
    ax1.legend()
    ax1.grid(alpha=0.3)
    for name, colour in (
        ("fg_match_acc_coarse", "tab:blue"),
        ("fg_match_acc_dense", "tab:orange"),
        ("bg_acc_coarse", "tab:green"),
        ("row_acc_coarse", "tab:purple"),
    ):
        ax2.plot(steps, c[name], color=colour, alpha=0.2, lw=0.8)
        ax2.plot(steps, _smooth(c[name], window), color=colour, label=name)
    ax2.set_xlabel("step")
    ax2.set_ylabel("accuracy proxy (last block)")
    ax2.set_ylim(0, 1)
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    if val:
        ax3 = axes[2]
        styles = {"seen": "-", "unseen": "--"}
        for name, cols in val.items():
            ls = styles.get(name, ":")
            for metric, colour in (
                ("coarse_corr_acc", "tab:blue"), ("dense_corr_acc", "tab:orange"),
                ("coarse_bal_acc", "tab:green"), ("coarse_occ_auc", "tab:purple"), ("coarse_loss_frac", "tab:red"),
            ):
                if metric in cols:
                    ax3.plot(cols["step"], cols[metric], ls, color=colour, marker=".", label=f"{name} {metric}")
        ax3.axhline(1.0, color="grey", lw=0.5)
        ax3.set_xlabel("step")
        ax3.set_ylabel("validation (last block; loss / no-information level)")
        ax3.set_ylim(0, 1.7)  # an untrained network's loss sits near 1.6x the no-information level
        ax3.legend(fontsize=7)
        ax3.grid(alpha=0.3)
    if three:
        ax4 = axes[3]
        for name, cols in val.items():
            ls = {"seen": "-", "unseen": "--"}.get(name, ":")
            for metric, colour, label in _CORR_CURVES:
                if metric in cols:  # rows of older metric versions are NaN and leave gaps
                    ax4.plot(cols["step"], cols[metric], ls, color=colour, marker=".", label=f"{name} {label}")
        ax4.set_xlabel("step")
        ax4.set_ylabel("validation coarse corr_acc (last block)")
        ax4.set_ylim(0, 1)
        ax4.legend(fontsize=7)
        ax4.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    png_path = Path(png_path)
    with atomic_open(png_path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=110)  # to a file object: the format is named, not read from a suffix
    plt.close(fig)
    return png_path
