"""COCO AP / AR for 2D detection and segmentation, and the paper's mAPD / mARD per visibility decile.

The evaluator is stock ``pycocotools`` (``COCOeval``); this module only decides which ground
truths count in each run and reads / writes BOP's COCO-style detection JSON.

Metrics (WALDO paper, Experiments / Metrics; COCO: Lin et al. 2014):

* ``ap`` / ``ar``: COCO AP (IoU 0.50:0.05:0.95, 101 recall points) and AR at ``max_dets``
  detections per image and object, area range "all", averaged over object ids (COCO
  categories) that have ground truth, over all ground truths.
* ``apd[d]`` / ``ard[d]``: the same computed within visibility decile ``d``, where a ground
  truth's decile is ``tasks.scoring.visibility_decile(visib_fract)``, the pose side's UAR rule
  (``min(floor(visib_fract * 10), 9)``, so 0.1 falls in the second decile and 1.0 in the last).
  Ground truths outside the decile are *ignored*, exactly as COCO ignores ground truths outside
  an area range: a detection matched to one of them is neither a true nor a false positive.
  ``None`` where a decile holds no ground truth.
* ``mapd`` / ``mard``: mean of ``apd`` / ``ard`` over the non-empty deciles.

Where an unmatched detection counts (it has no visibility of its own). At each IoU threshold a
detection that matches no ground truth is charged to the decile of the ground truth it overlaps
most (highest IoU, same image and object id, any IoU > 0): it is a false positive in that decile
and ignored in the others. A detection that overlaps no ground truth at all (a hallucination on
background) is a false positive in every decile. Why: a detection that overlaps an object but
misses the IoU threshold, or duplicates it, is almost always a bad localisation of *that*
object, so it should lower the score of that object's occlusion level, not of all ten; counting
it in every decile would also let a method's errors on easy, fully visible objects drag down
its heavy-occlusion deciles, the very bias the metric exists to remove. Pure hallucinations
cannot be attributed, so they cost precision everywhere, as they do in the overall AP. This
mirrors COCO's own rule for area ranges (an unmatched detection counts in the range its own
area falls in). The same rule applies when ``min_visib_fract`` drops low-visibility ground
truths from the overall ``ap`` / ``ar`` (BOP's detection evaluation ignores those under 0.1).

Further choices: ground truths with no visible pixel cannot be detected and are left out
(they would cap recall below 1 for any method); ground-truth boxes are ``bbox_visib`` and masks
``mask_visib`` by default (``bbox_source="obj"`` uses the amodal ``bbox_obj``). Stock
``COCOeval._prepare`` overwrites every ground truth's ``ignore`` flag with ``iscrowd``; the
subclass here re-sets it after ``_prepare`` instead of abusing ``iscrowd`` (crowd regions use
a different IoU and can match many detections, which would change the metric).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval
from tqdm import tqdm

from sim_scenes.types import InstanceGT
from tasks.errors import ResultsFormatError, TasksError
from tasks.scoring.recall import N_DECILES, visibility_decile

__all__ = [
    "Detection",
    "DetectionDataset",
    "check_detections_dataset",
    "dataset_fingerprint",
    "encode_mask_rle",
    "parse_detections",
    "read_detections",
    "write_detections",
    "score_detections",
    "score_detections_from_gt",
]

_log = logging.getLogger(__name__)

_IOU_TYPES = ("bbox", "segm")
_AREA_ALL = [0.0, 1e5**2]  # COCO's "all" area range
UNMATCHED_RULE = (
    "an unmatched detection is a false positive in the decile of the ground truth it overlaps most "
    "and ignored in the others; one that overlaps no ground truth is a false positive in every decile"
)


@dataclass(frozen=True)
class Detection:
    """One 2D detection of one object instance, as in BOP's COCO-style detection JSON.

    ``im_id`` is BOP's ``image_id`` within the scene; ``obj_id`` its ``category_id``.
    ``bbox_xywh``: [x, y, w, h] in pixels. ``segmentation``: COCO RLE ``{"size": [H, W],
    "counts": str}`` or None for a box-only detector. ``time_s``: detection time of the whole
    image in seconds, -1 when unknown (BOP's convention).
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    bbox_xywh: tuple[float, float, float, float]
    segmentation: dict[str, Any] | None = None
    time_s: float = -1.0

    def to_json(self) -> dict[str, Any]:
        """The BOP COCO-style JSON entry of this detection."""
        entry: dict[str, Any] = {
            "scene_id": self.scene_id,
            "image_id": self.im_id,
            "category_id": self.obj_id,
            "score": self.score,
            "bbox": [float(v) for v in self.bbox_xywh],
            "time": self.time_s,
        }
        if self.segmentation is not None:
            entry["segmentation"] = self.segmentation
        return entry


class DetectionDataset(Protocol):
    """What scoring needs from a dataset (``sim_scenes.bop.BopDataset`` provides it)."""

    def scene_ids(self) -> list[int]: ...

    def image_ids(self, scene_id: int) -> list[int]: ...

    def gt(self, scene_id: int, im_id: int) -> list[InstanceGT]: ...


def encode_mask_rle(mask: np.ndarray) -> dict[str, Any]:
    """COCO compressed RLE of an (H, W) bool mask, JSON-ready (``counts`` as str)."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be (H, W), got shape {mask.shape}")
    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(rle["size"][0]), int(rle["size"][1])], "counts": rle["counts"].decode("ascii")}


# ---------------------------------------------------------------------------------------------
# Reading and writing detections
# ---------------------------------------------------------------------------------------------


def _entry_error(source: str, index: int, entry: Any, problem: str) -> ResultsFormatError:
    where = f"{source}: entry {index}"
    if isinstance(entry, Mapping):
        where += f" (scene_id={entry.get('scene_id')!r}, image_id={entry.get('image_id')!r})"
    return ResultsFormatError(
        f"{where}: {problem}. Expected BOP COCO-style detections: a JSON list of "
        "{scene_id, image_id, category_id, score, bbox [x, y, w, h], segmentation (RLE), time}."
    )


def _as_int(value: Any, key: str, source: str, index: int, entry: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not float(value).is_integer():
        raise _entry_error(source, index, entry, f"'{key}' must be an integer, got {value!r}")
    if value < 0:
        raise _entry_error(source, index, entry, f"'{key}' must be >= 0, got {value!r}")
    return int(value)


def _as_float(value: Any, key: str, source: str, index: int, entry: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _entry_error(source, index, entry, f"'{key}' must be a finite number, got {value!r}")
    return float(value)


def _parse_rle(value: Any, source: str, index: int, entry: Any) -> dict[str, Any]:
    if not isinstance(value, Mapping) or "size" not in value or "counts" not in value:
        raise _entry_error(
            source, index, entry, "'segmentation' must be a COCO RLE {'size': [H, W], 'counts': ...} "
            "(polygons are not accepted; encode masks with tasks.scoring.detection.encode_mask_rle)"
        )
    size = value["size"]
    if (
        not isinstance(size, Sequence)
        or len(size) != 2
        or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in size)
    ):
        raise _entry_error(source, index, entry, f"RLE 'size' must be [H, W] positive integers, got {size!r}")
    height, width = int(size[0]), int(size[1])
    counts = value["counts"]
    try:
        if isinstance(counts, list):  # uncompressed RLE: run lengths
            if not all(isinstance(c, int) and c >= 0 for c in counts) or sum(counts) != height * width:
                raise ValueError("run lengths must be non-negative integers summing to H * W")
            rle = mask_utils.frPyObjects({"size": [height, width], "counts": counts}, height, width)
            counts_str = rle["counts"].decode("ascii")
        elif isinstance(counts, str):
            counts_str = counts
            area = int(mask_utils.area({"size": [height, width], "counts": counts_str.encode("ascii")}))
            if not 0 <= area <= height * width:
                raise ValueError(f"decodes to {area} pixels in a {height}x{width} image")
        else:
            raise ValueError(f"'counts' must be a string or a list of run lengths, got {type(counts).__name__}")
    except (ValueError, UnicodeEncodeError) as exc:
        raise _entry_error(source, index, entry, f"'segmentation' is not a valid RLE: {exc}") from exc
    return {"size": [height, width], "counts": counts_str}


def parse_detections(entries: Any, source: str = "<detections>") -> list[Detection]:
    """Validate BOP COCO-style detection entries (already loaded from JSON) into ``Detection``s.

    Raises ``ResultsFormatError`` naming ``source`` and the offending entry's index.
    """
    if not isinstance(entries, list):
        raise ResultsFormatError(
            f"{source}: expected a JSON list of detections, got {type(entries).__name__}; "
            "write one object per detection in a top-level list"
        )
    detections: list[Detection] = []
    for index, entry in enumerate(entries):
        if isinstance(entry, Detection):
            detections.append(entry)
            continue
        if not isinstance(entry, Mapping):
            raise _entry_error(source, index, entry, f"expected an object, got {type(entry).__name__}")
        missing = [k for k in ("scene_id", "image_id", "category_id", "score", "bbox") if k not in entry]
        if missing:
            raise _entry_error(source, index, entry, f"missing key(s) {missing}")
        scene_id = _as_int(entry["scene_id"], "scene_id", source, index, entry)
        im_id = _as_int(entry["image_id"], "image_id", source, index, entry)
        obj_id = _as_int(entry["category_id"], "category_id", source, index, entry)
        score = _as_float(entry["score"], "score", source, index, entry)
        bbox = entry["bbox"]
        if not isinstance(bbox, Sequence) or isinstance(bbox, str) or len(bbox) != 4:
            raise _entry_error(source, index, entry, f"'bbox' must be [x, y, w, h], got {bbox!r}")
        box = tuple(_as_float(v, "bbox", source, index, entry) for v in bbox)
        if box[2] < 0 or box[3] < 0:
            raise _entry_error(source, index, entry, f"'bbox' width and height must be >= 0, got {list(box)}")
        segmentation = entry.get("segmentation")
        rle = None if segmentation is None else _parse_rle(segmentation, source, index, entry)
        time_s = _as_float(entry.get("time", -1.0), "time", source, index, entry)
        detections.append(Detection(scene_id, im_id, obj_id, score, box, rle, time_s))  # type: ignore[arg-type]
    return detections


def read_detections(path: str | os.PathLike[str]) -> list[Detection]:
    """Read a BOP COCO-style detection JSON file; clear ``ResultsFormatError`` on bad content."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"detections file {path} does not exist; pass the JSON your detector wrote")
    try:
        entries = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ResultsFormatError(f"{path}: not valid JSON ({exc}); expected a list of detections") from exc
    return parse_detections(entries, source=str(path))


def dataset_fingerprint(dataset: Any) -> str:
    """sha256 (16 hex) of every scene's ground-truth and camera files: the identity of a dataset's
    images, so detections written for one dataset are refused on another."""
    h = hashlib.sha256()
    for scene_id in dataset.scene_ids():
        h.update(str(scene_id).encode())
        sdir = dataset.scene_dir(scene_id)
        for name in ("scene_gt.json", "scene_camera.json"):
            path = sdir / name
            h.update(path.read_bytes() if path.is_file() else b"")
    return h.hexdigest()[:16]


def check_detections_dataset(path: str | os.PathLike[str], dataset: Any, what: str = "--detections") -> None:
    """Refuse (``TasksError``) detections whose ``<path>.config.json`` (written by ``waldo-bench
    detect``) records another dataset's fingerprint; without that file, warn that it cannot be told."""
    path = Path(path)
    sidecar = Path(str(path) + ".config.json")
    if not sidecar.is_file():
        _log.warning("%s has no %s: cannot check that it belongs to %s", path, sidecar.name, dataset.root)
        return
    try:
        meta = json.loads(sidecar.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise TasksError(f"{sidecar}: not valid JSON ({exc}); rerun `waldo-bench detect` to rewrite it") from None
    expected = meta.get("dataset_fingerprint") if isinstance(meta, dict) else None
    if expected is not None and expected != dataset_fingerprint(dataset):
        raise TasksError(
            f"{what} {path} was written for the dataset {meta.get('dataset')!r}, not {str(dataset.root)!r} "
            "(their ground-truth files differ); run `waldo-bench detect` on this dataset or pass its own detections"
        )


def write_detections(path: str | os.PathLike[str], detections: Iterable[Detection]) -> None:
    """Write detections as BOP COCO-style JSON (a list of entries)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps([d.to_json() for d in detections]), encoding="utf-8")


# ---------------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------------


class _ScopedCOCOeval(COCOeval):
    """COCOeval in which only ground truths "in scope" count; the others are ignored.

    ``in_scope(gt_ann) -> bool`` decides per ground truth. Stock ``_prepare`` sets
    ``ignore = iscrowd``; we re-set it afterwards. After stock matching, unmatched detections
    whose best-overlapping ground truth is out of scope are ignored (module docstring).
    """

    def __init__(self, coco_gt: COCO, coco_dt: COCO, iou_type: str, in_scope: Any, iou_cache: dict) -> None:
        with contextlib.redirect_stdout(io.StringIO()):
            super().__init__(coco_gt, coco_dt, iou_type)
        self._in_scope = in_scope
        self._iou_cache = iou_cache

    def _prepare(self) -> None:
        super()._prepare()
        for gts in self._gts.values():
            for gt in gts:
                gt["ignore"] = int(bool(gt.get("iscrowd", 0)) or not self._in_scope(gt))

    def computeIoU(self, imgId: int, catId: int) -> Any:  # noqa: N802 (pycocotools' name)
        # IoUs do not depend on the scope: compute once per (image, object), reuse across deciles.
        key = (imgId, catId)
        if key not in self._iou_cache:
            self._iou_cache[key] = super().computeIoU(imgId, catId)
        return self._iou_cache[key]

    def evaluate(self) -> None:
        with contextlib.redirect_stdout(io.StringIO()):
            super().evaluate()
        for entry in self.evalImgs:
            if entry is None or not entry["dtIds"]:
                continue
            ious = self.ious[entry["image_id"], entry["category_id"]]
            if len(ious) == 0:  # no ground truth here: every detection stays a false positive
                continue
            gts = self._gts[entry["image_id"], entry["category_id"]]
            # ious rows: detections by descending score (the order of entry["dtIds"]); columns: gts.
            ious = np.asarray(ious)[: len(entry["dtIds"])]
            best = np.argmax(ious, axis=1)
            overlaps = ious[np.arange(len(best)), best] > 0.0
            best_ignored = np.array([bool(gts[g]["ignore"]) for g in best]) & overlaps
            unmatched = entry["dtMatches"] == 0  # (T, D)
            entry["dtIgnore"] = np.logical_or(entry["dtIgnore"], unmatched & best_ignored[None, :])

    def accumulate(self, p: Any = None) -> None:
        with contextlib.redirect_stdout(io.StringIO()):
            super().accumulate(p)


def _mean_valid(values: np.ndarray) -> float | None:
    valid = values[values > -1]
    return float(np.mean(valid)) if valid.size else None


def _run_eval(
    coco_gt: COCO, coco_dt: COCO, iou_type: str, in_scope: Any, max_dets: int, iou_cache: dict
) -> tuple[float | None, float | None]:
    evaluator = _ScopedCOCOeval(coco_gt, coco_dt, iou_type, in_scope, iou_cache)
    evaluator.params.maxDets = [max_dets]
    evaluator.params.areaRng = [list(_AREA_ALL)]
    evaluator.params.areaRngLbl = ["all"]
    evaluator.evaluate()
    evaluator.accumulate()
    # precision: (T, R, K, A=1, M=1); recall: (T, K, A=1, M=1); -1 where a category has no gt.
    return _mean_valid(evaluator.eval["precision"]), _mean_valid(evaluator.eval["recall"])


def _silent_coco(dataset: dict[str, Any]) -> COCO:
    coco = COCO()
    coco.dataset = dataset
    with contextlib.redirect_stdout(io.StringIO()):
        coco.createIndex()
    return coco


def _gt_box(gt: InstanceGT, bbox_source: str) -> list[float]:
    box = gt.bbox_visib if bbox_source == "visib" else gt.bbox_obj
    return [float(v) for v in box]


def score_detections_from_gt(
    gt_by_image: Mapping[tuple[int, int], Sequence[InstanceGT]],
    detections: str | os.PathLike[str] | Sequence[Detection] | Sequence[Mapping[str, Any]],
    *,
    obj_ids: Iterable[int] | None = None,
    iou_types: Sequence[str] = _IOU_TYPES,
    min_visib_fract: float = 0.0,
    bbox_source: str = "visib",
    max_dets: int = 100,
    progress: bool = True,
) -> dict[str, Any]:
    """COCO AP / AR and mAPD / mARD of ``detections`` against in-memory ground truth.

    gt_by_image: ``{(scene_id, im_id): [InstanceGT, ...]}``; every image listed is evaluated
    (an image without ground truth still counts its detections as false positives).
    detections: a JSON path, ``Detection``s, or BOP COCO-style dicts.
    obj_ids: the valid object ids (COCO categories); default: those present in the ground truth.
    min_visib_fract: ground truths below it are ignored in the overall ``ap`` / ``ar`` (0 keeps all;
    BOP uses 0.1); the deciles always use their own range.

    Returns ``{"primary", "ap", "ar", "mapd", "mard", "apd", "ard", "gt_count_per_decile",
    "bbox": {...}, "segm": {...} | None, "num_images", "num_gt", "num_detections", "settings"}``.
    Each of ``bbox`` / ``segm`` holds ``ap, ar, mapd, mard, apd (10), ard (10)`` with None for
    empty deciles; the top-level metric keys repeat the ``primary`` type (segm when the
    detections carry masks, else bbox). ``segm`` is None for box-only detections.
    """
    unknown = [t for t in iou_types if t not in _IOU_TYPES]
    if unknown or not iou_types:
        raise ValueError(f"iou_types must be a non-empty subset of {_IOU_TYPES}, got {list(iou_types)}")
    if bbox_source not in ("visib", "obj"):
        raise ValueError(f"bbox_source must be 'visib' (bbox_visib) or 'obj' (amodal bbox_obj), got {bbox_source!r}")
    if not 0.0 <= min_visib_fract <= 1.0:
        raise ValueError(f"min_visib_fract must be in [0, 1], got {min_visib_fract}")
    if max_dets < 1:
        raise ValueError(f"max_dets must be >= 1, got {max_dets}")

    if isinstance(detections, (str, os.PathLike)):
        source = str(detections)
        dets = read_detections(detections)
    else:
        source = "<in-memory detections>"
        dets = parse_detections(list(detections), source=source)

    # --- ground truth as a COCO dataset ------------------------------------------------------
    image_keys = sorted(gt_by_image)
    coco_image_id = {key: i + 1 for i, key in enumerate(image_keys)}
    image_size: dict[tuple[int, int], tuple[int, int]] = {}
    gt_anns: list[dict[str, Any]] = []
    decile_counts = [0] * N_DECILES
    seen_obj_ids: set[int] = set()
    for key in tqdm(image_keys, desc="detection gt", unit="img", disable=not progress, leave=False):
        for gt in gt_by_image[key]:
            seen_obj_ids.add(int(gt.obj_id))
            if gt.px_count_visib <= 0 or not np.any(gt.mask_visib):
                continue  # nothing visible: undetectable by definition
            image_size[key] = (int(gt.mask_visib.shape[0]), int(gt.mask_visib.shape[1]))
            decile = visibility_decile(gt.visib_fract)  # the pose side's UAR rule: both metrics bin alike
            decile_counts[decile] += 1
            rle = encode_mask_rle(gt.mask_visib)
            box = _gt_box(gt, bbox_source)
            gt_anns.append(
                {
                    "id": len(gt_anns) + 1,
                    "image_id": coco_image_id[key],
                    "category_id": int(gt.obj_id),
                    "bbox": box,
                    "segmentation": rle,
                    "area": float(mask_utils.area(rle)),
                    "iscrowd": 0,
                    "visib_fract": float(gt.visib_fract),
                    "visib_decile": decile,
                }
            )
    categories = sorted(set(obj_ids) if obj_ids is not None else seen_obj_ids)
    category_set = set(categories)

    # --- detections as a COCO result set -----------------------------------------------------
    with_masks = [d.segmentation is not None for d in dets]
    has_segm = bool(dets) and all(with_masks)
    if any(with_masks) and not has_segm:
        first = with_masks.index(False) if any(with_masks) else 0
        raise ResultsFormatError(
            f"{source}: entry {first} has no 'segmentation' while others do; give every detection "
            "an RLE mask, or none (box-only detections are scored for bbox only)"
        )
    dt_anns: list[dict[str, Any]] = []
    for index, det in enumerate(dets):
        key = (det.scene_id, det.im_id)
        if key not in coco_image_id:
            raise ResultsFormatError(
                f"{source}: entry {index} refers to scene_id={det.scene_id}, image_id={det.im_id}, "
                "which is not an image of the dataset; check the ids or score against the right dataset"
            )
        if det.obj_id not in category_set:
            raise ResultsFormatError(
                f"{source}: entry {index} has category_id={det.obj_id}, not an object id of the dataset "
                f"(known: {categories}); category_id must be the BOP obj_id"
            )
        ann: dict[str, Any] = {
            "id": index + 1,
            "image_id": coco_image_id[key],
            "category_id": det.obj_id,
            "score": det.score,
            "bbox": list(det.bbox_xywh),
            "iscrowd": 0,
        }
        if det.segmentation is not None:
            size = (int(det.segmentation["size"][0]), int(det.segmentation["size"][1]))
            if key in image_size and size != image_size[key]:
                raise ResultsFormatError(
                    f"{source}: entry {index}: RLE size {list(size)} differs from the image size "
                    f"{list(image_size[key])} (H, W) of scene {det.scene_id} image {det.im_id}"
                )
            image_size.setdefault(key, size)  # an image without ground truth takes its size from here
            ann["segmentation"] = det.segmentation
            ann["area"] = float(mask_utils.area(det.segmentation))
        else:
            ann["area"] = float(det.bbox_xywh[2] * det.bbox_xywh[3])
        dt_anns.append(ann)

    # pycocotools reads every image's height / width when it converts masks to RLE.
    coco_images = [
        {"id": coco_image_id[k], "scene_id": k[0], "im_id": k[1], "height": image_size.get(k, (0, 0))[0],
         "width": image_size.get(k, (0, 0))[1]}
        for k in image_keys
    ]
    coco_cats = [{"id": c, "name": str(c)} for c in categories]
    coco_gt = _silent_coco({"images": coco_images, "categories": coco_cats, "annotations": gt_anns})
    coco_dt = _silent_coco({"images": coco_images, "categories": coco_cats, "annotations": dt_anns})

    # --- one COCO run overall and one per non-empty decile, per IoU type ---------------------
    results: dict[str, Any] = {"bbox": None, "segm": None}
    types_to_run = [t for t in iou_types if t == "bbox" or has_segm]
    if "segm" in iou_types and not has_segm and dets:
        _log.info("%s: detections carry no masks; segm metrics are not computed", source)
    runs = len(types_to_run) * (1 + sum(c > 0 for c in decile_counts))
    bar = tqdm(total=runs, desc="COCO eval", unit="run", disable=not progress, leave=False)
    for iou_type in types_to_run:
        iou_cache: dict = {}  # box and mask IoUs differ: one cache per IoU type
        if gt_anns:
            ap, ar = _run_eval(
                coco_gt, coco_dt, iou_type, lambda g: g["visib_fract"] >= min_visib_fract, max_dets, iou_cache
            )
        else:
            ap, ar = None, None
        bar.update(1)
        apd: list[float | None] = [None] * N_DECILES
        ard: list[float | None] = [None] * N_DECILES
        for decile in range(N_DECILES):
            if decile_counts[decile] == 0:
                continue
            apd[decile], ard[decile] = _run_eval(
                coco_gt, coco_dt, iou_type, lambda g, d=decile: g["visib_decile"] == d, max_dets, iou_cache
            )
            bar.update(1)
        results[iou_type] = {
            "ap": ap,
            "ar": ar,
            "mapd": _mean_valid(np.array([v for v in apd if v is not None], dtype=float)),
            "mard": _mean_valid(np.array([v for v in ard if v is not None], dtype=float)),
            "apd": apd,
            "ard": ard,
        }
    bar.close()

    primary = "segm" if results["segm"] is not None else "bbox"
    chosen = results[primary] or {}
    return {
        "primary": primary,
        **{k: chosen.get(k) for k in ("ap", "ar", "mapd", "mard")},
        "apd": chosen.get("apd", [None] * N_DECILES),
        "ard": chosen.get("ard", [None] * N_DECILES),
        "gt_count_per_decile": decile_counts,
        "bbox": results["bbox"],
        "segm": results["segm"],
        "num_images": len(image_keys),
        "num_gt": len(gt_anns),
        "num_detections": len(dt_anns),
        "settings": {
            "min_visib_fract": min_visib_fract,
            "bbox_source": bbox_source,
            "max_dets": max_dets,
            "iou_thresholds": "0.50:0.05:0.95",
            "unmatched_detections": UNMATCHED_RULE,
        },
    }


def score_detections(
    dataset: DetectionDataset,
    detections: str | os.PathLike[str] | Sequence[Detection] | Sequence[Mapping[str, Any]],
    *,
    iou_types: Sequence[str] = _IOU_TYPES,
    min_visib_fract: float = 0.0,
    bbox_source: str = "visib",
    max_dets: int = 100,
    progress: bool = True,
) -> dict[str, Any]:
    """COCO AP / AR and mAPD / mARD of ``detections`` on every image of a BOP ``dataset``.

    dataset: ``sim_scenes.bop.BopDataset`` (or anything with ``scene_ids()``, ``image_ids()``,
    ``gt()`` returning ``InstanceGT`` with ``mask_visib``); its ``models_info`` keys, when present,
    are the valid object ids. See ``score_detections_from_gt`` for the returned dict.
    """
    gt_by_image: dict[tuple[int, int], list[InstanceGT]] = {}
    for scene_id in dataset.scene_ids():
        for im_id in dataset.image_ids(scene_id):
            gt_by_image[(int(scene_id), int(im_id))] = list(dataset.gt(scene_id, im_id))
    models_info = getattr(dataset, "models_info", None)
    obj_ids = sorted(int(k) for k in models_info) if models_info else None
    return score_detections_from_gt(
        gt_by_image,
        detections,
        obj_ids=obj_ids,
        iou_types=iou_types,
        min_visib_fract=min_visib_fract,
        bbox_source=bbox_source,
        max_dets=max_dets,
        progress=progress,
    )
