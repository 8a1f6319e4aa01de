"""``waldo-bench train``: train the WALDO / SAM-6D network on simulator scenes of training objects.

    waldo-bench train --preset waldo|sam6d --out DIR [--steps N] [--device cpu|cuda] [--resume]
                      [--seed S] [--batch B] [--workers W] [--procedural N] [--threads T]
                      [--augment waldo|sam6d|none] [--init-from CKPT] [--ship [--ship-name NAME]]
    waldo-bench train --diagnose WEIGHTS [WEIGHTS ...] [--seed S] [--validation-size N] [--out FILE]

Thin: build the training world (the object library's ``split="train"`` objects plus
procedurally generated shapes, MuJoCo table scenes with random clutter and an occlusion band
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
import dataclasses
import functools
import logging
import re
import shlex
import shutil
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["register", "SimTrainingWorld", "make_sim_world", "DECILE_BANDS", "VALIDATION_SPLITS"]

log = logging.getLogger(__name__)

#: Occlusion bands of the training scenes: frame i asks for band i % 10, so every decile is equally common.
DECILE_BANDS: tuple[tuple[float, float], ...] = tuple((i / 10, (i + 1) / 10) for i in range(10))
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


# ----------------------------------------------------------------------------- the world


class SimTrainingWorld:
    """``waldo.train.data.TrainingWorld`` over MuJoCo table scenes of training objects only.

    Objects: the default library's ``split="train"`` objects plus ``n_procedural`` procedural
    shapes (``sim_scenes.procedural``); validation- and test-split objects are not in this world's
    library, so they can appear neither as targets nor as clutter or occluders. ``split="val"``
    (or ``"test"``) builds an evaluation-only world of that split's objects alone, no procedural
    shapes: the ``unseen`` learning diagnostics are drawn from the val one. Frame ``i`` asks for the
    occlusion band ``DECILE_BANDS[i % 10]`` around a target drawn from all objects, with a
    seed derived from (seed, i); an unmet band falls back to an unconstrained scene.
    Templates are prepared once per object and cached on disk (``waldo.templates``); at most
    ``model_cache`` prepared models (~6 MB each) are kept in memory, and each asset's
    full-resolution mesh is released once its model is prepared (HOPE textures are ~200 MB).
    """

    def __init__(
        self,
        seed: int,
        cache_dir: str | Path,
        n_procedural: int = 40,
        width: int = 640,
        height: int = 480,
        objects: tuple[str, ...] | None = None,
        model_cache: int = 128,
        split: str = "train",
    ) -> None:
        from sim_scenes.mesh_render import MeshRenderer
        from sim_scenes.objects import SPLITS, ObjectLibrary
        from sim_scenes.procedural import register_procedural
        from sim_scenes.scene import SceneConfig, SceneGenerator

        self.seed = int(seed)
        self.cache_dir = Path(cache_dir)
        # with the validation objects, so asking to train on one is refused by name; its train split
        # (and so the training world) is the default library's
        default = ObjectLibrary.default(validation=True)
        if split not in SPLITS:
            raise ValueError(f"split={split!r}; expected one of {SPLITS}")
        if split != "train":  # an evaluation-only world (learning diagnostics): never trained on
            objects = None
            n_procedural = 0
        if objects:
            train_assets = [default.get(name) for name in objects]
            refused = [f"{a.name} ({a.split})" for a in train_assets if a.split != "train"]
            if refused:
                from sim_scenes.errors import SimScenesError

                raise SimScenesError(
                    f"{', '.join(refused)} belong to the validation split (val: selection and tuning) or the "
                    f"unseen-object test split and must not be trained on; pick from {default.names(split='train')}"
                )
        else:
            train_assets = [default.get(i) for i in default.ids(split=split)]
        self.library = ObjectLibrary(train_assets, cache_dir=default.cache_dir)
        # Procedural shapes depend only on their own seed, so every process builds the same set.
        pairs = register_procedural(self.library, n_procedural, seed=1234, out_dir=self.cache_dir / "procedural")
        self._procedural_symmetries = {a.obj_id: (s.symmetries_discrete, s.symmetries_continuous) for a, s in pairs}
        self.object_ids = self.library.ids()
        leaked = [a.name for a in self.library if a.split != split]
        if leaked:  # defensive: the evaluation set must never be trained on
            from sim_scenes.errors import SimScenesError

            raise SimScenesError(f"objects {leaked} from another split ended up in the split={split!r} world")
        self._generator = SceneGenerator(self.library)
        self._base = SceneConfig(width=width, height=height, target_split=split)
        self._renderer = MeshRenderer(max_cached_meshes=4)
        self._models: OrderedDict[int, Any] = OrderedDict()
        self._model_cache = model_cache

    # -- TrainingWorld ------------------------------------------------------------------------
    def frame(self, index: int) -> Any:
        from sim_scenes.errors import OcclusionRequestError

        rng = np.random.default_rng([self.seed, 11, index])
        target = self.library.get(int(rng.choice(self.object_ids)))
        band = DECILE_BANDS[index % len(DECILE_BANDS)]
        scene_seed = int(rng.integers(0, 2**31 - 1))
        # Random clutter, independent of the occlusion band; small object sets get fewer of both.
        others = len(self.object_ids) - 1
        occluders = min(self._base.occluders, others)
        distractors = min(int(rng.integers(0, 7)), others - occluders)
        config = dataclasses.replace(
            self._base, targets=(target.name,), visibility=band, seed=scene_seed, distractors=distractors, occluders=occluders
        )
        try:
            return self._generator.generate(config)
        except OcclusionRequestError:
            log.debug("frame %d: band %s not met for %s; using an unconstrained scene", index, band, target.name)
            return self._generator.generate(dataclasses.replace(config, visibility=None))

    def object_model(self, obj_id: int) -> Any:
        from waldo.templates import prepare_object_model

        if obj_id in self._models:
            self._models.move_to_end(obj_id)
            return self._models[obj_id]
        asset = self.library.get(obj_id)
        loaded_here = "mesh_mm" not in vars(asset)
        model = prepare_object_model(
            asset.mesh_mm, obj_id, self._renderer, diameter_mm=asset.model_info.diameter_mm, name=asset.name,
            cache_dir=self.cache_dir / "templates",
        )
        if loaded_here:  # the full-resolution mesh and texture (~200 MB for HOPE) are not needed again
            vars(asset).pop("mesh_mm", None)  # resets the cached_property (the dataclass is frozen)
        self._models[obj_id] = model
        while len(self._models) > self._model_cache:
            self._models.popitem(last=False)
        return model

    def symmetries(self, obj_id: int) -> tuple[np.ndarray, tuple[tuple[np.ndarray, np.ndarray], ...]]:
        if obj_id in self._procedural_symmetries:
            return self._procedural_symmetries[obj_id]
        info = self.library.get(obj_id).model_info
        return info.symmetries_discrete, tuple(info.symmetries_continuous)

    # -- set-up ---------------------------------------------------------------------------------
    def prepare_all(self, progress: bool = True) -> None:
        """Render and cache every object's templates once (workers then only read the cache)."""
        from tqdm import tqdm

        for obj_id in tqdm(self.object_ids, desc="templates", unit="object", disable=not progress):
            self.object_model(obj_id)
        self._models.clear()

    def describe(self) -> dict[str, Any]:
        """The object split and recipe, for the run record, with the object split of each learning
        diagnostics set (``validation_sets``; records without it measured ``unseen`` on the test split)."""
        from sim_scenes.objects import ObjectLibrary

        names = [a.name for a in self.library]
        library = ObjectLibrary.default(validation=True)
        return {
            "objects_train": [n for n in names if not n.startswith("proc_")],
            "procedural_shapes": len(self._procedural_symmetries),
            "occlusion_bands": [list(b) for b in DECILE_BANDS],
            "image_size": [self._base.width, self._base.height],
            "validation_sets": {
                name: {"split": split, "world_seed": VALIDATION_SEEDS[name]}
                | ({} if split == "train" else {"objects": library.names(split=split)})
                for name, split in VALIDATION_SPLITS.items()
            },
        }


