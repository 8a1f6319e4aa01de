# ruff: noqa: E402, ANN001, ANN202, ANN201 - a probe (docs/design-decisions.md), kept to be rerun
"""Probe: which score should pick the final pose among every candidate the estimator produces.
Reads ``bench.probes.guard_probe --prior-free`` pickles (both coarse passes' coarse and refined hypotheses, the
prior's RANSAC runs, each with its BOP correctness) and re-scores every candidate offline with the
observation's depth map and visible mask (read back from the dataset): Eq. 3, depth consistency
(waldo.verification) at several tolerances and powers, the observed points' inlier share and the
visible mask's coverage by the posed model. Model normals are taken from the nearest mesh face
(via a dense surface sample; the pipeline's come from the templates), so consistencies differ slightly from the pipeline's.

    python -m bench.probes.verification_probe PICKLE=DATASET [...]
"""
import os
import sys
from collections import defaultdict

os.environ.setdefault("MUJOCO_GL", "egl")

import pickle

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from bench.probes.guard_probe import _nn, uar_by_rule
from sim_scenes.bop import BopDataset
from tasks.evaluation.splits import warn_if_test_targets
from tasks.scoring.recall import visibility_decile
from waldo.verification import consistency_tolerance_mm, depth_consistency


def mask_coverage(R, t_mm, pts_mm, K, mask, stride=2):
    """(H,) share of the visible mask's pixels (every ``stride``-th) within 3 px of a projected
    model point: a pose that leaves part of the seen object uncovered explains less of it."""
    vs, us = np.nonzero(mask[::stride, ::stride])
    pix = np.stack([us * stride, vs * stride], axis=1).astype(np.float64)
    out = np.zeros(len(R))
    for h in range(len(R)):
        p = pts_mm @ R[h].T + t_mm[h]
        p = p[p[:, 2] > 1e-6]
        uv = np.stack([K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]], axis=1)
        d, _ = cKDTree(uv).query(pix, k=1)
        out[h] = float((d < 3.0).mean()) if len(pix) else 0.0
    return out


def features(rec, ds, meshes):
    scene_id, im_id, obj_id = rec["key"]
    gt = next(g for g in ds.gt(scene_id, im_id, masks=True) if g.obj_id == obj_id)
    depth = ds.depth_m(scene_id, im_id)
    K, _ = ds.camera(scene_id, im_id)
    if obj_id not in meshes:
        mesh = ds.model_mesh(obj_id)
        cloud_mm = rec["cloud"] * rec["scale"]
        dense, tri = trimesh.sample.sample_surface(mesh, 200_000, seed=0)  # nearest dense sample's face
        meshes[obj_id] = (cloud_mm, mesh.face_normals[tri[cKDTree(dense).query(cloud_mm)[1]]])
    cloud_mm, normals = meshes[obj_id]
    R = np.concatenate([rec["R"], rec["prior_R"], rec["free_R"]])
    t = np.concatenate([rec["t"], rec["prior_t"], rec["free_t"]])
    correct = np.concatenate([rec["correct"], rec["prior_correct"], rec["free_correct"]])
    t_mm = t * rec["scale"] + rec["centre"]
    # Eq. 3 and inlier shares from the observed cloud (normalised units)
    d = _nn(rec, R, t)
    tol = consistency_tolerance_mm(2 * rec["scale"])
    f = {"eq3": d.shape[1] / d.sum(axis=1).clip(1e-9)}
    for tau in (0.03, 0.06):
        f[f"inl{tau}"] = (d < tau).mean(axis=1)
    for mult in (0.5, 1.0, 2.0):
        f[f"c{mult}"] = depth_consistency(R, t_mm, cloud_mm, normals, depth, K, gt.mask_visib, tol * mult)
    f["cover"] = mask_coverage(R, t_mm, cloud_mm, K, gt.mask_visib)
    groups = np.concatenate([np.zeros(len(rec["R"]), int), np.ones(len(rec["prior_R"]), int), 2 * np.ones(len(rec["free_R"]), int)])
    return correct, f, groups, rec["K"]


def rules(f):
    eq3 = f["eq3"] / f["eq3"].max()
    out = {}
    for c in ("c0.5", "c1.0", "c2.0"):
        for pw in (0, 1, 2, 4, 8):
            out[f"eq3 x {c}^{pw}"] = eq3 * f[c] ** pw
    for pw in (1, 2, 4):
        out[f"eq3 x c1.0^2 x cover^{pw}"] = eq3 * f["c1.0"] ** 2 * f["cover"] ** pw
        out[f"inl0.03 x c1.0^{pw}"] = f["inl0.03"] * f["c1.0"] ** pw + 1e-6 * eq3
        out[f"inl0.06 x c1.0^{pw}"] = f["inl0.06"] * f["c1.0"] ** pw + 1e-6 * eq3
    out["c1.0 x cover (eq3 ties)"] = f["c1.0"] * f["cover"] + 1e-6 * eq3
    return out


def main(specs):
    for spec in specs:
        path, _, dataset = spec.partition("=")
        warn_if_test_targets(dataset)
        ds = BopDataset(dataset)
        with open(path, "rb") as fh:
            runs = pickle.load(fh)
        for name, records in runs.items():
            meshes = {}
            by_rule = defaultdict(lambda: defaultdict(list))
            for rec in records:
                correct, f, groups, K = features(rec, ds, meshes)
                dec = visibility_decile(rec["visib"])
                pipeline_set = groups != 1  # the prior's runs are not candidates of the pipeline
                by_rule["oracle (pipeline candidates)"][dec].append(correct[pipeline_set].max())
                for rule, score in rules(f).items():
                    s = np.where(pipeline_set, score, -np.inf)
                    by_rule[rule][dec].append(correct[int(np.argmax(s))])
            print(f"\n{path} {name}: {len(records)} targets")
            print("| rule | UAR | low-5 |\n|---|---|---|")
            for rule, (uar, low) in uar_by_rule(by_rule).items():
                print(f"| {rule} | {uar:.3f} | {low:.3f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
