"""``waldo-bench estimate``: run an estimator over a BOP dataset and write a BOP results CSV.

    waldo-bench estimate --dataset DIR --method waldo|sam6d|vit-ransac|fpfh-icp[+verify] [--weights PATH|random]
                         [--masks gt|noisy|detector] [--noise-level X] [--detections FILE] --out results.csv

Every target instance (``--targets all`` by default, so the 0-10 % visibility decile is kept
for UAR) is estimated from its ground-truth visible mask, or with ``--masks noisy`` from that
mask corrupted by the paper's mask augmentations (dilation, box replacement, straight-line
split, dropped regions; ``waldo.augment.corrupt_mask``) at severity ``--noise-level`` in [0, 1],
standing in for an imperfect detector. With ``--masks detector`` each target takes the best
(highest-scored) detection of its object in its image, from ``--detections FILE`` (written by
``waldo-bench detect`` on this dataset) or, without it, from running ``--detector`` (default
``rgbd-templates``) on each image; a target with no detection is a miss with reason
``not_detected``. Per target, ``<out>.masks.json`` keeps the mask the estimator got: detected or
not, the detection score and its IoU with the ground-truth visible mask (with ``--masks noisy``,
the corrupted mask's IoU). One row per instance (its best-ranked estimate); the
``time`` column is the image's total estimation time, template preparation excluded (it is done
once per object and cached; the log reports it). Instances without an estimate (empty mask,
no valid depth, an estimator that raised on that instance, an invalid pose such as NaN or a
non-rotation) are logged with their reason and get no row, which scoring counts as a miss.
Estimates whose translation looks like the wrong unit for the observed depth are kept and
reported as a warning. The resolved settings, the reasons and the warnings are written beside
the CSV as ``<out>.config.json``.

``--out`` is checked before any work: an existing results CSV is refused unless
``--overwrite`` is given (nothing written is replaced silently).

Any method name may end in ``+verify`` (``fpfh-icp+verify``, ``waldo+verify``,
``pkg.mod:Class+verify``): its first 9 hypotheses (the candidate budget; ``fpfh-icp+verify`` runs
9 RANSAC+ICP hypotheses) are re-ranked by waldo's score, Eq. 3 times the squared depth
consistency (``waldo.rerank``); ``+verify-icp`` refines each by ICP on the depth first.

Without ``--weights``, ``waldo/weights/<preset>.pt`` is used; if it does not exist the command
stops and says how to train it (``--weights random`` runs untrained networks, for smoke tests).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

__all__ = ["register", "run", "make_estimator"]

log = logging.getLogger(__name__)

METHODS = ("waldo", "sam6d", "vit-ransac", "waldo-icp")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``estimate`` subcommand."""
    parser = subparsers.add_parser(
        "estimate",
        help="estimate 6D poses on a BOP dataset and write a BOP results CSV",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--dataset", required=True, type=Path, help="BOP dataset root (models/ and the split)")
    parser.add_argument(
        "--method", required=True,
        help=f"estimator: {', '.join(METHODS)}, fpfh-icp, or package.module:ClassName; a +verify suffix "
        "(e.g. fpfh-icp+verify) re-ranks its first 9 hypotheses by waldo's Eq. 3 x depth-consistency score, "
        "+verify-icp after ICP on the depth",
    )
    parser.add_argument("--weights", default=None, help="checkpoint .pt, or 'random' (untrained, smoke tests only)")
    parser.add_argument(
        "--masks", choices=("gt", "noisy", "detector"), default="gt",
        help="target masks: ground truth, corrupted ground truth, or a detector's (see --detections)",
    )
    parser.add_argument(
        "--detections", type=Path, default=None,
        help="detections JSON of `waldo-bench detect` on this dataset (needs --masks detector; default: run the detector)",
    )
    parser.add_argument("--detector", default="rgbd-templates", help="detector run when --masks detector has no --detections")
    parser.add_argument(
        "--noise-level", type=float, default=None, help="mask corruption severity in [0, 1] (default 0.5; needs --masks noisy)"
    )
    parser.add_argument("--out", required=True, type=Path, help="results CSV to write (an existing one needs --overwrite)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out CSV and its .config.json")
    parser.add_argument("--split", default="test", help="dataset split (default: test)")
    parser.add_argument("--targets", default="all", help="target preset of the dataset: all (default), bop19, occlusion")
    parser.add_argument("--config", default=None, help="estimator config YAML/JSON (default: the method's preset)")
    parser.add_argument("--seed", type=int, default=0, help="seed of every random choice (default 0)")
    parser.add_argument("--limit", type=int, default=None, help="only the first N images (for quick checks)")
    parser.add_argument(
        "--per-decile", type=int, default=None,
        help="only the first N images of each requested visibility decile (score with the same --per-decile)",
    )
    parser.add_argument("--template-cache", type=Path, default=None, help="template cache folder (default ~/.cache/waldo-bench)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    parser.set_defaults(handler=run)


def make_estimator(method: str, weights: str | None, config_path: str | None, seed: int) -> Any:
    """The ``waldo.types.Estimator`` for ``method`` (the shared ``tasks.methods`` registry unless
    an estimator config file is given; a ``+verify`` method then verifies the configured base)."""
    from tasks.methods import VERIFY_SUFFIXES, build_estimator, parse_methods, split_verify
    from waldo.config import load_config, preset

    parse_methods(method)
    if config_path is None:
        return build_estimator(method, weights=weights, seed=seed)
    base_name, suffix = split_verify(method)
    if suffix is not None:
        from waldo.rerank import DEFAULT_BUDGET, VerifiedEstimator, VerifySettings

        base = make_estimator(base_name, weights, config_path, seed)
        return VerifiedEstimator(base, VerifySettings(DEFAULT_BUDGET, VERIFY_SUFFIXES[suffix], seed), name=method)
    if method not in METHODS:
        from tasks.errors import TasksError

        raise TasksError(f"--config applies to {', '.join(METHODS)} only, not {method!r}")
    if method == "vit-ransac":
        from waldo.baselines.vit_ransac import VitRansacEstimator

        cfg = load_config(config_path) if config_path else preset("waldo")
        return VitRansacEstimator(cfg, weights=weights, seed=seed)
    from waldo.pipeline import WaldoEstimator

    cfg = load_config(config_path) if config_path else preset(method)
    return WaldoEstimator(cfg, weights=weights, seed=seed)


def _mask_summary(records: list[dict[str, Any]] | None) -> dict[str, Any] | None:
    """Targets, how many got a detection, and the median mask IoU of those that did."""
    if not records:
        return None
    import numpy as np

    ious = [r["mask_iou"] for r in records if r.get("detected", True) and r.get("mask_iou") is not None]
    return {
        "targets": len(records),
        "with_mask": sum(1 for r in records if r.get("detected", True)),
        "median_mask_iou": float(np.median(ious)) if ious else None,
        "mask_iou_at_least_0.5": sum(1 for v in ious if v >= 0.5),
    }


def run(args: argparse.Namespace) -> int:
    """Handler of ``waldo-bench estimate``."""
    import os

    from tasks.errors import TasksError

    if args.limit is not None and args.limit < 1:
        raise TasksError(f"--limit {args.limit}: expected a number of images >= 1 (leave it out for every image)")
    if args.noise_level is not None and args.masks != "noisy":
        raise TasksError(f"--noise-level {args.noise_level} applies only with --masks noisy (the masks are {args.masks!r})")
    if args.detections is not None and args.masks != "detector":
        raise TasksError(f"--detections {args.detections} applies only with --masks detector (the masks are {args.masks!r})")
    noise_level = 0.5 if args.noise_level is None else args.noise_level
    if not 0.0 <= noise_level <= 1.0:
        raise TasksError(f"--noise-level {noise_level} is outside [0, 1]; 0 = clean masks, 1 = strongest corruption")
    from tasks.sweep.outputs import check_output_path

    check_output_path(args.out, args.overwrite)
    from tasks.evaluation.estimate import template_cache_dir

    cache_dir = template_cache_dir(args.template_cache)
    # libgomp's spinning workers collapse under CPU contention (a 2-thread estimate went from 0.56 s
    # to 7.5 s on a shared 2-core machine); passive waiting costs nothing when the cores are free.
    # Must be set before torch loads its OpenMP runtime; an explicit user setting wins.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import numpy as np
    import torch

    from atomic_files import write_text_atomic
    from sim_scenes.bop import BopDataset
    from tasks.evaluation.estimate import estimate_dataset
    from tasks.scoring.results_io import write_results_csv
    from waldo.config import config_to_dict

    torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    dataset = BopDataset(args.dataset, split=args.split)
    detections = None
    if args.masks == "detector":
        from waldo.detection import DETECTOR_METHODS

        if args.detector not in DETECTOR_METHODS:
            raise TasksError(f"--detector {args.detector!r} is not a detector; choose one of {', '.join(DETECTOR_METHODS)}")
        if args.detections is not None:
            from tasks.evaluation.detect import load_dataset_detections

            detections = load_dataset_detections(args.detections, dataset)
    if args.per_decile is not None and args.per_decile < 1:
        raise TasksError(f"--per-decile {args.per_decile}: expected a number of images >= 1")
    from tasks.evaluation.estimate import images_per_decile

    estimator = make_estimator(args.method, args.weights, args.config, args.seed)
    run_ = estimate_dataset(
        dataset, estimator, targets=args.targets, masks=args.masks, noise_level=noise_level, seed=args.seed,
        limit=args.limit, template_cache=cache_dir, progress=not args.no_progress, desc=f"estimate {args.method}",
        detections=detections, detector=args.detector, only_images=images_per_decile(dataset, args.per_decile),
    )
    rows, reasons, instance_times, prep_s = run_.rows, run_.no_estimate, run_.instance_times_s, run_.template_preparation_s
    images = range(run_.n_images)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_results_csv(args.out, rows)
    resolved = {
        "method": args.method,
        "weights": getattr(estimator, "weights_description", None if args.weights is None else str(args.weights)),
        "dataset": str(args.dataset),
        "split": args.split,
        "targets": args.targets,
        "masks": args.masks,
        "noise_level": noise_level if args.masks == "noisy" else 0.0,
        "detections": None if args.detections is None else str(args.detections),
        "detector": args.detector if args.masks == "detector" and args.detections is None else None,
        "mask_summary": _mask_summary(run_.extra.get("masks")),
        "seed": args.seed,
        "per_decile": args.per_decile,
        "images": len(images),
        "estimates": len(rows),
        "no_estimate": dict(reasons),
        "scale_warnings": run_.extra.get("scale_warnings"),
        "median_instance_time_s": float(np.median(instance_times)) if instance_times else None,
        "template_preparation_s": prep_s,
        "config": config_to_dict(estimator.config) if hasattr(estimator, "config") else None,
    }
    write_text_atomic(Path(str(args.out) + ".config.json"), json.dumps(resolved, indent=2))
    if run_.extra.get("masks"):
        write_text_atomic(Path(str(args.out) + ".masks.json"), json.dumps(run_.extra["masks"], indent=1))
    log.info(
        "%d estimates over %d images written to %s (%d without estimate); median %.3f s per instance",
        len(rows), len(images), args.out, sum(reasons.values()), resolved["median_instance_time_s"] or float("nan"),
    )
    return 0
