"""Training throughput: samples per second of ``waldo-bench train`` recipes, and where a step's time goes.

    waldo-bench bench train [--recipes frozen-b8,frozen-b8-echo4] [--threads 1,2] [--steps 16] [--warmup 4]
                            [--profile] [--out train_bench.json]

Throughput: each recipe (``RECIPES``) at each torch thread count runs the real training loop
(``waldo.train.loop.train``, one data worker, as the shipped networks were trained) from the
shipped ``waldo`` network for ``--warmup`` untimed steps (template feature maps, the data
worker's start) and ``--steps`` timed ones, on the training world ``waldo-bench train`` uses. A
recipe's samples per second are its timed samples over the steps' wall time (the loop's own
``step_s + data_wait_s``: training step plus any wait for data), so an echoed recipe's chunk
boundaries are counted; ``--steps`` should be a multiple of every echo factor. Printed with the
ratio to the first recipe and thread count, measured in the same run.

``--profile``: one process, no worker, one thread: the mean CPU-side wall seconds per sample of each
part of the data and of the step (scene rendering, augmentation, the registration prior, the rest
of preprocessing, the backbone on observed and template crops, the matcher's forward, the loss,
backward and AdamW) for the first recipe, measured by timing those functions where the training
code calls them.

Run it on an idle machine (pause background jobs with ``kill -STOP``); the figures in
``waldo/train/README.md`` ("Throughput") come from it.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import statistics
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = ["RECIPES", "Recipe", "run_throughput", "run_profile", "add_arguments", "run"]


@dataclasses.dataclass(frozen=True)
class Recipe:
    """One way to train: batch size, a frozen backbone or not, and the data echoing factor.
    Every recipe shares the shipped phases' data settings (2 template pairs, 2 samples per scene)."""

    batch: int
    freeze_backbone: bool
    echo: int = 1
    stages: str = "all"


#: the shipped recipe's two shapes (phase 1, and phases 2-5 with the backbone frozen) and their echoed forms
RECIPES: dict[str, Recipe] = {
    "full-b2": Recipe(batch=2, freeze_backbone=False),
    "full-b2-echo4": Recipe(batch=2, freeze_backbone=False, echo=4),
    "frozen-b8": Recipe(batch=8, freeze_backbone=True),
    "frozen-b8-echo2": Recipe(batch=8, freeze_backbone=True, echo=2),
    "frozen-b8-echo4": Recipe(batch=8, freeze_backbone=True, echo=4),
    "frozen-b8-echo8": Recipe(batch=8, freeze_backbone=True, echo=8),
}


def _train_config(recipe: Recipe, steps: int, threads: int, start_step: int) -> Any:
    from waldo.train.augment import AugmentConfig
    from waldo.train.data import DataConfig
    from waldo.train.loop import TrainConfig
    from waldo.train.loss import LossConfig

    return TrainConfig(
        preset="waldo", steps=start_step + steps, seed=0, workers=1, torch_threads=threads,
        checkpoint_every=10**9, freeze_backbone=recipe.freeze_backbone, stages=recipe.stages,
        data=DataConfig(batch_size=recipe.batch, n_template_pairs=2, frames_reuse=2, echo=recipe.echo),
        augment=AugmentConfig.preset("waldo"), loss=LossConfig(match_weight=1.0),
    )


def _world_factory(cache_dir: Path, procedural: int) -> Any:
    from tasks.training.world import make_sim_world

    return functools.partial(make_sim_world, 0, str(cache_dir), procedural, 640, 480)


