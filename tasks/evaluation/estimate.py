"""Run one estimator over a BOP dataset's targets: the loop behind ``estimate`` and ``bench``.

Every target instance is estimated from its ground-truth visible mask (optionally corrupted by
the paper's mask augmentations, ``waldo.augment.corrupt_mask``, to stand in for an imperfect
detector), or with ``masks="detector"`` from a detector's mask: the best (highest-scored)
detection of its object in its image (``waldo.detection.match_target``), from a detections file
or from running the detector (``tasks.evaluation.detect``); a target without one is a miss with reason
``not_detected``. ``EstimationRun.extra["masks"]`` keeps, per target, the detection's score and
its IoU with the ground-truth visible mask, so failures can be told apart (not found, wrong
mask, wrong pose). Template preparation is done once per object and reported apart from the
per-instance times. Instances without an estimate keep their reason and get no row (scoring
counts them as misses): a ``NoEstimate``, an estimator that raised on that instance, or an
estimate that fails ``tasks.scoring.pose_checks.pose_problem`` (NaN, not a rotation), the rule
``score`` applies to a results CSV. Estimates whose translation looks like a unit or scale
mistake against the observed depth (``scale_problem``) are kept, logged and counted in
``EstimationRun.extra["scale_warnings"]``. Before an image is estimated, its depth is checked
against the ground-truth poses (``sim_scenes.bop.BopDataset.check_depth_scale``): a dataset whose
``depth_scale`` is off stops with an error instead of giving poses 10x away, and an object of the
ground truth without a ``models_info.json`` entry stops it before any work
(``BopDataset.check_models_info``). ``template_cache_dir`` checks the template cache folder of
``estimate`` and ``detect`` before any work.
"""

from __future__ import annotations

import logging
import time
from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from tasks.errors import TasksError

