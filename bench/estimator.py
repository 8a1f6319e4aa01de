"""Estimator latency per stage, peak memory and the one-off template preparation cost.

    waldo-bench bench estimator [--methods waldo,sam6d] [--instances 20] [--threads 2] [--seed 0] [--out bench.json]

Prints per-instance medians of every stage (preparation, backbone, coarse, hypotheses, dense
sampling, dense per refinement step, total, cpu_total) for each method on this machine's CPU,
against the targets (waldo <= 0.35 s, sam6d <= 0.25 s, peak memory <= 2 GB), and the one-off
per-object template cost separately.

``run_estimator_benchmark(renderer)`` renders a procedural colour-patterned object (or the mesh
given) with the ``TemplateRenderer`` it is handed (waldo never imports a simulator), builds
partially occluded observations at random poses, and times ``waldo`` and ``sam6d``. Weights do
not change the amount of work, so without trained weights it measures randomly initialised
networks (and says so).
"""

from __future__ import annotations

import argparse
import json
import logging
import resource
import statistics
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from bench.options import add_estimator_options, check_threads

if TYPE_CHECKING:
    import trimesh

    from waldo.types import Observation, TemplateRenderer

__all__ = ["BenchmarkReport", "benchmark_object", "run_estimator_benchmark", "format_report", "add_arguments", "run"]

logger = logging.getLogger(__name__)

#: per-instance latency targets: waldo issue 12's (0.35 s; 0.5 s before), sam6d the original one
TARGETS_S = {"waldo": 0.35, "sam6d": 0.25}
PEAK_MEMORY_TARGET_MB = 2048.0


@dataclass(frozen=True)
class BenchmarkReport:
    """Medians in seconds per stage and method, peak RSS in MB, template costs in seconds."""

    stage_medians_s: dict[str, dict[str, float]]
    instances: int
    threads: int
    peak_rss_mb: float
    template_render_s: float
    model_features_s: dict[str, float]
    weights: dict[str, str]
    no_estimates: dict[str, int] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "stage_medians_s": self.stage_medians_s, "instances": self.instances, "threads": self.threads,
            "peak_rss_mb": self.peak_rss_mb, "template_render_s": self.template_render_s,
            "model_features_s": self.model_features_s, "weights": self.weights, "no_estimates": self.no_estimates,
        }


def benchmark_object(seed: int = 0) -> trimesh.Trimesh:
    """A 90 x 60 x 40 mm box with random vertex colours (subdivided so colours vary)."""
    import trimesh

    mesh = trimesh.creation.box(extents=(90.0, 60.0, 40.0)).subdivide().subdivide()
    rng = np.random.default_rng(seed)
    colours = rng.integers(30, 255, size=(len(mesh.vertices), 4)).astype(np.uint8)
    colours[:, 3] = 255
    mesh.visual.vertex_colors = colours
    return mesh


