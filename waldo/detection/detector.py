"""The ``rgbd-templates`` detector: proposals (``waldo.detection.proposals``) identified against
each candidate object's templates (``waldo.detection.identify``), no training, no download.

Per image, every proposal is scored against every candidate object, then:

* primary detections: (proposal, object) pairs are taken greedily by score, each object at most
  its instance count, a proposal overlapping an already taken primary mask by more than
  ``max_primary_overlap`` (of the smaller mask) is skipped, so one region explains one object;
* alternatives: for each object, up to ``max_alternatives`` further proposals that are not
  near-duplicates (mask IoU < ``duplicate_iou``) of its detections, scored ``alternative_factor``
  times their match score. They rank below the primary ones and raise recall where the primary
  choice was wrong (COCO AR counts the best of up to 100 detections per image and object).

Scores below ``min_score`` are dropped. ``detect_image`` is the per-image entry; the object
signatures are cached per ``RgbdTemplateDetector`` (keyed by the model's mesh hash and diameter).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from waldo.detection.identify import (
    IdentifySettings,
    ObjectSignature,
    image_shape,
    object_signature,
    region_features,
    score_region,
)
from waldo.detection.proposals import ProposalSettings, oversegment, proposal_masks
from waldo.errors import ModelError, ObservationError
from waldo.geometry import depth_normals
from waldo.types import ObjectModel

__all__ = [
    "Detection",
    "DetectionTimings",
    "DetectorSettings",
    "ImageDetections",
    "TargetMatch",
    "RgbdTemplateDetector",
    "detect_image",
    "detect_scene_objects",
    "mask_iou",
    "match_target",
    "DETECTOR_METHODS",
]

#: Detector names offered by ``waldo-bench detect --method``.
DETECTOR_METHODS: tuple[str, ...] = ("rgbd-templates",)


@dataclass(frozen=True)
class Detection:
    """One detected instance: ``mask`` (H, W) bool, ``bbox_xywh`` its pixel box [x, y, w, h],
    ``score`` in [0, 1], ``rank`` 0 for a primary detection, 1.. for an object's alternatives."""

    obj_id: int
    score: float
    mask: np.ndarray
    bbox_xywh: tuple[int, int, int, int]
    rank: int = 0
    proposal_kind: str = ""


@dataclass(frozen=True)
class DetectionTimings:
    """Seconds spent on one image: proposals (plane, segmentation, proposal masks) and
    identification (region features, scoring against every candidate, assignment); wall clock,
    and this process's CPU time (``*_cpu_s``: the cost apart from other jobs on a shared machine)."""

    proposals_s: float
    identification_s: float
    proposals_cpu_s: float = 0.0
    identification_cpu_s: float = 0.0

    @property
    def total_s(self) -> float:
        return self.proposals_s + self.identification_s


@dataclass(frozen=True)
class ImageDetections:
    detections: tuple[Detection, ...]
    timings: DetectionTimings
    n_proposals: int


@dataclass(frozen=True)
class TargetMatch:
    """The detection a target takes: the highest-scored detection of its object in its image
    (chosen without the ground truth), and its mask IoU with the target's ground-truth visible
    mask (None when no ground truth was given). ``detection`` None: ``reason`` = ``not_detected``."""

    detection: Detection | None
    iou: float | None
    reason: str | None = None