def make_sim_world(
    seed: int, cache_dir: str, n_procedural: int, width: int, height: int, objects: tuple[str, ...] | None = None,
    split: str = "train",
) -> SimTrainingWorld:
    """Module-level factory so worker processes can build their own world (renderers do not pickle)."""
    return SimTrainingWorld(seed, cache_dir, n_procedural, width, height, objects, split=split)


#: World seeds of the two fixed validation sets (never a training seed's scenes).
VALIDATION_SEEDS: dict[str, int] = {"seen": 900_001, "unseen": 900_002}
#: The object split of each: ``unseen`` is the validation split (it was the test split before
#: issue 30; the weights records say which in ``data_recipe.validation_sets``).
VALIDATION_SPLITS: dict[str, str] = {"seen": "train", "unseen": "val"}


def build_validation_sets(
    size: int, cache_dir: str, n_procedural: int, width: int, height: int, objects: tuple[str, ...] | None,
    data_cfg: Any, waldo_cfg: Any, progress: bool = False,
) -> list[Any]:
    """The two fixed validation sets of issue 12: ``seen`` (the training objects, in scenes no
    training step draws) and ``unseen`` (the validation split's objects; ``VALIDATION_SPLITS``).
    Pure functions of their seeds, so every run and every resume evaluates the same samples."""
    from waldo.train.validation import build_validation_set

    sets = []
    for name, split in VALIDATION_SPLITS.items():
        world = make_sim_world(VALIDATION_SEEDS[name], cache_dir, n_procedural, width, height, objects, split=split)
        sets.append(build_validation_set(world, name, size, VALIDATION_SEEDS[name], waldo_cfg, data_cfg, progress=progress))
    return sets


def _default_cache_dir() -> Path:
    from sim_scenes.objects import default_cache_dir

    return default_cache_dir() / "train"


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
    cache = args.cache_dir or _default_cache_dir()
    objects = tuple(n.strip() for n in args.objects.split(",") if n.strip()) if args.objects else None
    world_args = (args.seed, str(cache), args.procedural, args.width, args.height, objects)
    world = make_sim_world(*world_args)
    world.prepare_all(progress=not args.no_progress)
    recipe = world.describe()
    del world  # the data workers build their own; templates are now cached on disk
    result = train(
        functools.partial(make_sim_world, *world_args),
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
                      p_withhold_prior=args.withhold_prior)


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
