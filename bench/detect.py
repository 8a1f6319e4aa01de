"""Detector speed per image, wall clock and CPU, with the proposals / identification split.

    waldo-bench bench detect --dataset DIR [--per-decile 2] [--method rgbd-templates] [--targets all]

Runs the detector on the first N images of each visibility decile of a BOP dataset (default 2)
and prints the median seconds per image, wall clock and this process's CPU time, with the
proposals / identification split and their shares. Template preparation and the object
signatures are one-off per object (cached) and printed apart. Numbers, not a timed unit test.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``waldo-bench bench detect``."""
    parser.add_argument("--dataset", type=Path, required=True, help="BOP dataset whose images are searched")
    parser.add_argument("--per-decile", type=int, default=2, help="the first N images of each decile (default 2)")
    parser.add_argument("--method", default="rgbd-templates", help="detector (default rgbd-templates)")
    parser.add_argument("--targets", default="all", choices=("all", "bop19", "occlusion"),
                        help="which targets file lists the objects searched (default all)")


def run(args: argparse.Namespace) -> int:
    """``waldo-bench bench detect``: detect on the chosen images and print the medians."""
    from sim_scenes.bop import BopDataset
    from sim_scenes.mesh_render import MeshRenderer
    from tasks.errors import TasksError
    from tasks.evaluation.detect import DatasetDetector, image_candidates
    from tasks.evaluation.estimate import images_per_decile

    if args.per_decile < 1:
        raise TasksError(f"--per-decile {args.per_decile}: time at least 1 image per decile")
    dataset = BopDataset(args.dataset)
    chosen = images_per_decile(dataset, args.per_decile) or set()
    by_image = image_candidates(dataset, args.targets)
    images = sorted(k for k in by_image if k in chosen)
    if not images:
        raise TasksError(f"{args.dataset}: no image of the {args.targets!r} targets in the first {args.per_decile} of any decile")
    runner = DatasetDetector(dataset, args.method)
    rows = []
    with MeshRenderer() as renderer:
        t0 = time.perf_counter()
        for key in images:
            for obj_id in by_image[key]:
                runner.model(obj_id, renderer)
        prep = time.perf_counter() - t0
        for key in images:
            result = runner.detect(*key, by_image[key], renderer)
            rows.append((result.timings, result.n_proposals, len(result.detections)))
    med = statistics.median
    wall_p, wall_i = [t.proposals_s for t, _, _ in rows], [t.identification_s for t, _, _ in rows]
    cpu_p, cpu_i = [t.proposals_cpu_s for t, _, _ in rows], [t.identification_cpu_s for t, _, _ in rows]
    share = sum(cpu_p) / max(sum(cpu_p) + sum(cpu_i), 1e-12)
    print(f"{args.method} on {len(rows)} images of {args.dataset} ({os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f})")
    print(f"{'':16}{'median s':>10}{'proposals':>11}{'identify':>10}")
    print(f"{'wall':16}{med([a + b for a, b in zip(wall_p, wall_i, strict=True)]):>10.3f}{med(wall_p):>11.3f}{med(wall_i):>10.3f}")
    print(f"{'cpu':16}{med([a + b for a, b in zip(cpu_p, cpu_i, strict=True)]):>10.3f}{med(cpu_p):>11.3f}{med(cpu_i):>10.3f}")
    print(f"CPU share: proposals {100 * share:.0f} %, identification {100 * (1 - share):.0f} %; "
          f"median {med([n for _, n, _ in rows])} proposals and {med([d for _, _, d in rows])} detections per image")
    print(f"one-off: templates + signatures of {len(runner.models)} objects {prep:.1f} s")
    return 0


if __name__ == "__main__":
    from bench.options import run_as_script

    run_as_script("detect")
