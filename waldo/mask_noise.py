"""The mask-noise model: the paper's mask corruptions (Sec. 3.3 "Occlusion-focused Augmentation"),
used at evaluation time to stand in for an imperfect detector (``corrupt_mask``: ``waldo-bench
estimate --masks noisy``, the sweep's ``--mask-noise`` factor) and, one corruption at a time, by
the training augmentations (``waldo.train.augment``).

* dilation (``mask_dilate``), replacement by the bounding box (``mask_to_bbox``), a straight-line
  split keeping one side (``mask_line_split``) and dropped internal regions (``mask_drop_regions``).

Every function draws all its randomness from a passed ``numpy.random.Generator`` (the same
generator state gives the same mask), is pure numpy / OpenCV and never modifies its input.
Inference-side: no torch, nothing of training.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from waldo.errors import ConfigError, ObservationError

__all__ = [
    "check_mask",
    "mask_bbox",
    "ellipse_mask",
    "random_ellipses",
    "mask_dilate",
    "mask_to_bbox",
    "mask_line_split",
    "mask_drop_regions",
    "corrupt_mask",
]


def check_mask(mask: np.ndarray) -> np.ndarray:
    """``mask`` as an (H, W) bool array (no copy when it is one), or ``ObservationError``."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ObservationError(f"mask must be (H, W) bool, got shape {mask.shape}")
    return mask.astype(bool, copy=False)


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(row0, col0, row1, col1) inclusive bounds of a non-empty mask, else None."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return int(rows[0]), int(cols[0]), int(rows[-1]), int(cols[-1])


def ellipse_mask(shape: tuple[int, int], centres_rc: np.ndarray, axes_px: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
    """(H, W) bool union of filled ellipses (rows/cols of centres, semi-axes in px, rotation)."""
    out = np.zeros(shape, dtype=np.uint8)
    for (r, c), (a, b), ang in zip(centres_rc, axes_px, angles_rad, strict=True):
        cv2.ellipse(
            out,
            (int(round(c)), int(round(r))),
            (max(1, int(round(a))), max(1, int(round(b)))),
            math.degrees(float(ang)),
            0,
            360,
            1,
            thickness=-1,
        )
    return out.astype(bool)


def mask_dilate(mask: np.ndarray, rng: np.random.Generator, max_px: int) -> np.ndarray:
    """Dilate by a disc of radius drawn in [1, max_px] pixels (result contains the input)."""
    mask = check_mask(mask)
    r = int(rng.integers(1, max(1, max_px) + 1))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.dilate(mask.astype(np.uint8), kernel) > 0


def mask_to_bbox(mask: np.ndarray) -> np.ndarray:
    """Replace a mask by its filled axis-aligned bounding box (an empty mask stays empty)."""
    mask = check_mask(mask)
    out = np.zeros_like(mask)
    box = mask_bbox(mask)
    if box is not None:
        out[box[0] : box[2] + 1, box[1] : box[3] + 1] = True
    return out


def mask_line_split(mask: np.ndarray, rng: np.random.Generator, min_keep_frac: float = 0.3) -> np.ndarray:
    """Cut the mask with a random straight line and keep one side (a subset of the input).

    The line passes through a random mask pixel at a random angle; a side is kept only if it has
    at least ``min_keep_frac`` of the pixels (tried a few times), else the larger side is kept.
    """
    mask = check_mask(mask)
    rows, cols = np.nonzero(mask)
    if rows.size < 2:
        return mask.copy()
    best: np.ndarray | None = None
    for _ in range(8):
        i = int(rng.integers(0, rows.size))
        theta = rng.uniform(0.0, 2.0 * math.pi)
        side = (rows - rows[i]) * math.sin(theta) + (cols - cols[i]) * math.cos(theta) >= 0
        if rng.random() < 0.5:
            side = ~side
        if best is None or side.sum() > best.sum():
            best = side
        if side.sum() >= min_keep_frac * rows.size:
            best = side
            break
    out = np.zeros_like(mask)
    out[rows[best], cols[best]] = True
    return out if out.any() else mask.copy()


def random_ellipses(mask: np.ndarray, rng: np.random.Generator, max_count: int, max_radius_frac: float) -> np.ndarray | None:
    """1..max_count random filled ellipses centred on pixels of ``mask`` (semi-axes up to
    ``max_radius_frac`` x the mask's bbox side), as a boolean image of the mask's shape; None when
    the mask is empty or ``max_count`` < 1 (then nothing is drawn from ``rng``)."""
    mask = check_mask(mask)
    box = mask_bbox(mask)
    if box is None or max_count < 1:
        return None
    size = max(box[2] - box[0] + 1, box[3] - box[1] + 1)
    rows, cols = np.nonzero(mask)
    n = int(rng.integers(1, max_count + 1))
    pick = rng.integers(0, rows.size, size=n)
    centres = np.stack([rows[pick], cols[pick]], axis=1)
    axes = rng.uniform(0.05, max(0.05, max_radius_frac), size=(n, 2)) * size
    return ellipse_mask(mask.shape, centres, axes, rng.uniform(0.0, math.pi, size=n))


def mask_drop_regions(mask: np.ndarray, rng: np.random.Generator, max_count: int, max_radius_frac: float) -> np.ndarray:
    """Remove 1..max_count random ellipses centred inside the mask (a subset; never emptied)."""
    mask = check_mask(mask)
    holes = random_ellipses(mask, rng, max_count, max_radius_frac)
    if holes is None:
        return mask.copy()
    out = mask & ~holes
    return out if out.any() else mask.copy()


def corrupt_mask(mask: np.ndarray, rng: np.random.Generator, severity: float) -> np.ndarray:
    """Imperfect-detector mask: the paper's mask corruptions at ``severity`` in [0, 1].

    severity 0 returns the mask unchanged; at severity s each corruption is applied with
    probability s (box replacement with s/2) and its strength grows with s: dilation up to
    ceil(12 s) px, a line split keeping at least 1 - 0.6 s of the pixels, up to ceil(4 s) holes
    of up to 0.3 s x the box size. Used by ``waldo-bench estimate --masks noisy``.
    """
    mask = check_mask(mask)
    if not 0.0 <= severity <= 1.0 or not math.isfinite(severity):
        raise ConfigError(f"corrupt_mask severity={severity}; pass a value in [0, 1] (0 = no corruption)")
    out = mask.copy()
    if severity == 0.0 or not out.any():
        return out
    if rng.random() < 0.5 * severity:
        out = mask_to_bbox(out)
    if rng.random() < severity:
        out = mask_dilate(out, rng, max_px=math.ceil(12 * severity))
    if rng.random() < severity:
        out = mask_line_split(out, rng, min_keep_frac=max(0.05, 1.0 - 0.6 * severity))
    if rng.random() < severity:
        out = mask_drop_regions(out, rng, max_count=math.ceil(4 * severity), max_radius_frac=0.3 * severity)
    return out
