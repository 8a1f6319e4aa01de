"""``waldo-bench train --diagnose WEIGHTS [WEIGHTS ...]``: the learning diagnostics of trained
weights, recomputed without training (``waldo.train.validation``, metrics version 4).

Each network is evaluated on the validation sets the train command builds
(``tasks.training.build_validation_sets``: the same worlds, seeds and ``--validation-size``), drawn
with its run's data settings (the record's ``train_config.data``: template pairs), its own config
and the presets' prior recipe (``diagnostics_config``), so the figures are the ones a training run
of these weights would record at its last step. Networks whose samples would be the same (``sample_settings``) share one build
of the sets, the slow part (~4 s a sample on a loaded 2-core CPU).

The figures go to ``<weights>.diagnostics.json`` beside each weights file (``waldo/weights/waldo.pt``
-> ``waldo/weights/waldo.diagnostics.json``), or ``--out FILE`` for a single weights file; the
weights and their record (``<weights>.json``, the training history) are left as they are. The file
holds ``validation.<set>.<key>`` as a run record's ``validation`` does, the sets' sizes and target
objects (``validation_sets``), and what made it (command, seed, prior recipe, data settings, the
weights' step).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import shlex
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = ["diagnose", "diagnostics_path"]

log = logging.getLogger(__name__)

#: The columns of the summary printed per network and set.
_SUMMARY = (
    ("coarse corr no prior", "coarse_corr_acc_no_prior"), ("with prior", "coarse_corr_acc_prior"),
    ("prior alone", "coarse_corr_acc_prior_only"), ("occ AUC", "coarse_occ_auc"), ("no prior", "coarse_occ_auc_no_prior"),
    ("dense corr no prior", "dense_corr_acc_no_prior"), ("with prior", "dense_corr_acc_prior"),
)


def diagnostics_path(weights: Path) -> Path:
    """Where the diagnostics of ``weights`` go by default: ``<stem>.diagnostics.json`` beside it."""
    return weights.with_name(f"{weights.stem}.diagnostics.json")


def _from_record(cls: type, recorded: dict[str, Any] | None, fallback: Any) -> Any:
    """``cls`` with the fields a record stored (fields it lacks keep their defaults), else ``fallback``."""
    if not recorded:
        return fallback
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in recorded.items() if k in names})


def diagnose(args: argparse.Namespace, data_fallback: Any) -> int:
    """Evaluate every ``args.diagnose`` weights file and write its diagnostics file.
    ``data_fallback``: the ``DataConfig`` for weights whose record stores none (the command line's)."""
    import torch

    from atomic_files import atomic_open
    from tasks.training import build_validation_sets, default_cache_dir
    from waldo.checkpoint import load_checkpoint
    from waldo.config import PRESETS
    from waldo.errors import ConfigError
    from waldo.train.data import DataConfig
    from waldo.train.loss import LossConfig
    from waldo.train.validation import (
        PRIOR_RECIPE_FIELDS,
        describe_corr,
        diagnostics_config,
        evaluate,
        sample_settings,
    )

    weights = [Path(w) for w in args.diagnose]
    training_only = [flag for flag, on in (("--resume", args.resume), ("--ship", args.ship), ("--init-from", args.init_from)) if on]
    if training_only:
        raise ConfigError(f"--diagnose trains nothing; drop {', '.join(training_only)}")
    if args.out is not None and len(weights) > 1:
        raise ConfigError(f"--out {args.out}: with {len(weights)} weights files each writes <weights>.diagnostics.json; drop --out")
    if args.validation_size < 1:
        raise ConfigError(f"--validation-size {args.validation_size}: --diagnose needs at least 1 sample per set")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    cache = args.cache_dir or default_cache_dir()
    objects = tuple(n.strip() for n in args.objects.split(",") if n.strip()) if args.objects else None
    world_args = (str(cache), args.procedural, args.width, args.height, objects)
    progress = not args.no_progress
    jobs = []
    for path in weights:  # load all first: a wrong path or preset fails before the slow set builds
        net, run_cfg, meta = load_checkpoint(path)
        name = args.preset or meta.get("preset")
        if name not in PRESETS:
            raise ConfigError(f"{path}: its record names no preset ({name!r}); pass --preset waldo or --preset sam6d")
        train_cfg = meta.get("train_config", {})
        data = _from_record(DataConfig, train_cfg.get("data"), data_fallback)
        loss = _from_record(LossConfig, train_cfg.get("loss"), LossConfig())
        jobs.append((path, net, diagnostics_config(run_cfg, name), name, data, loss, meta))
    sets_by_settings: dict[tuple[object, ...], list[Any]] = {}
    for path, net, cfg, name, data, loss, meta in jobs:
        key = (sample_settings(cfg), data)
        if key not in sets_by_settings:
            t0 = time.perf_counter()
            sets_by_settings[key] = build_validation_sets(args.validation_size, *world_args, data, cfg, progress=progress)
            log.info("validation sets for %s built in %.0f s", path, time.perf_counter() - t0)
        val_sets = sets_by_settings[key]
        t0 = time.perf_counter()
        net = net.to(args.device)
        validation: dict[str, dict[str, Any]] = {}
        for vset in val_sets:
            metrics = evaluate(net, vset, cfg, loss, args.device, seed=args.seed, progress=progress)
            validation[vset.name] = {"step": meta.get("steps"), **metrics}
            log.info("%s %s: %s", path, vset.name, describe_corr(metrics))
        net.cpu()
        out = Path(args.out) if args.out is not None else diagnostics_path(path)
        report = {
            "weights": str(path),
            "preset": name,
            "step": meta.get("steps"),
            "command": shlex.join(["waldo-bench", *getattr(args, "argv", ["train", "--diagnose", str(path)])]),
            "seed": args.seed,
            "device": str(args.device),
            "prior_recipe": {k: getattr(cfg.pipeline, k) for k in PRIOR_RECIPE_FIELDS},
            "data": dataclasses.asdict(data),
            # which objects each set drew its targets from (the sets follow the train command's splits)
            "validation_sets": {v.name: {"samples": len(v), "obj_ids": sorted({s.obj_id for s in v.samples})} for v in val_sets},
            "eval_s": time.perf_counter() - t0,
            "validation": validation,
        }
        with atomic_open(out, "w") as fh:
            fh.write(json.dumps(report, indent=2, default=float) + "\n")
        print(f"{path} (step {meta.get('steps')}, preset {name}) -> {out}")
        for set_name, m in validation.items():
            cells = ", ".join(f"{label} {_fig(m, key)}" for label, key in _SUMMARY)
            print(f"  {set_name} ({int(m['samples'])} samples): {cells}")
    return 0


def _fig(metrics: Mapping[str, Any], key: str) -> str:
    v, se = metrics.get(key, math.nan), metrics.get(key + "_se", math.nan)
    return f"{v:.3f} +- {se:.3f}"
