"""``waldo-bench detect``: instance detections (COCO JSON with RLE masks) of a BOP dataset's target objects.

    waldo-bench detect --dataset DIR --out detections.json [--method rgbd-templates]
                       [--targets all|bop19|occlusion] [--limit N] [--overwrite]

Each image is searched for the objects its targets file lists (BOP's test targets: which objects,
how many instances; never where). ``rgbd-templates`` needs no training and no download: support
plane removal (RANSAC on the depth), depth-discontinuity and colour-edge segmentation into
class-agnostic proposals, then identification of every proposal against each candidate object's
rendered templates (colour histograms, size, FPFH shape; ``waldo.detection``). The output is a
JSON list of ``{scene_id, image_id, category_id (= obj_id), score, bbox, segmentation (RLE),
time}`` that ``waldo-bench score --results detections.json`` scores (COCO AP / AR, mAPD / mARD per
visibility decile) and ``waldo-bench estimate --masks detector --detections detections.json``
estimates poses from. ``<out>.config.json`` holds the method, the dataset fingerprint (a file for
another dataset is refused later) and the median time per image with the share spent in
proposals and in identification (template preparation is one-off per object and reported apart).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

__all__ = ["register", "run"]

log = logging.getLogger(__name__)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``detect`` subcommand."""
    parser = subparsers.add_parser(
        "detect",
        help="detect the target objects of a BOP dataset (COCO JSON with RLE masks)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--dataset", required=True, type=Path, help="BOP dataset root (models/ and the split)")
    parser.add_argument("--out", required=True, type=Path, help="detections JSON to write (an existing one needs --overwrite)")
    parser.add_argument("--method", default="rgbd-templates", help="detector (default and only one so far: rgbd-templates)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out JSON and its .config.json")
    parser.add_argument("--split", default="test", help="dataset split (default: test)")
    parser.add_argument("--targets", default="all", help="targets preset naming each image's objects: all (default), bop19, occlusion")
    parser.add_argument("--limit", type=int, default=None, help="only the first N images (for quick checks)")
    parser.add_argument(
        "--per-decile", type=int, default=None,
        help="only the first N images of each requested visibility decile (a balanced subset; score then uses those images)",
    )
    parser.add_argument("--template-cache", type=Path, default=None, help="template cache folder (default ~/.cache/waldo-bench)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``waldo-bench detect``."""
    from tasks.errors import TasksError

    if args.limit is not None and args.limit < 1:
        raise TasksError(f"--limit {args.limit}: expected a number of images >= 1 (leave it out for every image)")
    if args.out.suffix.lower() != ".json":
        raise TasksError(f"--out {args.out}: detections are written as COCO JSON; give the file a .json suffix")
    from waldo.detection import DETECTOR_METHODS

    if args.method not in DETECTOR_METHODS:
        raise TasksError(f"--method {args.method!r} is not a detector; choose one of {', '.join(DETECTOR_METHODS)}")
    from tasks.sweep.outputs import check_output_path

    check_output_path(args.out, args.overwrite)
    from tasks.evaluation.estimate import images_per_decile, template_cache_dir

    cache_dir = template_cache_dir(args.template_cache)
    from sim_scenes.bop import BopDataset
    from tasks.evaluation.detect import detect_dataset, write_detection_run

    if args.per_decile is not None and args.per_decile < 1:
        raise TasksError(f"--per-decile {args.per_decile}: expected a number of images >= 1")
    dataset = BopDataset(args.dataset, split=args.split)
    run_ = detect_dataset(dataset, method=args.method, targets=args.targets, limit=args.limit, template_cache=cache_dir,
                          only_images=images_per_decile(dataset, args.per_decile), progress=not args.no_progress)
    write_detection_run(args.out, run_, dataset, args.split, settings={"limit": args.limit, "per_decile": args.per_decile})
    timing = run_.timing_summary()
    print(
        f"{len(run_.detections)} detections over {timing['images']} images written to {args.out}\n"
        f"median {timing['median_image_s']:.3f} s per image: proposals {timing['median_proposals_s']:.3f} s, "
        f"identification {timing['median_identification_s']:.3f} s "
        f"(shares of the total {100 * timing['proposals_share']:.0f} % / {100 * timing['identification_share']:.0f} %); "
        f"CPU time {timing['median_image_cpu_s']:.3f} s per image ({timing['median_proposals_cpu_s']:.3f} / "
        f"{timing['median_identification_cpu_s']:.3f} s); "
        f"template preparation {sum(run_.template_preparation_s.values()):.1f} s for {len(run_.template_preparation_s)} objects (one-off)"
    )
    print(f"score it: waldo-bench score --dataset {args.dataset} --results {args.out}")
    return 0