def _observations(renderer: TemplateRenderer, mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> list[Observation]:
    """n 640x480 views at random poses, each cut by a random half-plane (10-90 % visible)."""
    from waldo.geometry import random_rotation
    from waldo.types import Observation

    K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
    out = []
    for i in range(n):
        R = random_rotation(rng)
        t = np.array([rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(450, 750)])
        rgb, depth, mask = renderer.render(mesh, K, R, t, 640, 480)
        rows, cols = np.nonzero(mask)
        if len(rows):
            d = rng.normal(size=2)
            proj = rows * d[0] + cols * d[1]
            cut = np.quantile(proj, rng.uniform(0.1, 0.9))
            keep = proj <= cut
            occluded = mask.copy()
            occluded[rows[~keep], cols[~keep]] = False
            mask = occluded
        out.append(Observation(rgb=rgb, depth_m=depth, K=K, mask=mask, obj_id=1, im_id=i))
    return out


def run_estimator_benchmark(
    renderer: TemplateRenderer,
    methods: tuple[str, ...] = ("waldo", "sam6d"),
    n_instances: int = 20,
    seed: int = 0,
    threads: int = 2,
    weights: Mapping[str, str | Path] | None = None,
    mesh: trimesh.Trimesh | None = None,
    cache_dir: Path | None = None,
    progress: bool = True,
) -> BenchmarkReport:
    """Time every stage of each method over ``n_instances`` occluded views (after one warm-up).

    weights: method -> checkpoint path; default the shipped weights where present, else random
    initialisation (latency does not depend on the weight values).
    """
    import torch

    from waldo.checkpoint import default_weights_path
    from waldo.config import preset
    from waldo.pipeline import WaldoEstimator
    from waldo.templates import TemplateSettings, prepare_object_model
    from waldo.types import NoEstimate

    torch.set_num_threads(threads)
    rng = np.random.default_rng(seed)
    mesh = mesh if mesh is not None else benchmark_object(seed)
    t0 = time.perf_counter()
    model = prepare_object_model(mesh, 1, renderer, settings=TemplateSettings(), cache_dir=cache_dir, use_cache=False)
    template_render_s = time.perf_counter() - t0
    observations = _observations(renderer, mesh, n_instances + 1, rng)
    medians: dict[str, dict[str, float]] = {}
    features_s: dict[str, float] = {}
    used_weights: dict[str, str] = {}
    no_est: dict[str, int] = {}
    for name in methods:
        w = (weights or {}).get(name)
        if w is None:
            w = default_weights_path(name) if default_weights_path(name).is_file() else "random"
        est = WaldoEstimator(preset(name), weights=w, seed=seed)
        used_weights[name] = str(w)
        t0 = time.perf_counter()
        est.prepare(model)
        features_s[name] = time.perf_counter() - t0
        est.estimate(observations[0], model)  # warm-up: first-call allocations
        per_stage: dict[str, list[float]] = {}
        misses = 0
        for obs in tqdm(observations[1:], desc=f"bench {name}", unit="inst", disable=not progress):
            cpu0 = time.process_time()
            result = est.estimate(obs, model)
            cpu = time.process_time() - cpu0
            if isinstance(result, NoEstimate):
                misses += 1
                continue
            for stage, value in result[0].timings_s.items():
                per_stage.setdefault(stage, []).append(value)
            # process CPU time: on a machine shared with other jobs, with 1 thread this is what the
            # wall time would be on an idle core (wall time there includes waiting for the CPU)
            per_stage.setdefault("cpu_total", []).append(cpu)
        medians[name] = {stage: statistics.median(v) for stage, v in per_stage.items()}
        no_est[name] = misses
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kilobytes
    return BenchmarkReport(
        stage_medians_s=medians, instances=n_instances, threads=threads, peak_rss_mb=peak_mb,
        template_render_s=template_render_s, model_features_s=features_s, weights=used_weights, no_estimates=no_est,
    )


def format_report(report: BenchmarkReport) -> str:
    """A table of per-stage medians (ms) per method, with the targets."""
    stages: list[str] = []
    for m in report.stage_medians_s.values():
        stages += [s for s in m if s not in stages]
    names = list(report.stage_medians_s)
    lines = [
        f"per-instance medians over {report.instances} instances, {report.threads} torch threads (ms); "
        "cpu_total = process CPU time (sums over threads)"
    ]
    lines.append(f"{'stage':<16}" + "".join(f"{n:>10}" for n in names))
    for s in stages:
        lines.append(f"{s:<16}" + "".join(f"{1000 * report.stage_medians_s[n].get(s, float('nan')):>10.1f}" for n in names))
    for n in names:
        total = report.stage_medians_s[n].get("total", float("nan"))
        target = TARGETS_S.get(n)
        verdict = "" if target is None else f" (target <= {target:.2f} s: {'met' if total <= target else 'MISSED'})"
        lines.append(f"{n}: total {total:.3f} s{verdict}; weights {report.weights[n]}; no estimate {report.no_estimates.get(n, 0)}")
    lines.append(
        f"peak memory {report.peak_rss_mb:.0f} MB (target <= {PEAK_MEMORY_TARGET_MB:.0f} MB: "
        f"{'met' if report.peak_rss_mb <= PEAK_MEMORY_TARGET_MB else 'MISSED'})"
    )
    lines.append(
        f"template preparation (once per object, cached): render 42 views + model cloud {report.template_render_s:.2f} s; "
        + ", ".join(f"{n} model features {v:.2f} s" for n, v in report.model_features_s.items())
    )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``waldo-bench bench estimator``."""
    add_estimator_options(parser, "comma-separated presets, of waldo and sam6d (default waldo,sam6d)")
    parser.add_argument("--instances", type=int, default=20, help="timed instances per method (default 20)")


def run(args: argparse.Namespace) -> int:
    """``waldo-bench bench estimator``: time the presets and print the report."""
    from sim_scenes.mesh_render import MeshRenderer
    from tasks.errors import TasksError
    from tasks.methods import parse_weights

    check_threads(args.threads)
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    unknown = [m for m in methods if m not in TARGETS_S]
    if unknown or not methods:
        raise TasksError(f"--methods {args.methods!r}: the estimator benchmark times the presets waldo and sam6d; "
                         "compare other methods with waldo-bench bench methods --dataset DIR")
    if args.instances < 1:
        raise TasksError(f"--instances {args.instances}: time at least 1 instance")
    weights = parse_weights(args.weights)
    with MeshRenderer() as renderer:
        report = run_estimator_benchmark(
            renderer, methods, args.instances, args.seed, args.threads, weights, progress=not args.no_progress
        )
    print(format_report(report))
    if args.out is not None:
        args.out.write_text(json.dumps(report.to_json(), indent=2))
    return 0


if __name__ == "__main__":
    from bench.options import run_as_script

    run_as_script("estimator")
