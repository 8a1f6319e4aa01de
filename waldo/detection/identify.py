"""Identify and score a class-agnostic proposal against an object's rendered templates, no training.

Each object gets an ``ObjectSignature`` from its 42 templates (``waldo.templates``):

* colour: a hue-saturation histogram per view (18 hue x 3 saturation bins for coloured pixels,
  4 value bins for grey / dark ones; lighting changes value far more than hue) and their mean
  (the object's colour inventory, hue-smoothed by one bin);
* size: the sorted extents (5-95 % ranges along the principal axes) of the model cloud, and the
  median / largest projected area per view in mm^2 (each pixel counts (z / f)^2);
* shape: per view, the mean FPFH descriptor (``waldo.descriptors``) of the view's surface points,
  in millimetres (``fpfh_radii_mm`` on a ``fpfh_voxel_mm`` grid): depth gives metric scale, so
  one descriptor of the image serves every candidate object.

A proposal (mask on the image) is described once: colour histogram, 3D extents, area, and the
mean FPFH of its pixels, taken from one FPFH computation over the image's whole foreground
(``image_shape``; a neighbourhood reaches into another object only where the two touch in 3D). The score in
[0, 1] (``ProposalScore``) multiplies a match term and plausibility terms:

* match = (w_view * best per-view histogram intersection + w_inventory * share of the proposal's
  pixels whose colour the object has + w_shape * FPFH similarity) / (sum of weights);
* size: a proposal larger than the object (extents beyond ``1 + size_slack`` of the object's,
  area beyond ``1 + size_slack`` of its largest view) is penalised smoothly;
* completeness: ``0.6 + 0.4 * min(1, area / median view area)`` prefers the whole visible object to
  one of its parts.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from waldo.descriptors import fpfh_descriptors
from waldo.geometry import backproject_pixels, depth_normals
from waldo.types import ObjectModel

__all__ = [
    "IdentifySettings",
    "ObjectSignature",
    "RegionFeatures",
    "ImageShape",
    "image_shape",
    "ProposalScore",
    "colour_histogram",
    "object_signature",
    "region_features",
    "score_region",
]

HUE_BINS, SAT_BINS, GREY_BINS = 18, 3, 4
N_COLOUR_BINS = HUE_BINS * SAT_BINS + GREY_BINS


@dataclass(frozen=True)
class IdentifySettings:
    """Weights and tolerances of the proposal score (lengths relative to the object unless in mm)."""

    fpfh_radii_mm: tuple[float, ...] = (12.0, 30.0)
    fpfh_voxel_mm: float = 5.0
    fpfh_sigma: float = 0.35  # FPFH distance at which the shape similarity is exp(-1)
    w_view: float = 1.0
    w_inventory: float = 1.0
    w_shape: float = 1.0
    size_slack: float = 0.15
    size_softness: float = 0.2
    inventory_floor: float = 0.01  # an object colour bin "exists" above this share
    max_points: int = 800
    shape_step_px: int = 2  # pixel grid of the image-side FPFH samples
    min_saturation: int = 50
    min_value: int = 40
    seed: int = 0


@dataclass(frozen=True)
class ObjectSignature:
    obj_id: int
    diameter_mm: float
    view_hists: np.ndarray  # (V, B) float32, each sums to 1
    inventory: np.ndarray  # (B,) float32, hue-smoothed mean of the views
    extents_mm: np.ndarray  # (3,) sorted descending
    median_area_mm2: float
    max_area_mm2: float
    view_fpfh: np.ndarray  # (V, D) float32 mean descriptor per view


@dataclass(frozen=True)
class RegionFeatures:
    """What the score needs of one proposal, independent of the object."""

    hist: np.ndarray  # (B,)
    extents_mm: np.ndarray  # (3,) sorted descending
    area_mm2: float
    n_pixels: int
    fpfh: np.ndarray | None  # mean FPFH of the region (None: too few depth samples)


@dataclass(frozen=True)
class ImageShape:
    """FPFH (mm units) of an image's foreground: ``rows``/``cols`` of the sampled pixels and their
    descriptors (N, D)."""

    rows: np.ndarray
    cols: np.ndarray
    descriptors: np.ndarray

    def mean_descriptor(self, mask: np.ndarray) -> np.ndarray | None:
        """Mean descriptor of the sampled pixels inside ``mask`` (None when fewer than 5)."""
        inside = mask[self.rows, self.cols]
        if inside.sum() < 5:
            return None
        return self.descriptors[inside].mean(axis=0)


@dataclass(frozen=True)
class ProposalScore:
    score: float
    colour_view: float
    colour_inventory: float
    shape: float
    size: float
    completeness: float


def colour_histogram(rgb_pixels: np.ndarray, settings: IdentifySettings | None = None) -> np.ndarray:
    """(B,) float32 normalised hue-saturation / grey histogram of (N, 3) uint8 RGB pixels."""
    settings = settings or IdentifySettings()
    px = np.asarray(rgb_pixels, dtype=np.uint8).reshape(-1, 1, 3)
    hist = np.zeros(N_COLOUR_BINS, dtype=np.float64)
    if len(px) == 0:
        return hist.astype(np.float32)
    hsv = cv2.cvtColor(px, cv2.COLOR_RGB2HSV).reshape(-1, 3).astype(np.int64)
    h, s, v = hsv[:, 0], hsv[:, 1], hsv[:, 2]
    coloured = (s >= settings.min_saturation) & (v >= settings.min_value)
    hb = np.minimum(h * HUE_BINS // 180, HUE_BINS - 1)
    sb = np.minimum((s - settings.min_saturation) * SAT_BINS // max(1, 256 - settings.min_saturation), SAT_BINS - 1)
    idx = np.where(coloured, hb * SAT_BINS + sb, HUE_BINS * SAT_BINS + np.minimum(v * GREY_BINS // 256, GREY_BINS - 1))
    hist += np.bincount(idx, minlength=N_COLOUR_BINS)
    return (hist / hist.sum()).astype(np.float32)


def _hue_smooth(hist: np.ndarray) -> np.ndarray:
    coloured = hist[: HUE_BINS * SAT_BINS].reshape(HUE_BINS, SAT_BINS)
    smooth = 0.5 * coloured + 0.25 * np.roll(coloured, 1, axis=0) + 0.25 * np.roll(coloured, -1, axis=0)
    return np.concatenate([smooth.ravel(), hist[HUE_BINS * SAT_BINS :]])


def _sorted_extents(points: np.ndarray) -> np.ndarray:
    if len(points) < 4:
        return np.zeros(3)
    centred = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    proj = centred @ vt.T
    lo, hi = np.percentile(proj, [5, 95], axis=0)
    return np.sort(hi - lo)[::-1]


def _fpfh_mm(points_mm: np.ndarray, normals: np.ndarray, settings: IdentifySettings) -> np.ndarray:
    if len(points_mm) < 10:
        return np.zeros((len(points_mm), 33 * len(settings.fpfh_radii_mm)), dtype=np.float32)
    return fpfh_descriptors(points_mm, normals, settings.fpfh_radii_mm, voxel=settings.fpfh_voxel_mm)


def object_signature(model: ObjectModel, settings: IdentifySettings | None = None) -> ObjectSignature:
    """The colour, size and shape signature of ``model`` from its templates (module docstring)."""
    from waldo.errors import ModelError

    settings = settings or IdentifySettings()
    if not model.templates:
        raise ModelError(
            f"object {model.obj_id}: the model has no templates; prepare it with waldo.templates.prepare_object_model "
            "(templates are needed to identify detections)"
        )
    rng = np.random.default_rng(settings.seed)
    hists, areas, fpfhs = [], [], []
    for view in model.templates:
        valid = view.mask & np.isfinite(view.depth_m) & (view.depth_m > 0)
        rows, cols = np.nonzero(valid)
        if len(rows) == 0:
            continue
        hists.append(colour_histogram(view.rgb[rows, cols], settings))
        z_mm = view.depth_m[rows, cols].astype(np.float64) * 1000.0
        areas.append(float(np.sum((z_mm / view.K[0, 0]) * (z_mm / view.K[1, 1]))))
        if len(rows) > settings.max_points:
            pick = rng.choice(len(rows), settings.max_points, replace=False)
            rows, cols = rows[pick], cols[pick]
        pts = backproject_pixels(view.depth_m, view.K, rows, cols)
        nrm = depth_normals(view.depth_m, view.K, valid)[rows, cols].astype(np.float64)
        fpfhs.append(_fpfh_mm(pts, nrm, settings).mean(axis=0))
    if not hists:
        raise ModelError(f"object {model.obj_id}: every template is empty; check the mesh units (mm) and the renderer")
    view_hists = np.stack(hists)
    return ObjectSignature(
        obj_id=int(model.obj_id),
        diameter_mm=float(model.diameter_mm),
        view_hists=view_hists,
        inventory=_hue_smooth(view_hists.mean(axis=0)).astype(np.float32),
        extents_mm=_sorted_extents(np.asarray(model.points_mm, dtype=np.float64)),
        median_area_mm2=float(np.median(areas)),
        max_area_mm2=float(np.max(areas)),
        view_fpfh=np.stack(fpfhs).astype(np.float32),
    )


def image_shape(
    points_map_mm: np.ndarray, normals_map: np.ndarray, foreground: np.ndarray, settings: IdentifySettings | None = None
) -> ImageShape:
    """FPFH (mm) of the foreground pixels on a ``shape_step_px`` grid, in one Open3D call."""
    settings = settings or IdentifySettings()
    step = max(1, settings.shape_step_px)
    grid = np.zeros(foreground.shape, dtype=bool)
    grid[::step, ::step] = True
    rows, cols = np.nonzero(foreground & grid & np.isfinite(points_map_mm).all(axis=-1))
    pts = points_map_mm[rows, cols].astype(np.float64)
    nrm = normals_map[rows, cols].astype(np.float64)
    return ImageShape(rows, cols, _fpfh_mm(pts, nrm, settings))


def region_features(
    mask: np.ndarray, rgb: np.ndarray, points_map_mm: np.ndarray, shape: ImageShape, K: np.ndarray,
    settings: IdentifySettings | None = None,
) -> RegionFeatures:
    """Object-independent features of the proposal ``mask`` (H, W bool) on one image; ``points_map_mm``
    NaN where depth is invalid, ``shape`` the image's ``image_shape``."""
    settings = settings or IdentifySettings()
    inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    colour_px = rgb[inner] if inner.sum() >= 20 else rgb[mask]
    rows, cols = np.nonzero(mask)
    finite = np.isfinite(points_map_mm[rows, cols, 2])
    rows, cols = rows[finite], cols[finite]
    z = points_map_mm[rows, cols, 2].astype(np.float64)
    area = float(np.sum((z / K[0, 0]) * (z / K[1, 1])))
    if len(rows) > settings.max_points:
        pick = np.random.default_rng(settings.seed).choice(len(rows), settings.max_points, replace=False)
        rows, cols = rows[pick], cols[pick]
    pts = points_map_mm[rows, cols].astype(np.float64)
    return RegionFeatures(
        hist=colour_histogram(colour_px, settings), extents_mm=_sorted_extents(pts), area_mm2=area,
        n_pixels=int(mask.sum()), fpfh=shape.mean_descriptor(mask),
    )



