"""What running each RANSAC + ICP run's ICP beside the next run's RANSAC saves, per method, timed
interleaved on the same instances: ``overlap`` on and off in ``WaldoEstimator`` (the registration
prior's runs) and ``FpfhIcpEstimator`` (its hypotheses), through ``+verify`` to the base method.

Every estimator runs on each instance in turn, the first to run rotating, so that the load of a
shared machine falls alike on all of them (``bench.probes.latency_cuts.Interleaved``). Printed: the
median instance time of each (template preparation excluded), the median of the per-instance ratios
overlap / sequential, the waldo / sam6d ratio with and without the overlap, and the number of
instances whose estimates differ between the two (0: the overlap changes no estimate, bit for bit).

    python -m bench.probes.overlap_probe --dataset runs/val_lat [--per-decile N] [--methods waldo,sam6d,fpfh-icp]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _same(a: Any, b: Any) -> bool:
    if not (isinstance(a, list) and isinstance(b, list)):
        return type(a) is type(b) and getattr(a, "reason", None) == getattr(b, "reason", None)
    return len(a) == len(b) and all(
        np.array_equal(x.R_cam_obj, y.R_cam_obj) and np.array_equal(x.t_cam_obj_mm, y.t_cam_obj_mm) and x.score == y.score
        for x, y in zip(a, b, strict=True)
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", type=Path, required=True, help="a BOP dataset (waldo-bench scenes --split val)")
    parser.add_argument("--per-decile", type=int, default=None, help="only the first N images of each decile")
    parser.add_argument("--methods", default="waldo,sam6d,fpfh-icp", help="comma-separated built-in methods (default waldo,sam6d,fpfh-icp)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2, as bench estimator)")
    args = parser.parse_args(argv)

    import torch

    from bench.probes.latency_cuts import Interleaved
    from sim_scenes.bop import BopDataset
    from tasks.evaluation.estimate import estimate_dataset, images_per_decile
    from tasks.methods import build_estimator

    torch.set_num_threads(args.threads)
    presets = [p.strip() for p in args.methods.split(",") if p.strip()]
    estimators = {}
    for name in presets:
        for mode in ("overlap", "sequential"):
            est = build_estimator(name, seed=0)
            inner = getattr(est, "base", est)  # a +verify wrapper's base method
            if not hasattr(inner, "overlap"):
                parser.error(f"{name} has no overlap switch (waldo presets and fpfh-icp have one)")
            inner.overlap = mode == "overlap"
            estimators[f"{name} {mode}"] = est
    inter = Interleaved(estimators)
    dataset = BopDataset(args.dataset)
    only = images_per_decile(dataset, args.per_decile)
    estimate_dataset(dataset, inter, targets="occlusion", only_images=only, progress=sys.stderr.isatty(), desc="interleaved")
    keys = sorted(inter.times[next(iter(estimators))])
    print(f"{len(keys)} instances of {args.dataset}, {args.threads} torch threads, interleaved\n")
    print("| estimator | median s | overlap / sequential (median of per-instance ratios) | estimates that differ |")
    print("|---|---|---|---|")
    for name in presets:
        on, off = inter.times[f"{name} overlap"], inter.times[f"{name} sequential"]
        ratio = statistics.median(on[k] / off[k] for k in keys)
        differ = sum(not _same(inter.results[f"{name} overlap"][k], inter.results[f"{name} sequential"][k]) for k in keys)
        print(f"| {name} sequential | {statistics.median(off.values()):.3f} | | |")
        print(f"| {name} overlap | {statistics.median(on.values()):.3f} | {ratio:.2f} | {differ} / {len(keys)} |")
    if "waldo" in presets and "sam6d" in presets:
        print()
        for mode in ("sequential", "overlap"):
            w, s = inter.times[f"waldo {mode}"], inter.times[f"sam6d {mode}"]
            print(
                f"waldo / sam6d, {mode}: ratio of medians {statistics.median(w.values()) / statistics.median(s.values()):.2f}, "
                f"median of per-instance ratios {statistics.median(w[k] / s[k] for k in keys):.2f}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
