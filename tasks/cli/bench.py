"""``waldo-bench bench``: estimator latency per stage, peak memory, template preparation cost.

    waldo-bench bench [--methods waldo,sam6d] [--instances 20] [--threads 2] [--seed 0] [--out bench.json]
    waldo-bench bench --methods waldo,sam6d,vit-ransac,fpfh-icp --dataset DIR [--md results/bench.md]

Prints per-instance medians of every stage (preparation, backbone, coarse, hypotheses, dense
sampling, dense per refinement step, total) for each method on this machine's CPU, against the
targets (waldo <= 0.35 s, sam6d <= 0.25 s, peak memory <= 2 GB), and the one-off per-object
template cost separately (``benchmarks.estimator``).

With ``--dataset``, every method (any of ``tasks.methods``) runs over the same instances of a
BOP dataset (each image's occlusion target), each in its own process, and the command prints
median / p90 latency per instance, peak memory, UAR and AR with each figure's ratio to
``waldo``, and writes the table with the machine and command to ``--md`` (``benchmarks.methods``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``bench`` subcommand."""
    parser = subparsers.add_parser(
        "bench", help="per-stage latency of the estimators", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--methods", default="waldo,sam6d", help="comma-separated presets (default waldo,sam6d)")
    parser.add_argument("--instances", type=int, default=20, help="timed instances per method (default 20)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--weights", action="append", default=[], metavar="METHOD=PATH", help="checkpoint per method")
    parser.add_argument("--out", type=Path, default=None, help="also write the report as JSON")
    parser.add_argument("--dataset", type=Path, default=None, help="compare methods on this BOP dataset's occlusion targets")
    parser.add_argument("--per-decile", type=int, default=None, help="with --dataset: only the first N images of each decile")
    parser.add_argument("--md", type=Path, default=Path("results/bench.md"), help="with --dataset: markdown report path")
    parser.add_argument("--no-progress", action="store_true")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``waldo-bench bench``."""
    import os

    # libgomp's spinning workers collapse under CPU contention (a 2-thread estimate went from 0.56 s
    # to 7.5 s on a shared 2-core machine); passive waiting costs nothing when the cores are free.
    # Must be set before torch loads its OpenMP runtime; an explicit user setting wins.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from benchmarks.estimator import format_report, run_estimator_benchmark
    from sim_scenes.mesh_render import MeshRenderer
    from tasks.errors import TasksError
    from tasks.methods import parse_weights

    if args.threads < 1:  # torch.set_num_threads(0) raises a bare RuntimeError deep in a worker
        raise TasksError(f"--threads {args.threads}: torch needs at least one thread; pass --threads 1 or more (default 2)")
    if args.dataset is not None:
        return _run_methods(args)
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    unknown = [m for m in methods if m not in ("waldo", "sam6d")]
    if unknown or not methods:
        raise TasksError(f"--methods {args.methods!r}: bench times the presets waldo and sam6d")
    if args.instances < 1:
        raise TasksError("--instances must be at least 1")
    weights = parse_weights(args.weights)
    with MeshRenderer() as renderer:
        report = run_estimator_benchmark(
            renderer, methods, args.instances, args.seed, args.threads, weights, progress=not args.no_progress
        )
    print(format_report(report))
    if args.out is not None:
        args.out.write_text(json.dumps(report.to_json(), indent=2))
    return 0


def _run_methods(args: argparse.Namespace) -> int:
    import shlex
    import subprocess

    from benchmarks.methods import format_table, markdown_table, run_method_benchmark, write_markdown
    from tasks.methods import parse_methods, parse_weights

    methods = parse_methods(args.methods)
    weights = parse_weights(args.weights)
    results = run_method_benchmark(args.dataset, methods, weights, seed=args.seed, threads=args.threads, per_decile=args.per_decile)
    print(format_table(results))
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        commit = ""
    parts = ["waldo-bench", "bench", "--methods", ",".join(methods), "--dataset", str(args.dataset), "--seed", str(args.seed)]
    parts += [f"--weights={w}" for w in args.weights] + ([f"--per-decile={args.per_decile}"] if args.per_decile is not None else [])
    command = " ".join(shlex.quote(p) for p in parts)
    path = write_markdown(args.md, markdown_table(results, command, args.dataset, commit))
    print(f"\nwritten to {path}")
    if args.out is not None:
        import dataclasses

        args.out.write_text(json.dumps([dataclasses.asdict(r) for r in results], indent=2))
    return 0