@dataclass(frozen=True)
class DetectorSettings:
    proposals: ProposalSettings = field(default_factory=ProposalSettings)
    identify: IdentifySettings = field(default_factory=IdentifySettings)
    min_score: float = 0.05
    max_primary_overlap: float = 0.3
    max_alternatives: int = 3
    alternative_factor: float = 0.5
    duplicate_iou: float = 0.8


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (H, W) bool masks (0 when both are empty)."""
    union = int(np.logical_or(a, b).sum())
    return float(np.logical_and(a, b).sum()) / union if union else 0.0


def _bbox_xywh(mask: np.ndarray) -> tuple[int, int, int, int]:
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        return (0, 0, 0, 0)
    return (int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1))


def match_target(detections: Iterable[Detection], obj_id: int, gt_mask: np.ndarray | None = None) -> TargetMatch:
    """The best (highest-scored) detection of ``obj_id``, with its IoU against ``gt_mask``.

    The ground truth never chooses the detection: with several instances of one object in an
    image, every one of them takes the same top detection (the instance it overlaps gets the IoU).
    """
    own = [d for d in detections if int(d.obj_id) == int(obj_id)]
    if not own:
        return TargetMatch(None, None if gt_mask is None else 0.0, "not_detected")
    best = max(own, key=lambda d: (d.score, -d.rank))
    if gt_mask is not None and gt_mask.shape != best.mask.shape:
        raise ObservationError(f"ground-truth mask {gt_mask.shape} and detection mask {best.mask.shape} differ in size")
    return TargetMatch(best, None if gt_mask is None else mask_iou(best.mask, gt_mask))


class RgbdTemplateDetector:
    """``rgbd-templates``: see the module docstring. Reuse one instance across images: it caches
    the object signatures."""

    name = "rgbd-templates"

    def __init__(self, settings: DetectorSettings | None = None) -> None:
        self.settings = settings or DetectorSettings()
        self._signatures: dict[tuple[int, str, float], ObjectSignature] = {}

    def signature(self, model: ObjectModel) -> ObjectSignature:
        """The cached ``ObjectSignature`` of ``model`` (computed from its templates on first use)."""
        key = (int(model.obj_id), model.mesh_hash, float(model.diameter_mm))
        if key not in self._signatures:
            self._signatures[key] = object_signature(model, self.settings.identify)
        return self._signatures[key]

    def detect(
        self,
        rgb: np.ndarray,
        depth_m: np.ndarray,
        K: np.ndarray,
        object_models: Iterable[ObjectModel] | Mapping[int, ObjectModel],
        inst_counts: Mapping[int, int] | None = None,
    ) -> ImageDetections:
        """Detections of the candidate ``object_models`` in one RGB-D image, with timings.

        inst_counts: obj_id -> how many instances to expect (default 1 each), as BOP's targets give.
        """
        models = list(object_models.values()) if isinstance(object_models, Mapping) else list(object_models)
        if not models:
            raise ModelError("no candidate objects to detect: pass the ObjectModels of the objects in the image")
        depth_m = np.asarray(depth_m)
        if depth_m.ndim != 2 or not np.isfinite(depth_m).any() or not (depth_m > 0).any():
            raise ObservationError(f"depth {depth_m.shape} has no valid pixel: the detector needs an (H, W) depth in metres")
        s = self.settings
        sigs = [self.signature(m) for m in models]
        t0, c0 = time.perf_counter(), time.process_time()
        seg = oversegment(rgb, depth_m, K, s.proposals)
        proposals = proposal_masks(seg, s.proposals)
        t1, c1 = time.perf_counter(), time.process_time()
        normals = depth_normals(depth_m, K, seg.foreground)
        shape = image_shape(seg.points_mm, normals, seg.foreground, s.identify)
        scores = np.zeros((len(proposals), len(sigs)))
        for p, prop in enumerate(proposals):
            feats = region_features(prop.mask, rgb, seg.points_mm, shape, K, s.identify)
            for o, sig in enumerate(sigs):
                scores[p, o] = score_region(feats, sig, s.identify).score
        detections = self._assign(proposals, sigs, scores, inst_counts or {})
        t2, c2 = time.perf_counter(), time.process_time()
        return ImageDetections(tuple(detections), DetectionTimings(t1 - t0, t2 - t1, c1 - c0, c2 - c1), len(proposals))

    def _assign(self, proposals: list, sigs: list[ObjectSignature], scores: np.ndarray, counts: Mapping[int, int]) -> list[Detection]:
        s = self.settings
        areas = np.array([int(p.mask.sum()) for p in proposals])
        remaining = {sig.obj_id: int(counts.get(sig.obj_id, 1)) for sig in sigs}
        taken = np.zeros(proposals[0].mask.shape if proposals else (0, 0), dtype=bool)
        out: list[Detection] = []
        chosen: dict[int, list[int]] = {sig.obj_id: [] for sig in sigs}
        order = np.dstack(np.unravel_index(np.argsort(-scores, axis=None), scores.shape))[0]
        for p, o in order:
            score = float(scores[p, o])
            if score < s.min_score:
                break
            obj_id = sigs[o].obj_id
            if remaining[obj_id] <= 0:
                continue
            overlap = int(np.logical_and(proposals[p].mask, taken).sum())
            if overlap > s.max_primary_overlap * areas[p]:
                continue
            taken |= proposals[p].mask
            remaining[obj_id] -= 1
            chosen[obj_id].append(int(p))
            out.append(self._detection(proposals[p], obj_id, score, 0))
        for o, sig in enumerate(sigs):
            alternatives = 0
            for p in np.argsort(-scores[:, o]):
                if alternatives >= s.max_alternatives or scores[p, o] < s.min_score:
                    break
                if any(q == p or mask_iou(proposals[q].mask, proposals[p].mask) >= s.duplicate_iou for q in chosen[sig.obj_id]):
                    continue
                alternatives += 1
                chosen[sig.obj_id].append(int(p))
                out.append(self._detection(proposals[p], sig.obj_id, float(scores[p, o]) * s.alternative_factor, alternatives))
        return out

    @staticmethod
    def _detection(proposal: object, obj_id: int, score: float, rank: int) -> Detection:
        mask = proposal.mask  # type: ignore[attr-defined]
        return Detection(obj_id=int(obj_id), score=score, mask=mask, bbox_xywh=_bbox_xywh(mask), rank=rank,
                         proposal_kind=proposal.kind)  # type: ignore[attr-defined]


_DEFAULT: dict[DetectorSettings, RgbdTemplateDetector] = {}


def detect_image(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    K: np.ndarray,
    object_models: Iterable[ObjectModel] | Mapping[int, ObjectModel],
    inst_counts: Mapping[int, int] | None = None,
    settings: DetectorSettings | None = None,
) -> list[Detection]:
    """``rgbd-templates`` detections of the candidate objects in one RGB-D image (best first).

    rgb (H, W, 3) uint8, depth_m (H, W) metres (0 / NaN invalid), K (3, 3) OpenCV intrinsics,
    object_models: the candidates' ``ObjectModel``s with templates (``prepare_object_model``).
    A module-level detector per settings keeps the object signatures between calls.
    """
    settings = settings or DetectorSettings()
    detector = _DEFAULT.setdefault(settings, RgbdTemplateDetector(settings))
    result = detector.detect(rgb, depth_m, K, object_models, inst_counts)
    return sorted(result.detections, key=lambda d: -d.score)


def detect_scene_objects(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    K: np.ndarray,
    obj_ids: Iterable[int],
    object_model: Callable[[int], ObjectModel],
    settings: DetectorSettings | None = None,
) -> list[Detection]:
    """``detect_image`` with the scene's own objects as the candidates, as a BOP targets list names
    them: each distinct id of ``obj_ids`` (one per instance in the scene) once, expected as many
    times as it occurs; ``object_model(obj_id)`` gives its ``ObjectModel``."""
    ids = [int(i) for i in obj_ids]
    counts = {i: ids.count(i) for i in set(ids)}
    models = {i: object_model(i) for i in sorted(counts)}
    return detect_image(rgb, depth_m, K, models, counts, settings)