def run_throughput(
    recipes: list[str], threads: list[int], steps: int, warmup: int, weights: Path, cache_dir: Path, procedural: int = 40,
) -> list[dict[str, Any]]:
    """Samples per second of every (recipe, threads), each a short real run forked from ``weights``."""
    from waldo.checkpoint import load_checkpoint
    from waldo.train.curves import read_curves
    from waldo.train.loop import train

    _, waldo_cfg, meta = load_checkpoint(weights)
    start = int(meta.get("steps", 0))
    factory = _world_factory(cache_dir, procedural)
    rows = []
    for name in recipes:
        recipe = RECIPES[name]
        for n_threads in threads:
            with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
                cfg = _train_config(recipe, warmup + steps, n_threads, start)
                train(factory, tmp, cfg, waldo_cfg, progress=False, init_from=weights)
                curves = read_curves(Path(tmp) / "curves.csv")
            timed = curves["step"] >= start + warmup
            wall = curves["step_s"][timed] + curves["data_wait_s"][timed]
            rows.append({
                "recipe": name, **dataclasses.asdict(recipe), "threads": n_threads, "timed_steps": int(timed.sum()),
                "samples_per_s": float(recipe.batch * timed.sum() / wall.sum()),
                "median_step_s": float(statistics.median(wall)), "data_wait_share": float(curves["data_wait_s"][timed].sum() / wall.sum()),
            })
            print(f"{name} threads {n_threads}: {rows[-1]['samples_per_s']:.3f} samples/s", flush=True)
    base = rows[0]["samples_per_s"]
    for row in rows:
        row["ratio_to_first"] = row["samples_per_s"] / base
    return rows