def score_region(region: RegionFeatures, sig: ObjectSignature, settings: IdentifySettings | None = None) -> ProposalScore:
    """How well ``region`` is explained as (part of) the object of ``sig`` (module docstring)."""
    settings = settings or IdentifySettings()
    colour_view = float(np.minimum(region.hist[None], sig.view_hists).sum(axis=1).max())
    present = np.minimum(1.0, sig.inventory / settings.inventory_floor)
    colour_inventory = float(np.sum(region.hist * present))
    extent_over = np.maximum(0.0, region.extents_mm[:2] / np.maximum(sig.extents_mm[:2], 1e-6) - 1 - settings.size_slack)
    area_over = max(0.0, region.area_mm2 / max(sig.max_area_mm2, 1e-6) - 1 - settings.size_slack)
    over = float(extent_over.sum() + area_over)
    size = float(np.exp(-((over / settings.size_softness) ** 2)))
    completeness = 0.6 + 0.4 * min(1.0, region.area_mm2 / max(sig.median_area_mm2, 1e-6))
    w = settings.w_view + settings.w_inventory + settings.w_shape
    shape = 0.0
    if region.fpfh is not None:
        d = float(np.min(np.linalg.norm(sig.view_fpfh - region.fpfh[None], axis=1)))
        shape = float(np.exp(-((d / settings.fpfh_sigma) ** 2)))
    match = (settings.w_view * colour_view + settings.w_inventory * colour_inventory + settings.w_shape * shape) / w
    return ProposalScore(
        score=float(match * size * completeness), colour_view=colour_view, colour_inventory=colour_inventory,
        shape=shape, size=size, completeness=completeness,
    )