__all__ = ["EstimationRun", "estimate_dataset", "images_per_decile", "template_cache_dir"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EstimationRun:
    """rows: ``tasks.scoring.ScoredPose`` per estimated instance (``time_s`` = the image's total).
    instance_times_s: per-instance estimation time (template preparation excluded)."""

    rows: list[Any]
    instance_times_s: list[float]
    no_estimate: dict[str, int]
    template_preparation_s: dict[int, float]
    n_images: int
    n_instances: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


def estimate_dataset(
    dataset: Any,
    estimator: Any,
    targets: str = "all",
    masks: str = "gt",
    noise_level: float = 0.5,
    seed: int = 0,
    limit: int | None = None,
    only_images: set[tuple[int, int]] | None = None,
    template_cache: Path | None = None,
    progress: bool = True,
    desc: str = "estimate",
    detections: Mapping[tuple[int, int], Sequence[Any]] | None = None,
    detector: str = "rgbd-templates",
) -> EstimationRun:
    """Estimate every target of ``dataset`` (a ``sim_scenes.bop.BopDataset``) with ``estimator``.

    ``only_images``: restrict to these (scene_id, im_id); ``limit``: then keep the first N images.
    ``masks``: "gt", "noisy" or "detector"; with "detector", ``detections`` maps (scene_id, im_id)
    to ``waldo.detection.Detection``s (``tasks.evaluation.detect.load_dataset_detections``), or when None the
    ``detector`` runs on each image.
    """
    from sim_scenes.mesh_render import MeshRenderer
    from tasks.plugins import estimate_result_problem
    from tasks.scoring.pose_checks import scale_problem
    from tasks.scoring.recall import ScoredPose
    from waldo.detection import mask_iou, match_target
    from waldo.templates import TemplateSettings, prepare_object_model
    from waldo.types import Observation

    if masks not in ("gt", "noisy", "detector"):
        raise TasksError(f"masks={masks!r}; choose 'gt', 'noisy' or 'detector'")
    if detections is not None and masks != "detector":
        raise TasksError(f"detections apply only with masks='detector' (the masks are {masks!r})")
    if not 0.0 <= noise_level <= 1.0:
        raise TasksError(f"noise level {noise_level} is outside [0, 1]; 0 = clean masks, 1 = strongest corruption")
    if limit is not None and (isinstance(limit, bool) or int(limit) < 1):
        raise TasksError(f"limit={limit!r}: expected a number of images >= 1 (or no limit)")
    if masks == "noisy":
        from waldo.augment import corrupt_mask
    by_image: dict[tuple[int, int], set[int]] = defaultdict(set)
    for t in dataset.targets(targets):
        by_image[(t.scene_id, t.im_id)].add(t.obj_id)
    images = sorted(by_image)
    if only_images is not None:
        images = [key for key in images if key in only_images]
        if not images and by_image:
            raise TasksError(f"{dataset.root}: none of the {len(by_image)} images with targets is among the images asked for")
    if limit is not None:
        images = images[:limit]
    if not images:
        raise TasksError(f"{dataset.root}: no targets in preset {targets!r}; generate scenes or pick another targets preset")
    if hasattr(dataset, "check_models_info"):  # an object without diameter and symmetries: named now, not midway
        dataset.check_models_info()

    models: dict[int, Any] = {}
    prep_s: dict[int, float] = {}
    rows: list[Any] = []
    reasons: Counter[str] = Counter()
    instance_times: list[float] = []
    scale_warnings: Counter[str] = Counter()
    first_scale_warning = ""
    depth_checked: set[int] = set()
    n_instances = 0
    mask_records: list[dict[str, Any]] = []
    detection_times: list[float] = []
    runner = None
    if masks == "detector":
        if detections is None:
            from tasks.evaluation.detect import DatasetDetector

            runner = DatasetDetector(dataset, detector, template_cache, progress=progress)
        candidates: dict[tuple[int, int], dict[int, int]] = defaultdict(dict)
        for t in dataset.targets(targets):
            candidates[(t.scene_id, t.im_id)][t.obj_id] = candidates[(t.scene_id, t.im_id)].get(t.obj_id, 0) + t.inst_count

    def miss(reason: str, where: str, warn: bool = False) -> None:
        reasons[reason] += 1
        (log.warning if warn else log.info)("%s: no estimate (%s)", where, reason)

    with MeshRenderer() as renderer:
        for scene_id, im_id in tqdm(images, desc=desc, unit="img", disable=not progress):
            if scene_id not in depth_checked and hasattr(dataset, "check_depth_scale"):
                dataset.check_depth_scale(scene_id, im_id)  # once per scene: one depth_scale for all
                depth_checked.add(scene_id)
            K, _ = dataset.camera(scene_id, im_id)
            rgb = dataset.rgb(scene_id, im_id)
            depth_m = dataset.depth_m(scene_id, im_id)
            image_detections: Sequence[Any] = ()
            if masks == "detector":
                if runner is not None:
                    for obj_id in candidates[(scene_id, im_id)]:  # template preparation is not detection time
                        runner.model(obj_id, renderer)
                    found = runner.detect(scene_id, im_id, candidates[(scene_id, im_id)], renderer, rgb, depth_m)
                    image_detections = found.detections
                    detection_times.append(found.timings.total_s)
                else:
                    image_detections = detections.get((scene_id, im_id), ())  # type: ignore[union-attr]
            image_rows: list[tuple[int, Any]] = []
            image_time = 0.0
            for gt_id, inst in enumerate(dataset.gt(scene_id, im_id)):
                if inst.obj_id not in by_image[(scene_id, im_id)] or inst.px_count_visib == 0:
                    continue
                n_instances += 1
                if inst.obj_id not in models:
                    t0 = time.perf_counter()
                    info = dataset.models_info[inst.obj_id]
                    models[inst.obj_id] = prepare_object_model(
                        dataset.model_mesh(inst.obj_id), inst.obj_id, renderer, diameter_mm=info.diameter_mm,
                        name=info.name, settings=TemplateSettings(), cache_dir=template_cache, progress=progress,
                    )
                    prep_s[inst.obj_id] = time.perf_counter() - t0
                mask = inst.mask_visib
                where = f"scene {scene_id} image {im_id} gt {gt_id} (obj {inst.obj_id})"
                detection_score = 1.0
                if masks == "noisy":
                    mask = corrupt_mask(mask, np.random.default_rng([seed, scene_id, im_id, gt_id]), noise_level)
                    mask_records.append({"scene_id": scene_id, "im_id": im_id, "gt_id": gt_id, "obj_id": inst.obj_id,
                                         "visib_fract": inst.visib_fract, "mask_iou": mask_iou(mask, inst.mask_visib)})
                elif masks == "detector":
                    match = match_target(image_detections, inst.obj_id, inst.mask_visib)
                    mask_records.append({
                        "scene_id": scene_id, "im_id": im_id, "gt_id": gt_id, "obj_id": inst.obj_id,
                        "visib_fract": inst.visib_fract, "detected": match.detection is not None,
                        "detection_score": None if match.detection is None else match.detection.score,
                        "mask_iou": match.iou,
                    })
                    if match.detection is None:
                        miss("not_detected", where)
                        continue
                    mask, detection_score = match.detection.mask, float(match.detection.score)
                obs = Observation(rgb=rgb, depth_m=depth_m, K=K, mask=mask, obj_id=inst.obj_id,
                                  detection_score=detection_score, scene_id=scene_id, im_id=im_id)
                t0 = time.perf_counter()
                try:
                    result = estimator.estimate(obs, models[inst.obj_id])
                except Exception as exc:  # noqa: BLE001 - one failing instance costs that instance, not the run
                    miss(f"estimator_error: {type(exc).__name__}: {exc}", where, warn=True)
                    continue
                elapsed = time.perf_counter() - t0
                # the check the sweep applies too: a return that cannot be scored is a miss with its reason
                checked = estimate_result_problem(result, estimator)
                if checked is not None:
                    invalid = checked[0] == "invalid_estimate"
                    miss(f"invalid_estimate: {checked[1]}" if invalid else checked[1], where, warn=invalid)
                    continue
                best = result[0]
                scale = scale_problem(best.t_cam_obj_mm, models[inst.obj_id].diameter_mm, depth_m, mask)
                if scale is not None:
                    if not scale_warnings:
                        first_scale_warning = f"{where}: {scale}"
                        log.warning("%s: implausible translation: %s", where, scale)
                    scale_warnings[scale.split(":")[-1].strip()] += 1
                # model-side preparation is one-off per object (cached), reported separately
                prep = getattr(best, "timings_s", {}).get("model_preparation", 0.0)
                elapsed -= prep
                prep_s[inst.obj_id] = prep_s.get(inst.obj_id, 0.0) + prep
                image_time += elapsed
                instance_times.append(elapsed)
                image_rows.append((inst.obj_id, best))
            for obj_id, est in image_rows:
                rows.append(ScoredPose(scene_id, im_id, obj_id, float(est.score), est.R_cam_obj, est.t_cam_obj_mm, image_time))
    extra: dict[str, Any] = {}
    if mask_records:
        extra["masks"] = mask_records
    if detection_times:
        extra["detection_times_s"] = detection_times
    if scale_warnings:
        n = sum(scale_warnings.values())
        log.warning(
            "%d of %d estimates have an implausible translation for the observed depth (first: %s); "
            "pose estimates must be in mm in the OpenCV camera frame", n, len(rows), first_scale_warning,
        )
        extra["scale_warnings"] = {"count": n, "first": first_scale_warning, "kinds": dict(scale_warnings)}
    return EstimationRun(
        rows=rows,
        instance_times_s=instance_times,
        no_estimate=dict(reasons),
        template_preparation_s=prep_s,
        n_images=len(images),
        n_instances=n_instances,
        extra=extra,
    )


def images_per_decile(dataset: Any, per_decile: int | None) -> set[tuple[int, int]] | None:
    """The first ``per_decile`` images of each requested visibility decile (from ``image_meta``).

    A bounded, decile-balanced subset (a plain ``limit`` would keep only the first deciles, since
    ``waldo-bench scenes`` numbers images band by band). None keeps every image.
    """
    if per_decile is None:
        return None
    from tasks.scoring.recall import visibility_decile

    chosen: dict[int, list[tuple[int, int]]] = defaultdict(list)
    for scene_id in dataset.scene_ids():
        for im_id in dataset.image_ids(scene_id):
            band = dataset.image_meta(scene_id, im_id).get("requested_visibility") or [0.0, 1.0]
            decile = visibility_decile(band[0])  # the band's lower edge opens its decile
            if len(chosen[decile]) < per_decile:
                chosen[decile].append((scene_id, im_id))
    return {key for keys in chosen.values() for key in keys}


def template_cache_dir(template_cache: Path | None) -> Path | None:
    """The templates folder of ``--template-cache FOLDER`` (``FOLDER/templates``; None: waldo's
    default cache), refused before any work when it cannot take files (a file given as the folder,
    an unwritable place, or ``$WALDO_BENCH_CACHE`` pointing at a file)."""
    from atomic_files import cache_folder_problem
    from waldo.templates import default_cache_dir

    folder = None if template_cache is None else Path(template_cache) / "templates"
    problem = cache_folder_problem(default_cache_dir() if folder is None else folder,
                                   None if folder is None else "--template-cache")
    if problem is not None:
        raise TasksError(problem)
    return folder
