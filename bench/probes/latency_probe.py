# ruff: noqa: ANN001, ANN202, ANN201, E402 - a one-off probe (docs/design-decisions.md), kept to be rerun
# mypy: disable-error-code="method-assign"
"""Where the estimator's time goes: per-stage medians (the pipeline's own ``timings_s``) and, inside
the prior, FPFH / RANSAC / ICP, over the first N images per decile of a dataset.

    python -m bench.probes.latency_probe runs/eval_unseen waldo 3 [pipeline.key=value ...]
"""
import os
import statistics
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
import yaml  # noqa: E402

import waldo.prior as prior_mod  # noqa: E402
from sim_scenes.bop import BopDataset  # noqa: E402
from tasks.evaluation.estimate import estimate_dataset, images_per_decile  # noqa: E402
from waldo.config import preset  # noqa: E402
from waldo.pipeline import WaldoEstimator  # noqa: E402

dataset_dir, method, per_decile = sys.argv[1], sys.argv[2], int(sys.argv[3])
overrides = sys.argv[4:]
torch.set_num_threads(2)  # as waldo-bench bench estimator
cfg = preset(method).replace(**{k: yaml.safe_load(v) for k, _, v in (item.partition("=") for item in overrides)})
est = WaldoEstimator(cfg, seed=0)

stages: dict[str, list[float]] = {}
inner: dict[str, list[float]] = {}


def timed(name, fn):
    def wrapper(*a, **k):
        t0 = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            inner.setdefault(name, []).append(time.perf_counter() - t0)
    return wrapper


prior_mod._fpfh_cloud = timed("fpfh_obs+model", prior_mod._fpfh_cloud)
prior_mod.point_to_plane_icp = timed("icp (per run)", prior_mod.point_to_plane_icp)
import open3d as o3d  # noqa: E402

_reg = o3d.pipelines.registration
_reg.registration_ransac_based_on_feature_matching = timed("ransac (per run)", _reg.registration_ransac_based_on_feature_matching)
orig = est.estimate


def estimate(obs, model):
    out = orig(obs, model)
    if isinstance(out, list) and out:
        for k, v in out[0].timings_s.items():
            stages.setdefault(k, []).append(v)
    return out


est.estimate = estimate
ds = BopDataset(dataset_dir)
estimate_dataset(ds, est, targets="occlusion", only_images=images_per_decile(ds, per_decile), progress=False)
for k, v in stages.items():
    print(f"{k:<20} median {1000 * statistics.median(v):7.1f} ms  mean {1000 * statistics.fmean(v):7.1f} ms  n={len(v)}")
for k, v in inner.items():
    print(f"  prior {k:<16} median {1000 * statistics.median(v):7.1f} ms  n={len(v)}")
