"""Networks of one preset side by side on validation targets, in exact and sensor cells: the
selection of a training run (for example the benchmark's sensor in training, against a control run
of the same budget without it, and the shipped network).

Every network runs the preset (``--preset``, default waldo) on the same occlusion targets of a
validation dataset, scored as ``bench.probes.val_tuning`` scores (BOP19 errors, UAR per decile; the
probe refuses a dataset whose targets include test-split objects), in each cell of ``--cells``:

* ``exact``: the rendered depth and the ground-truth visible mask;
* ``depth``: the depth map through ``sim_scenes.depth_noise.DepthNoiseModel`` at level 0.5 (the
  sensor tracks' level), drawn per image from (scene, image), the same for every network;
* ``masks``: every target's mask through ``waldo.mask_noise.corrupt_mask`` at severity 0.5.

Printed per cell: each network's UAR and its paired difference to the first network with the 95 %
stratified bootstrap interval, and per sensor cell each network's loss against ``exact`` and the
paired difference of that loss to the first network's. Weights are network-only files
(``final.pt``, ``waldo/weights/*.pt``) or a run's ``checkpoint.pt`` (its network at that step).
Results are kept in ``--out`` per (network, cell), so an interrupted run resumes.

    python -m bench.probes.weights_compare --dataset runs/val_tune \\
        --weights shipped=waldo/weights/waldo.pt,control=runs/sensor_ft/control/final.pt,sensor=runs/sensor_ft/sensor/final.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from bench.probes.val_tuning import LOW_DECILES, NOISY_MASK_LEVEL, SEED, _uar, evaluate  # noqa: E402
from tasks.errors import TasksError  # noqa: E402
from tasks.sweep.summary import paired_difference  # noqa: E402

#: the depth-noise level of the ``depth`` cell (``DepthNoiseModel.at_level``)
DEPTH_NOISE_LEVEL = 0.5
#: the stream the ``depth`` cell's noise is drawn from, beside (scene, image)
DEPTH_STREAM = 5077
CELLS = ("exact", "depth", "masks")


class NoisyDepth:
    """An estimator seeing the depth map through the sensor model: the noise is drawn per image
    from (scene, image), so every instance of an image, and every network, sees the same depth."""

    def __init__(self, inner: Any, level: float = DEPTH_NOISE_LEVEL) -> None:
        from sim_scenes.depth_noise import DepthNoiseModel

        self.inner, self.name = inner, getattr(inner, "name", "estimator")
        self.model = DepthNoiseModel().at_level(level)
        self._cache: dict[tuple[int, int], np.ndarray] = {}

    def estimate(self, observation: Any, model: Any) -> Any:
        from sim_scenes.depth_noise import apply_depth_noise

        key = (int(observation.scene_id), int(observation.im_id))
        if key not in self._cache:
            self._cache = {key: apply_depth_noise(observation.depth_m, self.model, np.random.default_rng([*key, DEPTH_STREAM]))}
        return self.inner.estimate(dataclasses.replace(observation, depth_m=self._cache[key]), model)


def load_network(path: Path) -> Any:
    """The network of a weights file or of a run's ``checkpoint.pt``."""
    import torch

    from waldo.train.state import CHECKPOINT_FORMAT

    payload = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(payload, dict) and payload.get("format") == CHECKPOINT_FORMAT:
        from waldo.config import config_from_dict
        from waldo.model.factory import build_network

        net = build_network(config_from_dict(payload["waldo_config"]))
        net.load_state_dict(payload["model"])
        return net.eval()
    return path  # a network-only file: WaldoEstimator loads (and caches embeddings for) it


def _rows(results: dict[str, Any], names: list[str], cell: str) -> list[str]:
    base = results[f"{names[0]}/{cell}"]["instances"]
    out = []
    for name in names:
        inst = results[f"{name}/{cell}"]["instances"]
        keys = sorted(set(base) & set(inst))
        dec = [inst[k][0] for k in keys]
        a, b = [inst[k][1] for k in keys], [base[k][1] for k in keys]
        low = [i for i, d in enumerate(dec) if d in LOW_DECILES]
        d = paired_difference(a, b, dec, seed=SEED)
        dl = paired_difference([a[i] for i in low], [b[i] for i in low], [dec[i] for i in low], seed=SEED)
        line = f"| {cell} | {name} | {_uar(a, dec):.3f} | {_uar([a[i] for i in low], [dec[i] for i in low]):.3f} | "
        line += "|  |" if name == names[0] else f"{_fmt(d)} | {_fmt(dl)} |"
        out.append(line)
    return out


