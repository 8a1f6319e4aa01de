# ruff: noqa: ANN001, ANN201, E402, E731, B905 - a one-off learning probe (docs/design-decisions.md), kept to be rerun
"""Probe 3: nearest-neighbour coarse correspondence accuracy of training-free descriptors:
FPFH (geometry), dense SIFT at the points' crop pixels (texture), and both."""

import dataclasses
import sys
import time

import cv2
import numpy as np
import torch

from tasks.cli.train import VALIDATION_SEEDS, _default_cache_dir, make_sim_world
from waldo.augment import AugmentConfig
from waldo.config import preset
from waldo.sampling import farthest_point_sampling
from waldo.train.data import DataConfig, make_batch
from waldo.train.loss import correspondence_labels
from waldo.train.validation import CORR_THRESHOLD

split = sys.argv[1]
n = int(sys.argv[2])
size = int(sys.argv[3])
cfg = preset("waldo")
cfg = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, image_size=size))
world = make_sim_world(
    VALIDATION_SEEDS["unseen" if split == "test" else "seen"],
    str(_default_cache_dir()),
    40,
    640,
    480,
    None,
    split=split,
)
dcfg = DataConfig(batch_size=8, frames_reuse=1, n_template_pairs=None)
sift = cv2.SIFT_create()


def dsift(img, uv, kp_size):
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    kps = [cv2.KeyPoint(float(u), float(v), kp_size) for u, v in uv]
    _, d = sift.compute(gray, kps)
    d = d.astype(np.float32)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-6)


res = {"fpfh": [], "sift": [], "both": [], "rand": []}
t0 = time.time()
step = 0
done = 0
while done < n:
    b = make_batch(world, step, 5, cfg, dcfg, AugmentConfig.preset("none"))
    step += 1
    for s, sym in zip(b.samples, b.symmetries):
        rng = np.random.default_rng(done)
        io = farthest_point_sampling(s.obs.points, 196, rng)
        im = farthest_point_sampling(s.model.points, 196, rng)
        kp = size / 10
        so = dsift(s.obs.crop, s.obs.uv[io], kp)
        sm = np.zeros((196, 128), np.float32)
        for v in np.unique(s.model.view[im]):
            sel = s.model.view[im] == v
            sm[sel] = dsift(s.model.crops[v], s.model.uv[im][sel], kp)
        fo, fm = s.obs.descriptors[io], s.model.descriptors[im]
        fo = fo / np.maximum(np.linalg.norm(fo, axis=1, keepdims=True), 1e-6)
        fm = fm / np.maximum(np.linalg.norm(fm, axis=1, keepdims=True), 1e-6)
        po = torch.as_tensor(s.obs.points[io])[None].float()
        pm = torch.as_tensor(s.model.points[im])[None].float()
        ol, ml, oim = correspondence_labels(
            po,
            pm,
            torch.as_tensor(s.R_gt)[None].float(),
            torch.as_tensor(s.t_gt)[None].float(),
            0.15,
            torch.as_tensor(sym)[None],
        )
        fg = ol[0] > 0
        if not fg.any():
            continue
        for name, sim in (
            ("fpfh", fo @ fm.T),
            ("sift", so @ sm.T),
            ("both", fo @ fm.T + so @ sm.T),
            ("rand", rng.random((196, 196))),
        ):
            m = torch.as_tensor(sim.argmax(1))
            close = (pm[0][m][None] - oim[0]).norm(dim=-1) < CORR_THRESHOLD
            res[name].append(float(((close & fg).sum(1).float() / fg.sum(1).clamp_min(1)).max()))
        done += 1
print(
    split,
    n,
    size,
    {k: f"{np.mean(v):.3f}+-{np.std(v) / np.sqrt(len(v)):.3f}" for k, v in res.items()},
    f"{time.time() - t0:.0f}s",
    flush=True,
)
