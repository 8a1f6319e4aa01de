# ruff: noqa: E402, ANN001, ANN202, ANN201 - a probe (docs/design-decisions.md), kept to be rerun
"""Probe: where depth noise costs waldo its accuracy. The same images of a BOP dataset are estimated
with exact depth and with the sensor model's noise at LEVEL (``sim_scenes.depth_noise``, drawn per
image from a fixed seed, so the pairs are the same for every variant), and scored against the exact
ground truth. Variants differ only in the observed normals:

- ``waldo``: as shipped (central differences of the depth map, ``waldo.geometry.depth_normals``);
- ``pca-prior``: the registration prior's FPFH + ICP read PCA normals (Open3D, 30 neighbours within
  0.15 radius, oriented to the camera); the network still reads the shipped ones;
- ``pca-all``: every stage reads the PCA normals;
- ``fpfh-icp``: the classical baseline, for scale.

    python -m bench.probes.depth_noise_probe DATASET PER_DECILE LEVEL VARIANT[,VARIANT...] OUT.json
"""
import dataclasses
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch

import waldo.pipeline as pipeline_mod
from sim_scenes.bop import BopDataset
from sim_scenes.depth_noise import DepthNoiseModel, apply_depth_noise
from tasks.evaluation.estimate import estimate_dataset, images_per_decile
from tasks.evaluation.splits import warn_if_test_targets
from tasks.methods import build_estimator
from tasks.scoring import score_poses
from tasks.scoring.recall import dataset_images, load_scoring_models
from waldo.descriptors import fitted_normals
from waldo.matching import observation_prior, observed_cloud


class NoisyDepth(BopDataset):
    """The dataset with the sensor model's depth noise at ``level`` (0: exact), seeded per image."""

    def __init__(self, root, level: float) -> None:
        super().__init__(root)
        self.noise = DepthNoiseModel().at_level(level)

    def depth_m(self, scene_id, im_id):
        depth = super().depth_m(scene_id, im_id)
        return apply_depth_noise(depth, self.noise, np.random.default_rng([2026, scene_id, im_id]))


def pca_normals(obs):
    camera = -np.asarray(obs.centroid_mm, dtype=np.float64) / obs.radius_mm  # the camera in the normalised frame
    return dataclasses.replace(obs, normals=fitted_normals(obs.points, camera, radius=0.15))


def estimator_for(variant):
    if variant == "pca-prior":
        pipeline_mod.observation_prior = lambda obs, *a: observation_prior(pca_normals(obs), *a)
    elif variant == "pca-all":
        pipeline_mod.observed_cloud = lambda *a, **k: pca_normals(observed_cloud(*a, **k))
    return build_estimator("fpfh-icp" if variant == "fpfh-icp" else "waldo", seed=0)


def main():
    dataset_dir, per_decile, level, variants, out = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4].split(","), sys.argv[5]
    torch.set_num_threads(2)
    warn_if_test_targets(dataset_dir)
    clean = BopDataset(dataset_dir)
    images = dataset_images(clean, "occlusion")
    only = images_per_decile(clean, per_decile)
    scored = [im for im in images if (im.scene_id, im.im_id) in only]
    models = load_scoring_models(clean, {g.obj_id for im in scored for g in im.gts})
    results = json.load(open(out)) if os.path.exists(out) else {}
    for variant in variants:
        for lv in (0.0, level):
            key = f"{variant}@{lv:g}"
            if key in results:
                continue
            saved = (pipeline_mod.observation_prior, pipeline_mod.observed_cloud)
            est = estimator_for(variant)
            t0 = time.perf_counter()
            run = estimate_dataset(NoisyDepth(dataset_dir, lv), est, targets="occlusion", only_images=only, progress=False)
            pipeline_mod.observation_prior, pipeline_mod.observed_cloud = saved
            scores = score_poses(scored, run.rows, models, preset="occlusion")
            results[key] = {"uar": scores.uar, "per_decile_ar": [d.ar for d in scores.per_decile], "n": scores.n_targets,
                            "wall_s": time.perf_counter() - t0}
            print(f"{key:<16} UAR {scores.uar:.3f}  n={scores.n_targets}", flush=True)
            json.dump(results, open(out, "w"), indent=1)
    for variant in variants:
        a, b = results[f"{variant}@0"], results[f"{variant}@{level:g}"]
        print(f"{variant:<10} exact {a['uar']:.3f}  noise {level:g} {b['uar']:.3f}  change {b['uar'] - a['uar']:+.3f}")


if __name__ == "__main__":
    main()
