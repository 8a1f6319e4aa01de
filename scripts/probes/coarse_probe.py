# ruff: noqa: ANN001, ANN201, E402, E731, B905 - a one-off learning probe (docs/design-decisions.md), kept to be rerun
"""Probe: does the coarse matcher learn when trained coarse-only on a cached pool (no backbone)?"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

from tasks.cli.train import VALIDATION_SEEDS, _default_cache_dir, make_sim_world
from waldo.augment import AugmentConfig
from waldo.config import preset
from waldo.model.factory import build_network
from waldo.sampling import farthest_point_sampling
from waldo.train.data import DataConfig, make_batch
from waldo.train.loss import correspondence_labels, matching_loss
from waldo.train.validation import _per_sample_metrics

OUT = Path(__file__).parent if len(sys.argv) < 8 else Path(sys.argv[7])
NO, NM = 512, 1024


def build_pool(name: str, split: str, seed: int, n: int, aug: str) -> Path:
    path = OUT / f"pool_{name}.npz"
    if path.exists():
        return path
    cfg = preset("waldo")
    world = make_sim_world(seed, str(_default_cache_dir()), 40, 640, 480, None, split=split)
    dcfg = DataConfig(batch_size=8, frames_reuse=4 if aug != "none" else 1, n_template_pairs=2)
    acfg = AugmentConfig.preset(aug)
    keys = ("op", "on", "orgb", "od", "mp", "mn", "mrgb", "md", "R", "t", "sym")
    store: dict[str, list] = {k: [] for k in keys}
    t0 = time.time()
    step = 0
    while len(store["R"]) < n:
        b = make_batch(world, step, seed, cfg, dcfg, acfg)
        for s, sym in zip(b.samples, b.symmetries, strict=True):
            rng = np.random.default_rng([seed, len(store["R"])])
            io = rng.choice(len(s.obs.points), NO, replace=False)
            im = rng.choice(len(s.model.points), NM, replace=False)
            for k, arr in (
                ("op", s.obs.points[io]),
                ("on", s.obs.normals[io]),
                ("orgb", s.obs.rgb[io]),
                ("od", s.obs.descriptors[io].astype(np.float16)),
                ("mp", s.model.points[im]),
                ("mn", s.model.normals[im]),
                ("mrgb", s.model.rgb[im]),
                ("md", s.model.descriptors[im].astype(np.float16)),
                ("R", s.R_gt),
                ("t", s.t_gt),
            ):
                store[k].append(arr)
            S = np.tile(np.eye(4, dtype=np.float32), (64, 1, 1))
            S[: len(sym)] = sym
            store["sym"].append(S)
        step += 1
        print(f"pool {name}: {len(store['R'])}/{n} {time.time() - t0:.0f}s", flush=True)
    np.savez(path, **{k: np.stack(v[:n]) for k, v in store.items()})
    return path


def load(path: Path) -> dict[str, torch.Tensor]:
    z = np.load(path)
    return {k: torch.as_tensor(z[k]).float() for k in z.files}


def coarse_sets(pool, idx, rng, nc=196):
    """Farthest-point coarse indices of both sides, and a gather of any pool array at them."""
    ci_o = np.stack([farthest_point_sampling(pool["op"][i].numpy(), nc, rng) for i in idx])
    ci_m = np.stack([farthest_point_sampling(pool["mp"][i].numpy(), nc, rng) for i in idx])

    def g(key, ci):
        x = pool[key][idx]
        it = torch.as_tensor(ci)
        return torch.gather(x, 1, it[..., None].expand(*it.shape, x.shape[-1]))

    return ci_o, ci_m, g


def coarse_forward(net, pool, idx, rng, nc=196, all_blocks=True):
    B = len(idx)
    ci_o, ci_m, g = coarse_sets(pool, idx, rng, nc)

    C = net.point_embed[0].in_features - 3
    fmap = torch.zeros(1, C, 7, 7)
    zi = torch.zeros(B, nc, dtype=torch.long)
    uv = torch.zeros(B, nc, 2)
    emb_o = net.point_features(fmap, zi, uv, g("orgb", ci_o), g("od", ci_o))
    emb_m = net.point_features(fmap, zi, uv, g("mrgb", ci_m), g("md", ci_m))
    po, pm = g("op", ci_o), g("mp", ci_m)
    logits = net.coarse_logits(emb_o, po, g("on", ci_o), emb_m, pm, g("mn", ci_m), all_blocks=all_blocks)
    sym = pool["sym"][idx]
    labels = correspondence_labels(po, pm, pool["R"][idx], pool["t"][idx], 0.15, sym)
    return logits, pm, labels


def validate(net, pool, seed=3):
    net.eval()
    rng = np.random.default_rng(seed)
    accs, losses = [], []
    with torch.no_grad():
        for i in range(0, len(pool["R"]), 16):
            idx = np.arange(i, min(i + 16, len(pool["R"])))
            logits, pm, labels = coarse_forward(net, pool, idx, rng, all_blocks=False)
            m = _per_sample_metrics(logits[-1].float(), pm, *labels, True)
            accs.append(m["corr_acc"].numpy())
            losses.append(m["loss"].numpy())
    net.train()
    a = np.concatenate(accs)
    a = a[np.isfinite(a)]
    loss = np.concatenate(losses) / (2 * np.log(2) + np.log(196))
    return float(a.mean()), float(a.std() / np.sqrt(len(a))), float(loss.mean())


def main() -> None:
    mode = sys.argv[1]
    if mode == "pool":
        build_pool("val_seen", "train", VALIDATION_SEEDS["seen"], 200, "none")
        build_pool("val_unseen", "test", VALIDATION_SEEDS["unseen"], 200, "none")
        build_pool(
            "train",
            "train",
            int(sys.argv[2]) if len(sys.argv) > 2 else 7,
            int(sys.argv[3]) if len(sys.argv) > 3 else 3000,
            "waldo",
        )
        return
    steps, batch, lr, mw = int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5])
    tag = sys.argv[6]
    torch.manual_seed(0)
    net = build_network(preset("waldo"), seed=0)
    train = load(OUT / "pool_train.npz")
    vs, vu = load(OUT / "pool_val_seen.npz"), load(OUT / "pool_val_unseen.npz")
    params = [
        p
        for n, p in net.named_parameters()
        if not n.startswith(("backbone", "dense", "position", "dense_geo"))
    ]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    rng = np.random.default_rng(0)
    N = len(train["R"])
    log = open(OUT / f"log_{tag}.txt", "a")
    t0 = time.time()
    for step in range(steps + 1):
        if step % 250 == 0:
            s = validate(net, vs)
            u = validate(net, vu)
            line = f"{tag} step {step} t {time.time() - t0:.0f}s seen {s[0]:.3f}+-{s[1]:.3f} lf {s[2]:.3f} unseen {u[0]:.3f}+-{u[1]:.3f} lf {u[2]:.3f}"
            print(line, flush=True)
            log.write(line + "\n")
            log.flush()
        if step == steps:
            break
        idx = rng.choice(N, batch, replace=False)
        logits, pm, (ol, ml, _) = coarse_forward(net, train, idx, rng)
        loss = sum(matching_loss(lg, ol, ml, True, mw)[0].mean() for lg in logits)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
    torch.save(net.state_dict(), OUT / f"net_{tag}.pt")


if __name__ == "__main__":
    main()
