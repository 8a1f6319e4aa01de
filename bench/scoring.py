"""Pose-scoring speed (target: 1,000 instances in at most 60 s on 2 CPU cores).

    waldo-bench bench scoring [--instances 1000] [--seed 0] [--renderer]

Builds a seeded synthetic workload outside the timed region: 640x480 images with 2-4 procedural
objects each (a box, a cylinder with BOP's continuous + discrete symmetries, i.e. 630 symmetry
transforms, a 2.5k-vertex ellipsoid and a 10k-vertex bumpy sphere), the test depth
z-buffered from their renders, one estimate per instance (GT plus seeded rotation/translation
noise, a fifth of them far off). Then times ``score_image`` per image and prints the median per
instance and the total. VSD's model renders dominate; they are cut to each pose's projected
bounding box.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from sim_scenes.conventions import intrinsics_from_fovy
from sim_scenes.types import InstanceGT, ModelInfo

if TYPE_CHECKING:
    import trimesh

    from tasks.scoring.recall import ScoredPose, ScoringImage, ScoringModel

__all__ = ["BenchmarkResult", "build_workload", "run_benchmark", "benchmark_renderer", "add_arguments", "run"]


@dataclass(frozen=True)
class BenchmarkResult:
    """Timings (seconds) of one benchmark run."""

    n_instances: int
    n_images: int
    total_s: float
    median_per_instance_s: float
    median_per_image_s: float
    ar: float


def _models() -> dict[int, ScoringModel]:
    """Four procedural objects spanning the symmetry and vertex-count range of real models."""
    import trimesh

    from tasks.scoring.recall import ScoringModel

    def info(obj_id: int, mesh: trimesh.Trimesh, **sym: object) -> ModelInfo:
        lo, hi = mesh.bounds
        return ModelInfo(
            obj_id=obj_id,
            diameter_mm=float(np.linalg.norm(hi - lo)),
            min_xyz_mm=lo,
            size_xyz_mm=hi - lo,
            **sym,  # type: ignore[arg-type]
        )

    box = trimesh.creation.box(extents=(120.0, 80.0, 40.0))
    cyl = trimesh.creation.cylinder(radius=35.0, height=100.0, sections=64)
    ellipsoid = trimesh.creation.icosphere(subdivisions=4)
    ellipsoid.apply_scale((60.0, 40.0, 25.0))
    blob = trimesh.creation.icosphere(subdivisions=5, radius=40.0)
    rng = np.random.default_rng(123)  # fixed bumps: the mesh is part of the benchmark's definition
    blob.vertices *= 1.0 + 0.15 * rng.random((len(blob.vertices), 1))
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    return {
        1: ScoringModel.from_mesh(box, info(1, box)),
        2: ScoringModel.from_mesh(
            cyl,
            info(
                2,
                cyl,
                symmetries_discrete=flip[None],
                symmetries_continuous=((np.array([0.0, 0.0, 1.0]), np.zeros(3)),),
            ),
        ),
        3: ScoringModel.from_mesh(ellipsoid, info(3, ellipsoid)),
        4: ScoringModel.from_mesh(blob, info(4, blob)),
    }


def build_workload(
    n_instances: int, rng: np.random.Generator, renderer: object, width: int = 640, height: int = 480
) -> tuple[dict[int, ScoringModel], list[ScoringImage], list[ScoredPose]]:
    """Seeded images, ground truth and noisy estimates with ``n_instances`` targets in all."""
    from scipy.spatial.transform import Rotation

    from tasks.scoring.recall import ScoredPose, ScoringImage
    models = _models()
    K = intrinsics_from_fovy(45.0, width, height)
    images: list[ScoringImage] = []
    estimates: list[ScoredPose] = []
    made = 0
    im_id = 0
    with tqdm(total=n_instances, desc="building workload", unit="inst") as bar:
        while made < n_instances:
            n_obj = min(int(rng.integers(2, 5)), n_instances - made)
            obj_ids = rng.choice(sorted(models), size=n_obj, replace=False)
            gts = []
            depth = np.zeros((height, width), dtype=np.float32)
            for k, obj_id in enumerate(obj_ids):
                R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
                angle = 2 * math.pi * k / n_obj
                t = np.array([120.0 * math.cos(angle), 80.0 * math.sin(angle), rng.uniform(550.0, 900.0)])
                d = renderer.render_depth_only(models[int(obj_id)].mesh_mm, K, R, t, width, height)[0]  # type: ignore[attr-defined]
                closer = (d > 0) & ((depth == 0) | (d < depth))
                depth[closer] = d[closer]
                gts.append((int(obj_id), R, t, d))
            instances = []
            for obj_id, R, t, d in gts:
                full = d > 0
                visible = full & (depth == d)  # this object is the nearest surface there
                visib = float(visible.sum() / max(full.sum(), 1))
                instances.append(_gt(obj_id, R, t, visib))
                far = rng.random() < 0.2
                noise_R = Rotation.from_rotvec(rng.normal(size=3) * (0.6 if far else 0.05)).as_matrix()
                noise_t = rng.normal(size=3) * (60.0 if far else 4.0)
                estimates.append(ScoredPose(1, im_id, obj_id, float(rng.random()), noise_R @ R, t + noise_t))
            images.append(ScoringImage(1, im_id, K, depth, tuple(instances)))
            made += n_obj
            im_id += 1
            bar.update(n_obj)
    return models, images, estimates


def _gt(obj_id: int, R: np.ndarray, t: np.ndarray, visib: float) -> InstanceGT:
    empty = np.zeros((0, 0), dtype=bool)
    return InstanceGT(
        obj_id, R, t, empty, empty, 1, 1, 1 if visib > 0 else 0, visib, (0, 0, 1, 1), (0, 0, 1, 1)
    )


def run_benchmark(n_instances: int = 1000, seed: int = 0) -> BenchmarkResult:
    """Time scoring of ``n_instances`` synthetic targets; prints and returns the figures."""
    from sim_scenes.mesh_render import MeshRenderer
    from tasks.scoring.recall import score_image, summarize

    rng = np.random.default_rng(seed)
    with MeshRenderer() as renderer:
        models, images, estimates = build_workload(n_instances, rng, renderer)
        by_image: dict[int, list[ScoredPose]] = {}
        for e in estimates:
            by_image.setdefault(e.im_id, []).append(e)
        # warm-up: compile every model once (first-use cost, not per-instance cost)
        score_image(images[0], by_image.get(images[0].im_id, []), models, renderer)
        per_image, per_instance, scored = [], [], []
        start = time.perf_counter()
        for image in tqdm(images, desc="scoring", unit="img"):
            t0 = time.perf_counter()
            result = score_image(image, by_image.get(image.im_id, []), models, renderer)
            dt = time.perf_counter() - t0
            scored.extend(result)
            per_image.append(dt)
            if result:
                per_instance.append(dt / len(result))
        total = time.perf_counter() - start
    summary = summarize(scored, "uar") if scored else None
    bench_result = BenchmarkResult(
        n_instances=len(scored),
        n_images=len(images),
        total_s=total,
        median_per_instance_s=float(np.median(per_instance)) if per_instance else float("nan"),
        median_per_image_s=float(np.median(per_image)),
        ar=summary.ar if summary else float("nan"),
    )
    print(
        f"scored {bench_result.n_instances} instances in {bench_result.n_images} images: total {bench_result.total_s:.2f} s, "
        f"median {1000 * bench_result.median_per_instance_s:.1f} ms/instance, {1000 * bench_result.median_per_image_s:.1f} ms/image "
        f"(target: 1,000 instances <= 60 s); AR of the noisy estimates {bench_result.ar:.3f}"
    )
    return bench_result


def benchmark_renderer(repeats: int = 50, width: int = 640, height: int = 480) -> dict[str, float]:
    """Median milliseconds of ``MeshRenderer`` calls on the 10k-vertex benchmark mesh; prints them."""
    from sim_scenes.mesh_render import MeshRenderer

    mesh = _models()[4].mesh_mm
    K = intrinsics_from_fovy(45.0, width, height)
    R, t = np.eye(3), np.array([0.0, 0.0, 600.0])
    calls = {
        "rgb+depth+mask": lambda r: r.render(mesh, K, R, t, width, height),
        "depth only": lambda r: r.render_depth_only(mesh, K, R, t, width, height),
        "depth only, 160x160 roi": lambda r: r.render_depth_only(
            mesh, K, R, t, width, height, roi=(240, 160, 160, 160)
        ),
    }
    medians = {}
    with MeshRenderer() as renderer:
        renderer.render_depth_only(mesh, K, R, t, width, height)  # compile + upload once
        for name, call in calls.items():
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                call(renderer)
                times.append(time.perf_counter() - t0)
            medians[name] = 1000.0 * float(np.median(times))
    print(
        ", ".join(f"{name}: {ms:.2f} ms" for name, ms in medians.items())
        + f" (median of {repeats}, {width}x{height})"
    )
    return medians


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``waldo-bench bench scoring``."""
    parser.add_argument("--instances", type=int, default=1000, help="scored instances (default 1000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--renderer", action="store_true", help="also time MeshRenderer calls")


def run(args: argparse.Namespace) -> int:
    """``waldo-bench bench scoring``: build the workload, time the scoring, print the figures."""
    from tasks.errors import TasksError

    if args.instances < 1:
        raise TasksError(f"--instances {args.instances}: score at least 1 instance")
    if args.renderer:
        benchmark_renderer()
    run_benchmark(args.instances, args.seed)
    return 0


if __name__ == "__main__":
    from bench.options import run_as_script

    run_as_script("scoring")
