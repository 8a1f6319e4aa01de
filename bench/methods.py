"""Every method side by side on one BOP dataset's occlusion targets: latency, memory, UAR and AR.

    waldo-bench bench methods --methods waldo,sam6d,vit-ransac,fpfh-icp --dataset DIR [--per-decile N] [--md results/bench.md]

Each method (any of ``tasks.methods``) runs in its own spawned process so that its peak memory (``ru_maxrss``) is its own;
the process estimates every occlusion target of the dataset (one per image, the instance whose
visibility the generator controlled) from the ground-truth visible mask. The main process then
scores all methods with the same BOP19 errors (``tasks.scoring``, preset ``occlusion``) and
prints latency (median, p90 per instance; template preparation excluded and reported apart),
peak memory and UAR / AR, each with its ratio to ``waldo``, and writes the table with the
machine and the command to ``--md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from atomic_files import write_text_atomic
from bench.options import add_estimator_options, check_threads

__all__ = ["MethodResult", "run_method_benchmark", "format_table", "markdown_table", "write_markdown", "add_arguments", "run"]


@dataclass(frozen=True)
class MethodResult:
    method: str
    n_instances: int
    n_estimates: int
    median_s: float | None
    p90_s: float | None
    peak_rss_mb: float
    template_s: float
    uar: float
    ar: float
    per_decile_ar: list[float | None]


def _run_one(dataset_dir: str, method: str, weights: str | None, seed: int, threads: int,
             only: set[tuple[int, int]] | None) -> dict[str, Any]:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    torch.set_num_threads(threads)
    from sim_scenes.bop import BopDataset
    from tasks.evaluation.estimate import estimate_dataset
    from tasks.methods import build_estimator

    dataset = BopDataset(dataset_dir)
    estimator = build_estimator(method, weights=weights, seed=seed)
    run = estimate_dataset(dataset, estimator, targets="occlusion", seed=seed, only_images=only, progress=True, desc=method)
    rows = [(r.scene_id, r.im_id, r.obj_id, r.score, np.asarray(r.R_cam_obj).tolist(), np.asarray(r.t_cam_obj_mm).tolist(), r.time_s)
            for r in run.rows]
    return {
        "rows": rows,
        "times": run.instance_times_s,
        "n_instances": run.n_instances,
        "template_s": float(sum(run.template_preparation_s.values())),
        "peak_rss_mb": _peak_rss_mb(),
    }


def _peak_rss_mb() -> float:
    """This process's peak resident memory (MB).

    ``VmHWM`` belongs to the process's own address space; ``ru_maxrss`` would not do here, since
    Linux carries it over fork + exec, so a spawned worker would report its parent's peak.
    """
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_method_benchmark(
    dataset_dir: str | os.PathLike[str],
    methods: list[str],
    weights: dict[str, str] | None = None,
    seed: int = 0,
    threads: int = 2,
    per_decile: int | None = None,
) -> list[MethodResult]:
    """Estimate and score every method on the dataset's occlusion targets (one process per method).

    ``per_decile``: only the first N images of each visibility decile (None: every image).
    """
    from sim_scenes.bop import BopDataset
    from tasks.evaluation.estimate import images_per_decile
    from tasks.scoring import ScoredPose, score_poses
    from tasks.scoring.recall import dataset_images, load_scoring_models

    weights = weights or {}
    ctx = get_context("spawn")
    dataset = BopDataset(dataset_dir)
    only = images_per_decile(dataset, per_decile)
    images = [im for im in dataset_images(dataset, "occlusion") if only is None or (im.scene_id, im.im_id) in only]
    models = load_scoring_models(dataset, {g.obj_id for im in images for g in im.gts})
    results = []
    for method in methods:
        with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
            out = pool.submit(_run_one, str(dataset_dir), method, weights.get(method), seed, threads, only).result()
        rows = [ScoredPose(s, i, o, sc, np.asarray(R), np.asarray(t), tm) for s, i, o, sc, R, t, tm in out["rows"]]
        scores = score_poses(images, rows, models, preset="occlusion")
        times = out["times"]
        results.append(
            MethodResult(
                method=method,
                n_instances=int(out["n_instances"]),
                n_estimates=len(rows),
                median_s=float(np.median(times)) if times else None,
                p90_s=float(np.percentile(times, 90)) if times else None,
                peak_rss_mb=float(out["peak_rss_mb"]),
                template_s=float(out["template_s"]),
                uar=float(scores.uar),
                ar=float(scores.ar),
                per_decile_ar=[d.ar for d in scores.per_decile],
            )
        )
    return results


def _ratio(value: float | None, ref: float | None) -> str:
    if value is None or ref is None or ref == 0:
        return "–"
    return f"{value / ref:.2f}x"


def _rows(results: list[MethodResult]) -> list[list[str]]:
    ref = next((r for r in results if r.method == "waldo"), results[0])
    out = []
    for r in results:
        out.append([
            r.method,
            f"{r.n_estimates}/{r.n_instances}",
            f"{r.uar:.3f} ({_ratio(r.uar, ref.uar)})",
            f"{r.ar:.3f} ({_ratio(r.ar, ref.ar)})",
            "–" if r.median_s is None else f"{r.median_s:.3f} ({_ratio(r.median_s, ref.median_s)})",
            "–" if r.p90_s is None else f"{r.p90_s:.3f} ({_ratio(r.p90_s, ref.p90_s)})",
            f"{r.peak_rss_mb:.0f} ({_ratio(r.peak_rss_mb, ref.peak_rss_mb)})",
            f"{r.template_s:.1f}",
        ])
    return out


HEADER = ["method", "estimates", "UAR (vs waldo)", "AR (vs waldo)", "median s/inst", "p90 s/inst", "peak RSS MB", "templates s"]


def format_table(results: list[MethodResult]) -> str:
    rows = [HEADER, *_rows(results)]
    widths = [max(len(row[i]) for row in rows) for i in range(len(HEADER))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)) for row in rows)


def markdown_table(results: list[MethodResult], command: str, dataset_dir: str | os.PathLike[str], commit: str = "") -> str:
    lines = [
        "# Method benchmark",
        "",
        f"- command: `{command}`",
        f"- dataset: `{dataset_dir}` (occlusion targets, ground-truth visible masks)",
        f"- machine: {platform.machine()}, {os.cpu_count()} CPU cores, {platform.system()} {platform.release()}, "
        f"Python {platform.python_version()}",
        f"- date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}" + (f", commit `{commit}`" if commit else ""),
        "- latency: per instance, template preparation (once per object, cached) excluded; ratios are to waldo",
        "",
        "| " + " | ".join(HEADER) + " |",
        "|" + "---|" * len(HEADER),
    ]
    lines += ["| " + " | ".join(row) + " |" for row in _rows(results)]
    lines += ["", "Per-decile AR (0 = 0-10 % visible):", "", "| method | " + " | ".join(str(d) for d in range(10)) + " |",
              "|" + "---|" * 11]
    for r in results:
        lines.append(f"| {r.method} | " + " | ".join("–" if v is None else f"{v:.2f}" for v in r.per_decile_ar) + " |")
    return "\n".join(lines) + "\n"


def write_markdown(path: str | os.PathLike[str], text: str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, text)
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``waldo-bench bench methods``."""
    parser.add_argument("--dataset", type=Path, required=True, help="BOP dataset whose occlusion targets every method estimates")
    add_estimator_options(parser, "comma-separated methods, any of tasks.methods (default waldo,sam6d)")
    parser.add_argument("--per-decile", type=int, default=None, help="only the first N images of each decile")
    parser.add_argument("--md", type=Path, default=Path("results/bench.md"), help="markdown report path (default results/bench.md)")


def run(args: argparse.Namespace) -> int:
    """``waldo-bench bench methods``: benchmark, print the table, write ``--md`` (and ``--out``)."""
    import shlex
    import subprocess

    from tasks.methods import parse_methods, parse_weights

    check_threads(args.threads)
    methods = parse_methods(args.methods)
    weights = parse_weights(args.weights)
    results = run_method_benchmark(args.dataset, methods, weights, seed=args.seed, threads=args.threads, per_decile=args.per_decile)
    print(format_table(results))
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        commit = ""
    parts = ["waldo-bench", "bench", "methods", "--methods", ",".join(methods), "--dataset", str(args.dataset), "--seed", str(args.seed)]
    parts += [f"--weights={w}" for w in args.weights] + ([f"--per-decile={args.per_decile}"] if args.per_decile is not None else [])
    command = " ".join(shlex.quote(p) for p in parts)
    path = write_markdown(args.md, markdown_table(results, command, args.dataset, commit))
    print(f"\nwritten to {path}")
    if args.out is not None:
        args.out.write_text(json.dumps([dataclasses.asdict(r) for r in results], indent=2))
    return 0


if __name__ == "__main__":
    from bench.options import run_as_script

    run_as_script("methods")