@contextlib.contextmanager
def _timed(totals: dict[str, float], targets: list[tuple[Any, str, str]]) -> Iterator[None]:
    """Replace each ``(owner, attribute, label)``'s function by one that adds its wall time to
    ``totals[label]``; restored on exit."""
    saved = []
    for owner, attr, label in targets:
        original = getattr(owner, attr)
        own = attr in vars(owner)  # an instance's bound method is not in its __dict__: delete the wrapper after

        def wrapper(*args: Any, _f: Any = original, _label: str = label, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return _f(*args, **kwargs)
            finally:
                totals[_label] = totals.get(_label, 0.0) + time.perf_counter() - t0

        saved.append((owner, attr, original, own))
        setattr(owner, attr, wrapper)
    try:
        yield
    finally:
        for owner, attr, original, own in reversed(saved):
            if own:
                setattr(owner, attr, original)
            else:
                delattr(owner, attr)


def run_profile(recipe_name: str, batches: int, weights: Path, cache_dir: Path, procedural: int = 40) -> dict[str, float]:
    """Mean seconds per sample of each part of ``batches`` steps of a recipe, serial, one thread."""
    import torch

    import waldo.train.data as data_mod
    import waldo.train.loop as loop_mod
    import waldo.train.samples as samples_mod
    from waldo.checkpoint import load_checkpoint
    from waldo.train.data import EchoCache, _FrameCache
    from waldo.train.samples import TemplateFeatureCache

    torch.set_num_threads(1)
    recipe = RECIPES[recipe_name]
    net, waldo_cfg, meta = load_checkpoint(weights)
    start = int(meta.get("steps", 0))
    cfg = _train_config(recipe, batches + 1, 1, start)
    world = _FrameCache(_world_factory(cache_dir, procedural)(), cfg.frame_cache)
    if recipe.freeze_backbone:
        for p in net.backbone.parameters():
            p.requires_grad_(False)
    optimizer = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=cfg.lr)
    templates = TemplateFeatureCache() if recipe.freeze_backbone else None
    observed = TemplateFeatureCache(2 * recipe.batch) if recipe.freeze_backbone and recipe.echo > 1 else None
    echo = EchoCache(2 * recipe.batch)
    device = torch.device("cpu")

    def step(k: int) -> float:
        """One step; returns the data part's wall time."""
        t0 = time.perf_counter()
        batch = data_mod.make_batch(world, k, cfg.seed, waldo_cfg, cfg.data, cfg.augment, echo)
        t1 = time.perf_counter()
        loop_mod.train_step(net, optimizer, batch, waldo_cfg, cfg, device, templates, observed)
        return t1 - t0

    step(start)  # untimed: the objects' first templates, caches and allocations
    totals: dict[str, float] = {}
    targets = [
        (world.world, "frame", "render scene"),
        (data_mod, "augment_observation", "augment"),
        (samples_mod, "observation_prior", "registration prior"),
        (data_mod, "build_training_sample", "preprocess (incl. prior)"),
        (net, "encode_images", "backbone"),
        (loop_mod, "forward_train", "forward (incl. backbone)"),
        (loop_mod, "multi_block_loss", "loss"),
        (torch.Tensor, "backward", "backward"),
        (optimizer, "step", "AdamW"),
    ]
    t0 = time.perf_counter()
    data_s = 0.0
    with _timed(totals, targets):
        for k in range(batches):
            data_s += step(start + 1 + k)
    wall = time.perf_counter() - t0
    n = batches * recipe.batch
    out = {label: seconds / n for label, seconds in totals.items()}
    out["data (all)"] = data_s / n
    out["step (all)"] = (wall - data_s) / n
    out["total"] = wall / n
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``waldo-bench bench train``."""
    parser.add_argument("--recipes", default="frozen-b8,frozen-b8-echo4",
                        help=f"comma-separated, the first is the reference (default frozen-b8,frozen-b8-echo4; known: {', '.join(RECIPES)})")
    parser.add_argument("--threads", default="1,2", help="torch thread counts to run each recipe at (default 1,2)")
    parser.add_argument("--steps", type=int, default=16, help="timed steps per run (default 16; a multiple of every echo)")
    parser.add_argument("--warmup", type=int, default=4, help="untimed steps before them (default 4)")
    parser.add_argument("--weights", type=Path, default=None, help="network to train from (default the shipped waldo)")
    parser.add_argument("--cache-dir", type=Path, default=None, help="training world cache (default the train command's)")
    parser.add_argument("--procedural", type=int, default=40, help="procedural training shapes (default 40, as train)")
    parser.add_argument("--profile", action="store_true", help="also profile the first recipe's parts, serial, one thread")
    parser.add_argument("--profile-batches", type=int, default=4, help="batches the profile times (default 4)")
    parser.add_argument("--out", type=Path, default=None, help="also write the results as JSON")


def run(args: argparse.Namespace) -> int:
    """``waldo-bench bench train``: throughput of training recipes, and optionally a step's profile."""
    from tasks.errors import TasksError
    from tasks.training.world import default_cache_dir
    from waldo.checkpoint import default_weights_path

    recipes = [r.strip() for r in args.recipes.split(",") if r.strip()]
    unknown = [r for r in recipes if r not in RECIPES]
    if not recipes or unknown:
        raise TasksError(f"--recipes {args.recipes!r}: unknown {unknown or 'none given'}; choose from {', '.join(RECIPES)}")
    try:
        threads = [int(t) for t in args.threads.split(",") if t.strip()]
    except ValueError:
        raise TasksError(f"--threads {args.threads!r}: pass comma-separated thread counts such as 1,2") from None
    if not threads or min(threads) < 1:
        raise TasksError(f"--threads {args.threads!r}: every thread count must be >= 1")
    if args.steps < 1 or args.warmup < 1 or args.profile_batches < 1:
        raise TasksError("--steps, --warmup and --profile-batches must be >= 1 (the first step warms the caches)")
    odd = [r for r in recipes if args.steps % RECIPES[r].echo]
    if odd:
        raise TasksError(f"--steps {args.steps} is not a multiple of the echo of {', '.join(odd)}: the timed window would cut an echo chunk")
    weights = args.weights or default_weights_path("waldo")
    cache = args.cache_dir or default_cache_dir()
    report: dict[str, Any] = {"weights": str(weights), "steps": args.steps, "warmup": args.warmup}
    if args.profile:
        profile = run_profile(recipes[0], args.profile_batches, weights, cache, args.procedural)
        report["profile"] = {"recipe": recipes[0], "seconds_per_sample": profile}
        print(f"profile of {recipes[0]} (serial, 1 thread, {args.profile_batches} batches): seconds per sample")
        for label, seconds in sorted(profile.items(), key=lambda kv: -kv[1]):
            print(f"  {label:26s} {seconds:7.3f}")
    rows = run_throughput(recipes, threads, args.steps, args.warmup, weights, cache, args.procedural)
    report["throughput"] = rows
    print("| recipe | batch | frozen backbone | echo | threads | samples/s | x first | median step s | data wait share |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['recipe']} | {r['batch']} | {r['freeze_backbone']} | {r['echo']} | {r['threads']} | "
              f"{r['samples_per_s']:.3f} | {r['ratio_to_first']:.2f} | {r['median_step_s']:.2f} | {r['data_wait_share']:.2f} |")
    if args.out:
        from atomic_files import write_text_atomic

        write_text_atomic(args.out, json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    from bench.options import run_as_script

    run_as_script("train")