def _fmt(d: dict[str, Any]) -> str:
    lo, hi = d["ci95"]
    return f"{d['diff']:+.3f} [{lo:+.3f}, {hi:+.3f}]"


def _losses(results: dict[str, Any], names: list[str], cell: str) -> list[str]:
    """Each network's loss (cell - exact, per instance) and its difference to the first network's."""
    def per_instance(name: str) -> dict[str, tuple[int, float]]:
        ex, ce = results[f"{name}/exact"]["instances"], results[f"{name}/{cell}"]["instances"]
        return {k: (ex[k][0], ce[k][1] - ex[k][1]) for k in set(ex) & set(ce)}

    ref = per_instance(names[0])
    out = []
    for name in names:
        mine = per_instance(name)
        keys = sorted(set(ref) & set(mine))
        dec = [mine[k][0] for k in keys]
        loss = paired_difference([mine[k][1] for k in keys], [0.0] * len(keys), dec, seed=SEED)
        vs = paired_difference([mine[k][1] for k in keys], [ref[k][1] for k in keys], dec, seed=SEED)
        out.append(f"| {cell} | {name} | {_fmt(loss)} | {'' if name == names[0] else _fmt(vs)} |")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", type=Path, required=True, help="a validation BOP dataset (waldo-bench scenes --split val)")
    parser.add_argument("--weights", required=True, help="NAME=PATH,... (the first is the reference)")
    parser.add_argument("--preset", default="waldo", help="the preset every network runs (default waldo)")
    parser.add_argument("--cells", default=",".join(CELLS), help=f"comma-separated cells of {', '.join(CELLS)} (default all)")
    parser.add_argument("--out", type=Path, help="per-instance results (default <dataset>/weights_compare.json)")
    args = parser.parse_args(argv)

    from tasks.evaluation.splits import targets_in_test_split
    from waldo.pipeline import WaldoEstimator

    found = targets_in_test_split(args.dataset)
    if found:
        raise TasksError(f"{args.dataset}'s targets include test-split objects ({', '.join(found)}); use a validation dataset")
    weights = {}
    for item in args.weights.split(","):
        name, eq, path = item.partition("=")
        if not eq or not name or not Path(path).is_file():
            parser.error(f"--weights item {item!r}: expected NAME=PATH of an existing weights or checkpoint file")
        weights[name] = Path(path)
    cells = [c.strip() for c in args.cells.split(",") if c.strip()]
    if any(c not in CELLS for c in cells) or "exact" not in cells:
        parser.error(f"--cells: choose from {', '.join(CELLS)}, with exact among them (the losses are against it)")
    out = args.out or args.dataset / "weights_compare.json"
    results: dict[str, Any] = json.loads(out.read_text()) if out.is_file() else {}
    for name, path in weights.items():
        for cell in cells:
            key = f"{name}/{cell}"
            if key in results and results[key].get("weights") == str(path):
                continue
            est: Any = WaldoEstimator(args.preset, weights=load_network(path), seed=SEED)
            if cell == "depth":
                est = NoisyDepth(est)
            masks = "noisy" if cell == "masks" else "gt"
            results[key] = {"weights": str(path), **evaluate(args.dataset, est, f"{name} {cell}", masks)}
            out.write_text(json.dumps(results))  # after every (network, cell): an interrupted run resumes
    names = list(weights)
    print(f"{args.preset} networks on {args.dataset} (paired against `{names[0]}`; masks at {NOISY_MASK_LEVEL}, depth noise at {DEPTH_NOISE_LEVEL})\n")
    print("| cell | network | UAR | UAR low-5 | dUAR [95 % CI] | dUAR low-5 [95 % CI] |")
    print("|---|---|---|---|---|---|")
    for cell in cells:
        print("\n".join(_rows(results, names, cell)))
    if len(cells) > 1:
        print("\n| cell | network | loss against exact [95 % CI] | loss - reference's loss [95 % CI] |")
        print("|---|---|---|---|")
        for cell in cells:
            if cell != "exact":
                print("\n".join(_losses(results, names, cell)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
