"""Run a detector over a BOP dataset: the loop behind ``waldo-bench detect`` and ``estimate --masks detector``.

Each image's candidate objects (and how many instances of each) come from the dataset's targets
file (BOP's test targets: the detector is told which objects to look for, not where), their
``ObjectModel``s are prepared once per object (``waldo.templates.prepare_object_model``, cached on
disk) and the detector (``waldo.detection``) runs per image. Detections are written as BOP
COCO-style JSON (``tasks.scoring.detection``: RLE masks, ``category_id`` = obj_id, ``image_id`` =
im_id within ``scene_id``, ``time`` = the image's detection seconds), with a sidecar
``<out>.config.json`` holding the method, the dataset fingerprint (so a detections file is never
used on another dataset) and the timings.
"""

from __future__ import annotations

import json
import logging
import statistics
import time
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from tasks.errors import TasksError
from tasks.scoring.detection import dataset_fingerprint  # re-exported: detect writes it, scoring checks it
from waldo.detection.detector import DETECTOR_METHODS, DetectionTimings

__all__ = [
    "DETECTOR_METHODS",
    "DatasetDetector",
    "DetectionRun",
    "ImageTiming",
    "dataset_fingerprint",
    "detect_dataset",
    "image_candidates",
    "load_dataset_detections",
    "write_detection_run",
]

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class ImageTiming:
    """One image's detector times (``waldo.detection.DetectionTimings``) and proposal count."""

    scene_id: int
    im_id: int
    timings: DetectionTimings
    n_proposals: int


@dataclass(frozen=True)
class DetectionRun:
    """detections: ``tasks.scoring.detection.Detection`` entries (RLE masks) of every image;
    timings: per image; template_preparation_s: per object, one-off (cached afterwards)."""

    method: str
    detections: list[Any]
    timings: list[ImageTiming]
    template_preparation_s: dict[int, float]
    targets: str
    extra: dict[str, Any] = field(default_factory=dict)

    def timing_summary(self) -> dict[str, Any]:
        """Median seconds per image, total and per stage, and the stages' shares of the total."""
        if not self.timings:
            return {"images": 0}
        times = [t.timings for t in self.timings]
        total = [t.total_s for t in times]
        props = sum(t.proposals_s for t in times)
        ident = sum(t.identification_s for t in times)
        return {
            "images": len(self.timings),
            "median_image_s": statistics.median(total),
            "median_proposals_s": statistics.median(t.proposals_s for t in times),
            "median_identification_s": statistics.median(t.identification_s for t in times),
            "proposals_share": props / max(props + ident, 1e-12),
            "identification_share": ident / max(props + ident, 1e-12),
            "median_proposals_per_image": statistics.median(t.n_proposals for t in self.timings),
            "median_image_cpu_s": statistics.median(t.proposals_cpu_s + t.identification_cpu_s for t in times),
            "median_proposals_cpu_s": statistics.median(t.proposals_cpu_s for t in times),
            "median_identification_cpu_s": statistics.median(t.identification_cpu_s for t in times),
        }


def image_candidates(dataset: Any, targets: str) -> dict[tuple[int, int], dict[int, int]]:
    """(scene_id, im_id) -> {obj_id: instance count} from the dataset's targets preset."""
    from sim_scenes.errors import BopFormatError

    try:
        listed = dataset.targets(targets)
    except BopFormatError as exc:
        raise TasksError(
            f"{exc}; the detector is told which objects each image holds by the dataset's targets file "
            f"(preset {targets!r}): regenerate the dataset with `waldo-bench scenes` or pick another --targets"
        ) from None
    out: dict[tuple[int, int], dict[int, int]] = defaultdict(dict)
    for t in listed:
        out[(t.scene_id, t.im_id)][t.obj_id] = out[(t.scene_id, t.im_id)].get(t.obj_id, 0) + t.inst_count
    return dict(out)


