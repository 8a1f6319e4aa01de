"""``waldo-bench train``: train the WALDO / SAM-6D network on simulator scenes of training objects.

    waldo-bench train --preset waldo|sam6d --out DIR [--steps N] [--device cpu|cuda] [--resume]
                      [--seed S] [--batch B] [--workers W] [--procedural N] [--threads T]
                      [--augment waldo|sam6d|none] [--init-from CKPT] [--ship [--ship-name NAME]]
    waldo-bench train --diagnose WEIGHTS [WEIGHTS ...] [--seed S] [--validation-size N] [--out FILE]

Thin: build the training world (``tasks.training``: the object library's ``split="train"`` objects
plus procedurally generated shapes, MuJoCo table scenes with random clutter and an occlusion band
drawn evenly over the ten deciles), the configs, and hand over to ``waldo.train.loop.train``.
``--preset waldo`` trains with the occlusion-focused augmentations, ``sam6d`` without (see
``waldo/train/README.md``); ``--augment`` overrides the preset's augmentations (the waldo network
with ``--augment sam6d`` is the augmentation ablation). ``--init-from`` forks a new run from
another run's checkpoint (same network and data stream, other training settings). ``--ship``
copies the final network to ``waldo/weights/<preset>.pt`` (or ``<ship-name>.pt``) with its
record beside it. ``--diagnose`` trains nothing: it recomputes the learning diagnostics of trained
weights on the validation sets this command builds and writes them to
``<weights>.diagnostics.json`` beside each (``tasks.cli.train_diagnose``).
"""

from __future__ import annotations

import argparse
import functools
import logging
import re
import shlex
import shutil
from pathlib import Path
from typing import Any

from tasks.training import build_validation_sets, default_cache_dir, make_sim_world

__all__ = ["register"]

log = logging.getLogger(__name__)

