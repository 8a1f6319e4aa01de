"""Sweep execution: executors and workers, the Ray actors' memory, the cost of a factor level.

    waldo-bench bench sweep executors [--per-decile 2] [--methods fpfh-icp]
    waldo-bench bench sweep memory [--methods fpfh-icp]
    waldo-bench bench sweep levels [--per-decile 1] [--levels 3]

``executors``: the same small sweep (all deciles, ``--per-decile`` instances, picks off, no
recording) under ``--executor local`` and ``ray`` with 1 and 2 workers, each into a fresh folder
(the object cache warm). Prints wall time and instances per minute, each against local with 1
worker. Wall time includes the start-up (spawning processes or starting Ray and its actors);
start-up is measured alone as a sweep of 1 instance.

``memory``: the peak resident memory of each of 2 Ray actors after a sweep of 1 instance per
decile (for a cluster's memory request).

``levels``: the cost of a factor level against the cost of an instance: the same scenes with 1
depth-noise level and with ``--levels`` levels, in-process. (T_L - T_1) / ((L - 1) x scenes) is
the marginal cost of a level; T_1 / scenes that of an instance.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["time_sweep", "add_arguments", "run"]


def time_sweep(out: Path, **config: Any) -> float:
    """Wall time (s) of one sweep run from nothing into ``out``."""
    from tasks.sweep import SweepConfig, run_sweep

    t0 = time.perf_counter()
    run_sweep(SweepConfig(**config), out, progress=False)
    return time.perf_counter() - t0


def _executors(args: argparse.Namespace, tmp: Path) -> None:
    base = {"methods": tuple(args.methods.split(",")), "per_decile": args.per_decile, "rerun": False,
            "width": args.width, "height": args.height, "seed": 7}
    n = 10 * args.per_decile
    time_sweep(tmp / "warm", **{**base, "per_decile": 1, "deciles": (9,), "workers": 1})  # object cache, templates
    rows = []
    for executor in ("local", "ray"):
        startup = time_sweep(tmp / f"{executor}-start", **{**base, "deciles": (9,), "per_decile": 1, "workers": 2,
                                                            "executor": executor})
        for workers in (1, 2):
            wall = time_sweep(tmp / f"{executor}-{workers}", **{**base, "workers": workers, "executor": executor})
            rows.append((executor, workers, wall, startup))
    ref = rows[0][2]
    print(f"\n{n} instances, methods {args.methods}, {args.width}x{args.height}, {os.cpu_count()} CPUs")
    print("| executor | workers | wall s | instances / min | speed vs local x1 | start-up s (1 instance, 2 workers) |")
    print("|---|---|---|---|---|---|")
    for executor, workers, wall, startup in rows:
        print(f"| {executor} | {workers} | {wall:.1f} | {60 * n / wall:.1f} | {ref / wall:.2f} | {startup:.1f} |")


def _actor_memory(args: argparse.Namespace) -> None:
    """Peak RSS of sweep actors after running a few scenes (for a cluster's memory request)."""
    import functools

    from tasks.sweep import SweepConfig, default_pool, plan_instances
    from tasks.sweep.executors import RayExecutor
    from tasks.sweep.plan import work_items
    from tasks.sweep.worker import InstanceRunner

    cfg = SweepConfig(methods=tuple(args.methods.split(",")), per_decile=1, width=args.width, height=args.height, seed=7)
    pool = default_pool(cfg)
    items = work_items(cfg, plan_instances(cfg, pool), set())
    with RayExecutor(functools.partial(InstanceRunner, cfg, pool), workers=2) as ex:
        for _ in ex.run(items):
            pass
        for u in ex.usage():
            print(f"actor pid {u['pid']}: peak RSS {u['max_rss_mib']:.0f} MiB after {len(items) // 2} scenes")


def _levels(args: argparse.Namespace, tmp: Path) -> None:
    base = {"methods": tuple(args.methods.split(",")), "per_decile": args.per_decile, "rerun": False,
            "width": args.width, "height": args.height, "seed": 11, "workers": 1}
    n = 10 * args.per_decile
    time_sweep(tmp / "warm", **{**base, "per_decile": 1, "deciles": (9,)})
    one = time_sweep(tmp / "one", **base)
    levels = tuple(round(i / (args.levels - 1), 3) for i in range(args.levels))
    many = time_sweep(tmp / "many", **{**base, "depth_noise": levels})
    per_instance = one / n
    per_level = (many - one) / ((args.levels - 1) * n)
    print(f"\n{n} scenes, methods {args.methods}, {args.width}x{args.height}, in-process")
    print(f"1 level: {one:.1f} s; {args.levels} depth-noise levels {levels}: {many:.1f} s")
    print(f"cost per instance (scene + one cell): {per_instance:.2f} s; per extra level: {per_level:.2f} s "
          f"({per_level / per_instance:.2f} of an instance)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``waldo-bench bench sweep``."""
    parser.add_argument("what", choices=("executors", "memory", "levels"), help="what to measure")
    parser.add_argument("--methods", default="fpfh-icp", help="comma-separated methods swept (default fpfh-icp)")
    parser.add_argument("--per-decile", type=int, default=2, help="instances per decile (default 2)")
    parser.add_argument("--levels", type=int, default=3, help="levels: depth-noise levels of the many-level sweep (default 3)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)


def run(args: argparse.Namespace) -> int:
    """``waldo-bench bench sweep``: time the executors, the actors' memory or the factor levels."""
    from tasks.errors import TasksError

    if args.per_decile < 1:
        raise TasksError(f"--per-decile {args.per_decile}: sweep at least 1 instance per decile")
    if args.what == "levels" and args.levels < 2:
        raise TasksError(f"--levels {args.levels}: the marginal cost of a level needs at least 2 levels")
    with tempfile.TemporaryDirectory(prefix="waldo-bench-sweep-") as tmp:
        if args.what == "executors":
            _executors(args, Path(tmp))
        elif args.what == "memory":
            _actor_memory(args)
        else:
            _levels(args, Path(tmp))
    return 0


if __name__ == "__main__":
    from bench.options import run_as_script

    run_as_script("sweep")