class DatasetDetector:
    """One detector over one dataset: prepares each candidate object's model once and detects per
    image. ``detect(scene_id, im_id, candidates, renderer)`` -> ``waldo.detection.ImageDetections``."""

    def __init__(self, dataset: Any, method: str = "rgbd-templates", template_cache: Path | None = None,
                 progress: bool = False, settings: Any = None) -> None:
        from waldo.detection import RgbdTemplateDetector

        if method not in DETECTOR_METHODS:
            raise TasksError(f"detector method {method!r} is unknown; choose one of {', '.join(DETECTOR_METHODS)}")
        self.dataset = dataset
        self.method = method
        self.template_cache = template_cache
        self.progress = progress
        self.detector = RgbdTemplateDetector(settings)
        self.models: dict[int, Any] = {}
        self.preparation_s: dict[int, float] = {}

    def model(self, obj_id: int, renderer: Any) -> Any:
        from waldo.templates import TemplateSettings, prepare_object_model

        if obj_id not in self.models:
            info = self.dataset.models_info.get(obj_id)
            if info is None:
                raise TasksError(
                    f"{self.dataset.root}: obj_id {obj_id} is a target but has no models_info entry "
                    f"(known: {sorted(self.dataset.models_info)}); the dataset's models/ folder is incomplete"
                )
            t0 = time.perf_counter()
            model = prepare_object_model(
                self.dataset.model_mesh(obj_id), obj_id, renderer, diameter_mm=info.diameter_mm, name=info.name,
                settings=TemplateSettings(), cache_dir=self.template_cache, progress=self.progress,
            )
            self.detector.signature(model)  # one-off, counted with the templates
            self.models[obj_id] = model
            self.preparation_s[obj_id] = time.perf_counter() - t0
        return self.models[obj_id]

    def detect(self, scene_id: int, im_id: int, candidates: Mapping[int, int], renderer: Any,
               rgb: np.ndarray | None = None, depth_m: np.ndarray | None = None) -> Any:
        models = [self.model(obj_id, renderer) for obj_id in sorted(candidates)]
        K, _ = self.dataset.camera(scene_id, im_id)
        rgb = self.dataset.rgb(scene_id, im_id) if rgb is None else rgb
        depth_m = self.dataset.depth_m(scene_id, im_id) if depth_m is None else depth_m
        return self.detector.detect(rgb, depth_m, K, models, inst_counts=candidates)


def _select_images(by_image: Mapping[tuple[int, int], Any], root: Any, targets: str, limit: int | None,
                   only_images: set[tuple[int, int]] | None) -> list[tuple[int, int]]:
    images = sorted(by_image)
    if only_images is not None:
        images = [key for key in images if key in only_images]
        if not images and by_image:
            raise TasksError(f"{root}: none of the {len(by_image)} images with targets is among the images asked for")
    if limit is not None:
        if isinstance(limit, bool) or int(limit) < 1:
            raise TasksError(f"limit {limit}: expected a number of images >= 1 (leave it out for every image)")
        images = images[: int(limit)]
    if not images:
        raise TasksError(f"{root}: no targets in preset {targets!r}; generate scenes or pick another targets preset")
    return images


def detect_dataset(
    dataset: Any,
    method: str = "rgbd-templates",
    targets: str = "all",
    limit: int | None = None,
    only_images: set[tuple[int, int]] | None = None,
    template_cache: Path | None = None,
    progress: bool = True,
    settings: Any = None,
) -> DetectionRun:
    """Detect every image's candidate objects (``image_candidates``) in ``dataset`` (a ``BopDataset``)."""
    from sim_scenes.mesh_render import MeshRenderer
    from tasks.scoring.detection import Detection as CocoDetection
    from tasks.scoring.detection import encode_mask_rle

    by_image = image_candidates(dataset, targets)
    images = _select_images(by_image, dataset.root, targets, limit, only_images)
    runner = DatasetDetector(dataset, method, template_cache, progress=progress, settings=settings)
    out: list[Any] = []
    timings: list[ImageTiming] = []
    with MeshRenderer() as renderer:
        for scene_id, im_id in tqdm(images, desc=f"detect {method}", unit="img", disable=not progress):
            for obj_id in by_image[(scene_id, im_id)]:  # template preparation outside the image's time
                runner.model(obj_id, renderer)
            result = runner.detect(scene_id, im_id, by_image[(scene_id, im_id)], renderer)
            timings.append(ImageTiming(scene_id, im_id, result.timings, result.n_proposals))
            for det in sorted(result.detections, key=lambda d: -d.score):
                out.append(CocoDetection(
                    scene_id=int(scene_id), im_id=int(im_id), obj_id=int(det.obj_id), score=float(det.score),
                    bbox_xywh=tuple(float(v) for v in det.bbox_xywh), segmentation=encode_mask_rle(det.mask),  # type: ignore[arg-type]
                    time_s=float(result.timings.total_s),
                ))
    return DetectionRun(method=method, detections=out, timings=timings, template_preparation_s=dict(runner.preparation_s),
                        targets=targets)