_MAX_SHIPPED_MB = 50.0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``train`` subcommand."""
    parser = subparsers.add_parser(
        "train",
        help="train the estimator network on simulated training scenes",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--preset", choices=("waldo", "sam6d"),
        help="estimator config and augmentation preset (required to train; with --diagnose: default the weights' record's)",
    )
    parser.add_argument(
        "--out", type=Path,
        help="run folder (checkpoint, curves, record; required to train); with --diagnose: the diagnostics JSON of one weights file",
    )
    parser.add_argument(
        "--diagnose", nargs="+", type=Path, metavar="WEIGHTS",
        help="train nothing: recompute these weights' learning diagnostics (the network with the prior withheld, with it, "
        "the prior alone) on the validation sets, written to <weights>.diagnostics.json beside each",
    )
    parser.add_argument(
        "--config", metavar="PATH", help="estimator config (YAML/JSON, waldo.config) instead of the preset's network"
    )
    parser.add_argument("--steps", type=int, default=300, metavar="N", help="total optimisation steps (default 300)")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="torch device (default cpu)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    parser.add_argument(
        "--seed", type=int, default=0, metavar="S",
        help="run seed: network init and data (default 0); with --diagnose: the diagnostics' point draws",
    )
    parser.add_argument("--batch", type=int, default=4, metavar="B", help="instances per step (default 4)")
    parser.add_argument("--workers", type=int, default=1, metavar="W", help="data-generation processes (default 1; 0 = in-process)")
    parser.add_argument(
        "--template-pairs", type=int, default=3, metavar="P",
        help="opposing template pairs per sample: each view is one backbone pass (default 3)",
    )
    parser.add_argument(
        "--frames-reuse", type=int, default=1, metavar="R",
        help="samples drawn from one generated scene (default 1; the shipped weights used 2)",
    )
    parser.add_argument(
        "--echo", type=int, default=1, metavar="E",
        help="data echoing: steps one augmented observation and its registration prior serve, with fresh point "
        "draws, template views and dense start (default 1: none; waldo/train/README.md, 'Throughput')",
    )
    parser.add_argument(
        "--depth-noise", type=float, default=0.0, metavar="MAX",
        help="train on the benchmark's depth sensor: each scene's depth through sim_scenes' DepthNoiseModel at a level "
        "drawn in [0, MAX] (default 0: exact depth; 1 = the default sensor)",
    )
    parser.add_argument(
        "--mask-noise", type=float, default=0.0, metavar="MAX",
        help="train on imperfect masks: each instance's visible mask through waldo.mask_noise.corrupt_mask at a "
        "severity drawn in [0, MAX] (default 0; at most 1), under the augmentations",
    )
    parser.add_argument(
        "--detector-masks", type=float, default=0.0, metavar="P",
        help="the share of training scenes whose masks are rgbd-templates detections (the sweeps' detector masks) "
        "instead of the ground truth (default 0); those skip --mask-noise",
    )
    parser.add_argument(
        "--withhold-prior", type=float, default=0.0, metavar="P",
        help="share of samples trained without their registration prior, as the estimator's prior-free coarse pass sees them (default 0)",
    )
    parser.add_argument("--lr", type=float, default=3e-4, help="AdamW learning rate after warm-up (default 3e-4)")
    parser.add_argument(
        "--prior-lr-mult", type=float, default=1.0, metavar="M",
        help="learning-rate multiplier of the registration prior's embedding (default 1; a graft onto trained weights wants ~10-30)",
    )
    parser.add_argument(
        "--freeze-backbone", action="store_true",
        help="train all but the image backbone (no gradients through it; template features computed once and cached)",
    )
    parser.add_argument(
        "--stages", choices=("all", "coarse", "dense"), default="all",
        help="train every stage (default), only the coarse path (the dense stage left as it is), or only the dense stage",
    )
    parser.add_argument("--checkpoint-every", type=int, default=50, metavar="K", help="steps between checkpoints (default 50)")
    parser.add_argument("--procedural", type=int, default=40, metavar="N", help="procedural training shapes (default 40)")
    parser.add_argument("--width", type=int, default=640, help="training image width (default 640)")
    parser.add_argument("--height", type=int, default=480, help="training image height (default 480)")
    parser.add_argument(
        "--objects", metavar="NAMES", help="comma-separated training objects (default: every split='train' object)"
    )
    parser.add_argument("--cache-dir", type=Path, help="templates and procedural meshes (default: <library cache>/train)")
    parser.add_argument(
        "--augment", choices=("waldo", "sam6d", "none"),
        help="augmentation preset (default: the --preset's; waldo = with the occlusion-focused ones)",
    )
    parser.add_argument(
        "--threads", type=int, metavar="T",
        help="torch threads (default: every core; 1 when several runs share the machine)",
    )
    parser.add_argument(
        "--init-from", type=Path, metavar="CKPT",
        help="fork: start from another run's checkpoint.pt (network, optimiser, step) with these settings",
    )
    parser.add_argument("--ship", action="store_true", help="copy the final network to waldo/weights/<preset>.pt")
    parser.add_argument(
        "--ship-name", metavar="NAME", help="ship as waldo/weights/NAME.pt instead of <preset>.pt (e.g. an ablation network)"
    )
    parser.add_argument(
        "--match-loss", type=float, default=0.0, metavar="W",
        help="weight of the token-free matching term of the loss (default 0: the paper's loss alone)",
    )
    parser.add_argument(
        "--validate-every", type=int, default=250, metavar="K",
        help="steps between learning diagnostics on the fixed seen/unseen validation sets (default 250; 0 = only at the end)",
    )
    parser.add_argument(
        "--validation-size", type=int, default=100, metavar="N",
        help="samples per validation set (default 100: standard error <= 0.02 on the accuracies; 0 = no validation)",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.set_defaults(handler=_run)


# ----------------------------------------------------------------------------- the command


def _run(args: argparse.Namespace) -> int:
    from waldo.augment import AugmentConfig
    from waldo.config import load_config, preset
    from waldo.errors import ConfigError
    from waldo.train.loop import TrainConfig, train
    from waldo.train.loss import LossConfig

    if args.diagnose:
        from tasks.cli.train_diagnose import diagnose

        return diagnose(args, _data_config(args))
    if args.preset is None or args.out is None:
        raise ConfigError("train needs --preset and --out (or --diagnose WEIGHTS to evaluate trained weights)")
    if args.steps < 1 and not args.resume:
        # a 0-step run would write an untrained final.pt that looks like a result
        raise ConfigError(f"--steps {args.steps}: pass at least 1 step (with --resume, the total to reach)")
    if args.steps < 0:
        raise ConfigError(f"--steps {args.steps}: pass the total number of steps to reach")
    if args.batch < 1:
        raise ConfigError(f"--batch {args.batch}: pass at least 1 instance per step")
    if args.echo < 1:
        raise ConfigError(f"--echo {args.echo}: pass 1 (no echoing) or more steps per augmented observation")
    if args.workers < 0:
        raise ConfigError(f"--workers {args.workers}: pass 0 (in-process) or more")
    if args.procedural < 0:
        raise ConfigError(f"--procedural {args.procedural}: pass 0 or more shapes")
    if args.threads is not None and args.threads < 1:
        raise ConfigError(f"--threads {args.threads}: pass at least 1")
    if args.ship_name is not None and not re.fullmatch(r"[A-Za-z0-9_\-]+", args.ship_name):
        raise ConfigError(f"--ship-name {args.ship_name!r}: use letters, digits, '_' and '-' only")
    waldo_cfg = load_config(args.config) if args.config else preset(args.preset)
    cfg = TrainConfig(
        preset=args.preset,
        steps=args.steps,
        seed=args.seed,
        device=args.device,
        lr=args.lr,
        prior_lr_mult=args.prior_lr_mult,
        freeze_backbone=args.freeze_backbone,
        stages=args.stages,
        checkpoint_every=args.checkpoint_every,
        validate_every=args.validate_every,
        workers=args.workers,
        torch_threads=args.threads,
        data=_data_config(args),
        augment=AugmentConfig.preset(args.augment or args.preset),
        loss=LossConfig(match_weight=args.match_loss),
    )
    cache = args.cache_dir or default_cache_dir()
    objects = tuple(n.strip() for n in args.objects.split(",") if n.strip()) if args.objects else None
    world_args = (args.seed, str(cache), args.procedural, args.width, args.height, objects)
    d = cfg.data
    sensor: dict[str, Any] = {"depth_noise_max": d.sensor_depth_noise_max, "mask_noise_max": d.sensor_mask_noise_max,
              "detector_share": d.sensor_detector_share}
    world = make_sim_world(*world_args, **sensor)
    world.prepare_all(progress=not args.no_progress)
    recipe = world.describe()
    del world  # the data workers build their own; templates are now cached on disk
    result = train(
        functools.partial(make_sim_world, *world_args, **sensor),
        args.out,
        cfg,
        waldo_cfg,
        resume=args.resume,
        progress=not args.no_progress,
        extra_record={"data_recipe": recipe, "augment_preset": args.augment or args.preset, "command": shlex.join(["waldo-bench", *getattr(args, "argv", ["train"])])},
        init_from=args.init_from,
        validation=(
            functools.partial(build_validation_sets, args.validation_size, *world_args[1:], cfg.data)
            if args.validation_size > 0 else None
        ),
    )
    log.info(
        "%s: %d steps in %.0f s; final loss %.3f (coarse %.3f, dense %.3f); record %s",
        result.out_dir, result.steps, result.wall_s, result.final.get("loss", float("nan")),
        result.final.get("loss_coarse", float("nan")), result.final.get("loss_dense", float("nan")), result.record_path,
    )
    if args.ship:
        _ship(result.weights_path, args.ship_name or args.preset)
    return 0


def _data_config(args: argparse.Namespace) -> Any:
    """The ``DataConfig`` of the command line."""
    from waldo.train.data import DataConfig

    return DataConfig(batch_size=args.batch, n_template_pairs=args.template_pairs, frames_reuse=args.frames_reuse,
                      p_withhold_prior=args.withhold_prior, echo=args.echo,
                      sensor_depth_noise_max=args.depth_noise, sensor_mask_noise_max=args.mask_noise,
                      sensor_detector_share=args.detector_masks)


def _ship(weights: Path, preset_name: str, target: Path | None = None) -> Path:
    """Copy the final network and its record into the package (``waldo/weights/<preset>.pt``),
    with the run's curves beside them (``<preset>_curves.csv`` / ``.png``) when it has them.

    The copy is refused above 50 MB (the repository's limit per shipped checkpoint).
    """
    from atomic_files import atomic_open
    from waldo.checkpoint import default_weights_path
    from waldo.errors import WeightsError

    size_mb = weights.stat().st_size / 1e6
    if size_mb > _MAX_SHIPPED_MB:
        raise WeightsError(f"{weights} is {size_mb:.1f} MB; shipped weights must stay under {_MAX_SHIPPED_MB:.0f} MB")
    target = target or default_weights_path(preset_name)
    target.parent.mkdir(parents=True, exist_ok=True)
    copies = [(weights, target), (weights.with_suffix(".json"), target.with_suffix(".json"))]
    for ext in (".csv", ".png"):
        curves = weights.parent / f"curves{ext}"
        if curves.is_file():
            copies.append((curves, target.with_name(f"{target.stem}_curves{ext}")))
    for src, dst in copies:
        with atomic_open(dst, "wb") as fh, src.open("rb") as fin:  # a per-process temp name, then replace
            shutil.copyfileobj(fin, fh)
    log.info("shipped %s (%.1f MB) and its record to %s", weights.name, size_mb, target.parent)
    return target
