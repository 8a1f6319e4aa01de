"""``waldo-bench bench NAME``: the project's benchmarks, one subcommand per module of ``bench``.

    waldo-bench bench estimator [--methods waldo,sam6d] [--instances 20]   # per-stage latency, memory
    waldo-bench bench methods --dataset DIR [--methods A,B,...]            # every method side by side
    waldo-bench bench scenes [--scenes 20] [--hit-rate N]                  # scene generation speed
    waldo-bench bench scoring [--instances 1000]                           # pose-scoring speed
    waldo-bench bench envs [--oracle]                                      # environment speed, oracle picks
    waldo-bench bench sweep executors|memory|levels                        # sweep execution
    waldo-bench bench detect --dataset DIR                                 # detector speed per image
    waldo-bench bench train [--recipes A,B] [--threads 1,2] [--profile]    # training samples per second

``waldo-bench bench NAME --help`` lists a benchmark's options. Each prints its numbers on this
machine; on a shared machine see CONTRIBUTING.md on timings.
"""

from __future__ import annotations

import argparse
import importlib

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``bench`` subcommand, with one subcommand per entry of ``bench.BENCHMARKS``."""
    parser = subparsers.add_parser(
        "bench", help="benchmarks: estimator latency, methods side by side, scenes, scoring, envs, sweep, detector, training",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    benches = parser.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    for name in importlib.import_module("bench").BENCHMARKS:
        # each module imports its heavy dependencies inside run(), so building the parser stays fast
        module = importlib.import_module(f"bench.{name}")
        doc = module.__doc__ or ""
        bench = benches.add_parser(
            name, help=doc.split("\n", 1)[0].rstrip("."), description=doc,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(bench)
        bench.set_defaults(handler=module.run)
