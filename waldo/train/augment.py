"""Training augmentations: standard photometric/geometric ones and the paper's occlusion-focused ones.

WALDO (Sec. 3.3 "Occlusion-focused Augmentation") adds three families on top of the usual
photometric (colour jitter, noise, blur) and geometric (scale, rotation, perspective) ones:

* depth: blur, Gaussian noise, pixel-wise dropout and elliptical dropout (FoundationPose style);
* mask: dilation, replacement by the bounding box, a straight-line split keeping one side, and
  dropped internal regions (``waldo.mask_noise``, whose ``corrupt_mask`` also serves evaluation:
  ``estimate --masks noisy``);
* view: from each opposing template pair keep one or both views, so the model point cloud is
  itself partial (``view_keep_mask``).

Every augmentation is a switch with its probability in ``AugmentConfig`` and draws all its
randomness from a passed ``numpy.random.Generator``: the same generator state gives the same
output. All functions are pure numpy / OpenCV and never modify their inputs.

Geometric augmentation is done as a *virtual camera*: a small rotation of the camera about its
centre (in-plane rotation and perspective tilt) plus a focal-length change (scale). The RGB,
mask and depth are warped by the induced homography and the depth values and ground-truth pose
are updated exactly, so the RGB crop, the back-projected points and the labels stay consistent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import cv2
import numpy as np

from waldo.errors import ConfigError, ModelError, ObservationError
from waldo.mask_noise import (
    check_mask,
    mask_dilate,
    mask_drop_regions,
    mask_line_split,
    mask_to_bbox,
    random_ellipses,
)
from waldo.types import ObjectModel, Observation

__all__ = [
    "AugmentConfig",
    "AugmentedSample",
    "augment_observation",
    "color_jitter",
    "rgb_noise",
    "rgb_blur",
    "virtual_camera_warp",
    "depth_blur",
    "depth_noise",
    "depth_pixel_dropout",
    "depth_ellipse_dropout",
    "opposing_view_pairs",
    "template_view_dirs",
    "view_keep_mask",
    "select_views",
    "augment_model_views",
]


@dataclass(frozen=True)
class AugmentConfig:
    """Switches (``p_*``: probability per sample, 0 = off) and strengths of every augmentation.

    Units are in the names: ``*_px`` pixels, ``*_m`` metres, ``*_deg`` degrees, ``*_frac`` a
    fraction of the mask's bounding-box size (or of the pixel count for dropout).
    ``p_view_single`` is the probability, per opposing template pair, of keeping only one of
    its two views (the paper's "1-2 views are randomly sampled from each pair").
    """

    # photometric (RGB)
    p_color_jitter: float = 0.8
    brightness: float = 0.3  # multiplicative gain in [1 - b, 1 + b]
    contrast: float = 0.3
    saturation: float = 0.3
    hue_deg: float = 8.0
    p_rgb_noise: float = 0.3
    rgb_noise_sigma: float = 6.0  # uint8 levels
    p_rgb_blur: float = 0.2
    rgb_blur_max_sigma_px: float = 1.5
    # geometric (virtual camera)
    p_geometric: float = 0.5
    scale_min: float = 0.85
    scale_max: float = 1.15
    rotation_max_deg: float = 20.0  # in-plane rotation about the optical axis
    perspective_max_deg: float = 6.0  # camera tilt about its x / y axes
    # depth (occlusion-focused)
    p_depth_blur: float = 0.0
    depth_blur_max_sigma_px: float = 1.5
    p_depth_noise: float = 0.0
    depth_noise_sigma_m: float = 0.002
    p_depth_pixel_dropout: float = 0.0
    depth_pixel_dropout_max_frac: float = 0.3
    p_depth_ellipse_dropout: float = 0.0
    depth_ellipse_max_count: int = 5
    depth_ellipse_max_radius_frac: float = 0.3
    # mask (occlusion-focused)
    p_mask_dilate: float = 0.0
    mask_dilate_max_px: int = 6
    p_mask_bbox: float = 0.0
    p_mask_split: float = 0.0
    mask_split_min_keep_frac: float = 0.3
    p_mask_drop_regions: float = 0.0
    mask_drop_max_count: int = 3
    mask_drop_max_radius_frac: float = 0.25
    # view (occlusion-focused)
    p_view_single: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name.startswith("p_") and not 0.0 <= float(value) <= 1.0:
                raise ConfigError(f"AugmentConfig.{f.name}={value} is not a probability; pass a value in [0, 1]")
            if not f.name.startswith("p_") and float(value) < 0:
                raise ConfigError(f"AugmentConfig.{f.name}={value} is negative; pass a value >= 0")
        if not 0 < self.scale_min <= self.scale_max:
            raise ConfigError(
                f"AugmentConfig scale range ({self.scale_min}, {self.scale_max}) is invalid; need 0 < scale_min <= scale_max"
            )
        if not 0.0 < self.mask_split_min_keep_frac <= 1.0:
            raise ConfigError(
                f"AugmentConfig.mask_split_min_keep_frac={self.mask_split_min_keep_frac}; pass a value in (0, 1]"
            )

    @classmethod
    def preset(cls, name: str) -> AugmentConfig:
        """``"waldo"``: standard + occlusion-focused augmentations; ``"sam6d"``: standard only; ``"none"``."""
        if name == "sam6d":
            return cls()
        if name == "waldo":
            return cls(
                p_depth_blur=0.3,
                p_depth_noise=0.5,
                p_depth_pixel_dropout=0.3,
                p_depth_ellipse_dropout=0.4,
                p_mask_dilate=0.2,
                p_mask_bbox=0.1,
                p_mask_split=0.2,
                p_mask_drop_regions=0.2,
                p_view_single=0.5,
            )
        if name == "none":
            return cls(p_color_jitter=0.0, p_rgb_noise=0.0, p_rgb_blur=0.0, p_geometric=0.0)
        raise ConfigError(f"unknown augmentation preset {name!r}; choose 'waldo', 'sam6d' or 'none'")

    @property
    def occlusion_focused(self) -> bool:
        """True when any depth, mask or view augmentation is switched on."""
        return any(
            getattr(self, f.name) > 0
            for f in fields(self)
            if f.name.startswith(("p_depth", "p_mask", "p_view"))
        )


@dataclass(frozen=True)
class AugmentedSample:
    """An augmented observation with its (possibly changed) ground-truth pose and what was applied."""

    observation: Observation
    R_cam_obj: np.ndarray  # (3, 3) float64
    t_cam_obj_mm: np.ndarray  # (3,) float64
    applied: tuple[str, ...]


# ----------------------------------------------------------------------------- input checks


def _check_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ObservationError(f"rgb must be (H, W, 3) uint8, got shape {rgb.shape} dtype {rgb.dtype}")
    return rgb


def _check_depth(depth_m: np.ndarray) -> np.ndarray:
    depth = np.asarray(depth_m)
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        raise ObservationError(
            f"depth_m must be (H, W) float metres, got shape {depth.shape} dtype {depth.dtype}"
        )
    return depth


# ----------------------------------------------------------------------------- photometric


def color_jitter(
    rgb: np.ndarray, rng: np.random.Generator, brightness: float, contrast: float, saturation: float, hue_deg: float
) -> np.ndarray:
    """Random brightness, contrast, saturation and hue of an (H, W, 3) uint8 image (same shape out)."""
    img = _check_rgb(rgb).astype(np.float32)
    gain = rng.uniform(1 - brightness, 1 + brightness)
    c = rng.uniform(1 - contrast, 1 + contrast)
    s = rng.uniform(1 - saturation, 1 + saturation)
    h = rng.uniform(-hue_deg, hue_deg)
    img = img * gain
    mean = img.mean()
    img = (img - mean) * c + mean
    grey = img @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    img = grey[..., None] + (img - grey[..., None]) * s
    img = np.clip(img, 0, 255).astype(np.uint8)
    if h != 0.0:
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)  # OpenCV hue is in [0, 180): 2 degrees per unit
        hsv[..., 0] = ((hsv[..., 0].astype(np.int32) + int(round(h / 2.0))) % 180).astype(np.uint8)
        img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return img


def rgb_noise(rgb: np.ndarray, rng: np.random.Generator, sigma: float) -> np.ndarray:
    """Additive Gaussian noise (std ``sigma`` uint8 levels, itself drawn in [0, sigma])."""
    img = _check_rgb(rgb).astype(np.float32)
    std = rng.uniform(0.0, sigma)
    return np.clip(img + rng.normal(0.0, std, size=img.shape), 0, 255).astype(np.uint8)


def rgb_blur(rgb: np.ndarray, rng: np.random.Generator, max_sigma_px: float) -> np.ndarray:
    """Gaussian blur with sigma drawn in [0.3, max_sigma_px] pixels."""
    img = _check_rgb(rgb)
    sigma = rng.uniform(0.3, max(0.3, max_sigma_px))
    return cv2.GaussianBlur(img, (0, 0), sigmaX=sigma)


# ----------------------------------------------------------------------------- geometric


def _rotation_xyz(rx: float, ry: float, rz: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def virtual_camera_warp(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    R_cam_obj: np.ndarray,
    t_cam_obj_mm: np.ndarray,
    R_aug: np.ndarray,
    scale: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Re-image the frame by a camera rotated by ``R_aug`` (about its centre) with focal lengths x ``scale``.

    The principal point stays; pixels map by the homography H = K' R_aug K^-1. Depth is
    recomputed as the new camera's z of the same 3D point, so back-projecting the warped depth
    with K' gives exactly the rotated point cloud, and the pose becomes (R_aug R, R_aug t).
    Returns (rgb, depth_m, mask, K', R_cam_obj', t_cam_obj_mm'); pixels with no source are 0.
    """
    rgb = _check_rgb(rgb)
    depth = _check_depth(depth_m).astype(np.float32)
    mask = check_mask(mask)
    K = np.asarray(K, dtype=np.float64)
    h, w = depth.shape
    K_new = K.copy()
    K_new[0, 0] *= scale
    K_new[1, 1] *= scale
    H = K_new @ R_aug @ np.linalg.inv(K)
    # Pixel centres sit at (col + 0.5, row + 0.5): shift so OpenCV's integer-centre warp agrees.
    S = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    H_px = np.linalg.inv(S) @ H @ S
    flags = cv2.WARP_INVERSE_MAP
    H_inv = np.linalg.inv(H_px)
    rgb_w = cv2.warpPerspective(rgb, H_inv, (w, h), flags=cv2.INTER_LINEAR | flags, borderValue=0)
    mask_w = cv2.warpPerspective(mask.astype(np.uint8), H_inv, (w, h), flags=cv2.INTER_NEAREST | flags) > 0
    depth_src = cv2.warpPerspective(depth, H_inv, (w, h), flags=cv2.INTER_NEAREST | flags, borderValue=0.0)
    # New z of the source 3D point: the ray through the new pixel, in old-camera coords, scaled by old depth.
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pix_new = np.stack([cols, rows, np.ones_like(cols)], axis=-1)  # (H, W, 3)
    ray_old = pix_new @ np.linalg.inv(K_new @ R_aug).T  # direction in old camera frame, arbitrary scale
    ray_old = ray_old / ray_old[..., 2:3]  # z = 1 in the old camera
    z_new = (ray_old @ R_aug.T)[..., 2]  # new-camera z of the old-camera point with z = 1
    depth_w = np.where(depth_src > 0, depth_src * z_new, 0.0).astype(np.float32)
    R_new = R_aug @ np.asarray(R_cam_obj, dtype=np.float64)
    t_new = R_aug @ np.asarray(t_cam_obj_mm, dtype=np.float64)
    return rgb_w, depth_w, mask_w, K_new, R_new, t_new


def _random_camera_motion(cfg: AugmentConfig, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    rz = math.radians(rng.uniform(-cfg.rotation_max_deg, cfg.rotation_max_deg))
    rx = math.radians(rng.uniform(-cfg.perspective_max_deg, cfg.perspective_max_deg))
    ry = math.radians(rng.uniform(-cfg.perspective_max_deg, cfg.perspective_max_deg))
    scale = float(rng.uniform(cfg.scale_min, cfg.scale_max))
    return _rotation_xyz(rx, ry, rz), scale


# ----------------------------------------------------------------------------- depth


def depth_blur(depth_m: np.ndarray, rng: np.random.Generator, max_sigma_px: float) -> np.ndarray:
    """Blur valid depth (invalid 0 pixels stay 0 and do not bleed in); sigma in [0.3, max] px."""
    depth = _check_depth(depth_m).astype(np.float32)
    valid = (depth > 0).astype(np.float32)
    sigma = rng.uniform(0.3, max(0.3, max_sigma_px))
    num = cv2.GaussianBlur(depth * valid, (0, 0), sigmaX=sigma)
    den = cv2.GaussianBlur(valid, (0, 0), sigmaX=sigma)
    return np.where(valid > 0, num / np.maximum(den, 1e-6), 0.0).astype(np.float32)


def depth_noise(depth_m: np.ndarray, rng: np.random.Generator, sigma_m: float) -> np.ndarray:
    """Gaussian noise (std drawn in [0, sigma_m] metres) on valid pixels; invalid stay 0."""
    depth = _check_depth(depth_m).astype(np.float32)
    std = rng.uniform(0.0, sigma_m)
    noisy = depth + rng.normal(0.0, std, size=depth.shape).astype(np.float32)
    return np.where(depth > 0, np.maximum(noisy, 1e-4), 0.0).astype(np.float32)


def depth_pixel_dropout(depth_m: np.ndarray, rng: np.random.Generator, max_frac: float) -> np.ndarray:
    """Zero a random fraction (drawn in [0, max_frac]) of the pixels; nothing else changes."""
    depth = _check_depth(depth_m)
    frac = rng.uniform(0.0, max_frac)
    drop = rng.random(depth.shape) < frac
    return np.where(drop, 0.0, depth).astype(depth.dtype)


def depth_ellipse_dropout(
    depth_m: np.ndarray, mask: np.ndarray, rng: np.random.Generator, max_count: int, max_radius_frac: float
) -> np.ndarray:
    """Zero 1..max_count random ellipses centred on mask pixels (semi-axes up to max_radius_frac x bbox)."""
    depth = _check_depth(depth_m)
    mask = check_mask(mask)
    if mask.shape != depth.shape:
        raise ObservationError(f"mask shape {mask.shape} differs from depth shape {depth.shape}")
    holes = random_ellipses(mask, rng, max_count, max_radius_frac)
    if holes is None:
        return depth.copy()
    return np.where(holes, 0.0, depth).astype(depth.dtype)


# ----------------------------------------------------------------------------- frame level


def augment_observation(
    observation: Observation,
    R_cam_obj: np.ndarray,
    t_cam_obj_mm: np.ndarray,
    cfg: AugmentConfig,
    rng: np.random.Generator,
) -> AugmentedSample:
    """Apply the image-level augmentations of ``cfg`` (each by its probability) to one observation.

    Order: geometric (changes K and the pose consistently), photometric, depth, mask. The mask
    corruptions change which depth pixels become observation points; labels computed afterwards
    from the (returned) ground-truth pose mark the extra background points as label 0.
    """
    rgb = _check_rgb(observation.rgb)
    depth = _check_depth(observation.depth_m).astype(np.float32)
    depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    mask = check_mask(observation.mask)
    if rgb.shape[:2] != depth.shape or mask.shape != depth.shape:
        raise ObservationError(
            f"rgb {rgb.shape[:2]}, depth {depth.shape} and mask {mask.shape} must share (H, W)"
        )
    K = np.asarray(observation.K, dtype=np.float64)
    R = np.asarray(R_cam_obj, dtype=np.float64)
    t = np.asarray(t_cam_obj_mm, dtype=np.float64)
    applied: list[str] = []

    # One uniform draw per switch in a fixed order keeps the stream aligned across configs.
    u = rng.random(12)
    if u[0] < cfg.p_geometric:
        R_aug, scale = _random_camera_motion(cfg, rng)
        rgb, depth, mask, K, R, t = virtual_camera_warp(rgb, depth, mask, K, R, t, R_aug, scale)
        applied.append("geometric")
    if u[1] < cfg.p_color_jitter:
        rgb = color_jitter(rgb, rng, cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue_deg)
        applied.append("color_jitter")
    if u[2] < cfg.p_rgb_noise:
        rgb = rgb_noise(rgb, rng, cfg.rgb_noise_sigma)
        applied.append("rgb_noise")
    if u[3] < cfg.p_rgb_blur:
        rgb = rgb_blur(rgb, rng, cfg.rgb_blur_max_sigma_px)
        applied.append("rgb_blur")
    if u[4] < cfg.p_depth_blur:
        depth = depth_blur(depth, rng, cfg.depth_blur_max_sigma_px)
        applied.append("depth_blur")
    if u[5] < cfg.p_depth_noise:
        depth = depth_noise(depth, rng, cfg.depth_noise_sigma_m)
        applied.append("depth_noise")
    if u[6] < cfg.p_depth_pixel_dropout:
        depth = depth_pixel_dropout(depth, rng, cfg.depth_pixel_dropout_max_frac)
        applied.append("depth_pixel_dropout")
    if u[7] < cfg.p_depth_ellipse_dropout:
        depth = depth_ellipse_dropout(depth, mask, rng, cfg.depth_ellipse_max_count, cfg.depth_ellipse_max_radius_frac)
        applied.append("depth_ellipse_dropout")
    # At most one of box / dilation (both grow the mask), then the shrinking ones.
    if u[8] < cfg.p_mask_bbox:
        mask = mask_to_bbox(mask)
        applied.append("mask_bbox")
    elif u[9] < cfg.p_mask_dilate:
        mask = mask_dilate(mask, rng, cfg.mask_dilate_max_px)
        applied.append("mask_dilate")
    if u[10] < cfg.p_mask_split:
        mask = mask_line_split(mask, rng, cfg.mask_split_min_keep_frac)
        applied.append("mask_split")
    if u[11] < cfg.p_mask_drop_regions:
        mask = mask_drop_regions(mask, rng, cfg.mask_drop_max_count, cfg.mask_drop_max_radius_frac)
        applied.append("mask_drop_regions")
    obs = Observation(
        rgb=rgb,
        depth_m=depth,
        K=K,
        mask=mask,
        obj_id=observation.obj_id,
        detection_score=observation.detection_score,
        scene_id=observation.scene_id,
        im_id=observation.im_id,
    )
    return AugmentedSample(observation=obs, R_cam_obj=R, t_cam_obj_mm=t, applied=tuple(applied))


# ----------------------------------------------------------------------------- view


def template_view_dirs(model: ObjectModel) -> np.ndarray:
    """(T, 3) unit vectors from the object centre to each template camera, in the model frame."""
    if not model.templates:
        raise ModelError(
            f"object {model.obj_id} has no templates; view augmentation needs the templates' poses"
        )
    dirs = []
    for view in model.templates:
        R = np.asarray(view.R_cam_obj, dtype=np.float64)
        c = -R.T @ np.asarray(view.t_cam_obj_mm, dtype=np.float64)  # camera centre in the model frame
        dirs.append(c / max(float(np.linalg.norm(c)), 1e-12))
    return np.stack(dirs)


def opposing_view_pairs(view_dirs: np.ndarray) -> np.ndarray:
    """(P, 2) int64 index pairs of most-opposite view directions (greedy, most opposite first).

    With an odd count the last unpaired view is returned as a pair with itself.
    """
    d = np.asarray(view_dirs, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3 or d.shape[0] == 0:
        raise ModelError(f"view_dirs must be (T, 3) with T >= 1, got shape {d.shape}")
    cos = d @ d.T
    np.fill_diagonal(cos, np.inf)
    order = np.dstack(np.unravel_index(np.argsort(cos, axis=None), cos.shape))[0]
    used = np.zeros(len(d), dtype=bool)
    pairs = []
    for i, j in order:
        if i < j and not used[i] and not used[j]:
            pairs.append((i, j))
            used[i] = used[j] = True
    pairs.extend((i, i) for i in np.flatnonzero(~used))
    return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)


def view_keep_mask(point_view: np.ndarray, pairs: np.ndarray, rng: np.random.Generator, p_single: float) -> np.ndarray:
    """(N,) bool: which model points survive when each pair keeps one view with probability ``p_single``.

    A point belongs to the view in ``point_view``; for a pair that keeps one view the other's
    points are dropped. The kept side is drawn uniformly; the draws per pair are fixed in order.
    """
    point_view = np.asarray(point_view)
    keep_view = np.ones(int(max(point_view.max(initial=-1), pairs.max(initial=-1))) + 1, dtype=bool)
    u = rng.random((len(pairs), 2))
    for (a, b), (u_single, u_side) in zip(pairs, u, strict=True):
        if a != b and u_single < p_single:
            keep_view[b if u_side < 0.5 else a] = False
    keep = keep_view[point_view]
    if not keep.any():  # a model with all points on dropped views: keep everything instead
        keep[:] = True
    return keep


def select_views(
    pairs: np.ndarray, rng: np.random.Generator, p_single: float, n_pairs: int | None = None
) -> np.ndarray:
    """Sorted template view ids to build the model cloud from: the view augmentation.

    Draws ``n_pairs`` opposing pairs (all when None) without replacement; each drawn pair keeps
    one of its views (drawn uniformly) with probability ``p_single``, else both. With
    ``p_single=0`` every drawn pair keeps both views (no view augmentation).
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if len(pairs) == 0:
        raise ModelError("no template pairs to select views from; the object model has no templates")
    n = len(pairs) if n_pairs is None else min(int(n_pairs), len(pairs))
    if n < 1:
        raise ConfigError(f"n_pairs={n_pairs}; pass at least 1 (or None for all pairs)")
    chosen = pairs[np.sort(rng.choice(len(pairs), size=n, replace=False))]
    u = rng.random((n, 2))
    views: list[int] = []
    for (a, b), (u_single, u_side) in zip(chosen, u, strict=True):
        if a != b and u_single < p_single:
            views.append(int(a if u_side < 0.5 else b))
        else:
            views.extend({int(a), int(b)})
    return np.unique(np.asarray(views, dtype=np.int64))


def augment_model_views(model: ObjectModel, rng: np.random.Generator, p_single: float) -> ObjectModel:
    """A copy of ``model`` whose points keep only the views ``view_keep_mask`` selects."""
    if p_single <= 0.0:
        return model
    pairs = opposing_view_pairs(template_view_dirs(model))
    keep = view_keep_mask(model.point_view, pairs, rng, p_single)
    return ObjectModel(
        obj_id=model.obj_id,
        vertices_mm=model.vertices_mm,
        faces=model.faces,
        diameter_mm=model.diameter_mm,
        points_mm=model.points_mm[keep],
        normals=model.normals[keep],
        point_rgb=model.point_rgb[keep],
        point_view=model.point_view[keep],
        templates=model.templates,
        mesh_hash=model.mesh_hash,
        name=model.name,
    )