def write_detection_run(path: Path, run: DetectionRun, dataset: Any, split: str, settings: Mapping[str, Any] | None = None) -> None:
    """The detections JSON at ``path`` and ``<path>.config.json`` (method, dataset fingerprint, timings)."""
    from atomic_files import write_text_atomic

    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps([d.to_json() for d in run.detections]))
    config = {
        "method": run.method,
        "dataset": str(dataset.root),
        "split": split,
        "dataset_fingerprint": dataset_fingerprint(dataset),
        "targets": run.targets,
        "detections": len(run.detections),
        "timing": run.timing_summary(),
        "template_preparation_s": run.template_preparation_s,
        "per_image": [
            {"scene_id": t.scene_id, "im_id": t.im_id, "proposals_s": round(t.timings.proposals_s, 4),
             "identification_s": round(t.timings.identification_s, 4), "proposals_cpu_s": round(t.timings.proposals_cpu_s, 4),
             "identification_cpu_s": round(t.timings.identification_cpu_s, 4), "proposals": t.n_proposals}
            for t in run.timings
        ],
        "settings": dict(settings or {}),
    }
    write_text_atomic(Path(str(path) + ".config.json"), json.dumps(config, indent=2))


def load_dataset_detections(path: Path, dataset: Any) -> dict[tuple[int, int], list[Any]]:
    """The detections of ``path`` as ``waldo.detection.Detection``s (decoded masks) per (scene_id, im_id).

    Refused with a ``TasksError`` naming the fix: a file written for another dataset (its
    ``.config.json`` fingerprint differs), an image the dataset lacks, a mask of another size.
    """
    from pycocotools import mask as mask_utils

    from tasks.scoring.detection import check_detections_dataset, read_detections
    from waldo.detection import Detection

    path = Path(path)
    if not path.is_file():
        raise TasksError(f"--detections {path}: no such file; write one with `waldo-bench detect --dataset DIR --out {path}`")
    check_detections_dataset(path, dataset)
    entries = read_detections(path)
    known = {(s, i) for s in dataset.scene_ids() for i in dataset.image_ids(s)}
    out: dict[tuple[int, int], list[Any]] = defaultdict(list)
    for index, entry in enumerate(entries):
        key = (entry.scene_id, entry.im_id)
        if key not in known:
            raise TasksError(
                f"--detections {path}: entry {index} is for scene {entry.scene_id} image {entry.im_id}, which "
                f"{dataset.root} does not have; the file belongs to another dataset: detect on this one"
            )
        if entry.segmentation is None:
            raise TasksError(f"--detections {path}: entry {index} has no segmentation; --masks detector needs RLE masks")
        rle = {"size": entry.segmentation["size"], "counts": entry.segmentation["counts"].encode("ascii")}
        mask = mask_utils.decode(rle).astype(bool)
        x, y, w, h = (int(round(v)) for v in entry.bbox_xywh)
        out[key].append(Detection(obj_id=entry.obj_id, score=entry.score, mask=mask, bbox_xywh=(x, y, w, h)))
    return dict(out)
