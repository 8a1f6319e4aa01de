"""Depth-consistency check of pose hypotheses against the observed depth map.

Eq. 3 measures how close the observed points lie to the posed model. It cannot see a pose that
puts model surface where the camera looked *through* empty space, which is how wrong poses of a
sliver-sized visible part fit as well as the right one. This check projects the posed model's
camera-facing surface points into the observed depth map and counts, among the points the
camera could see there, those that agree with it:

* agree: inside the target's mask, depth within ``tolerance_mm`` of the observed depth;
* contradict: in front of the observed surface by more than the tolerance (free space seen
  through the model), at the observed depth but outside the mask (another surface), or
  projected outside the image;
* neutral: behind the observed surface by more than the tolerance (occluded: what the paper's
  occlusion tokens are for, so no evidence either way), or on a pixel without valid depth.

The score is agree / (agree + contradict), 0 when nothing can be seen. Camera frame: OpenCV
(x right, y down, z forward), p_cam = R p_model + t, depth in metres as ``Observation.depth_m``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["depth_consistency", "consistency_tolerance_mm"]

#: tolerance = max(MIN_TOLERANCE_MM, TOLERANCE_DIAMETER_FRACTION x diameter)
MIN_TOLERANCE_MM = 5.0
TOLERANCE_DIAMETER_FRACTION = 0.05


def consistency_tolerance_mm(diameter_mm: float) -> float:
    """The depth tolerance for an object of this diameter (5 % of it, at least 5 mm)."""
    return max(MIN_TOLERANCE_MM, TOLERANCE_DIAMETER_FRACTION * float(diameter_mm))


def depth_consistency(
    R: np.ndarray,
    t_mm: np.ndarray,
    points_mm: np.ndarray,
    normals: np.ndarray,
    depth_m: np.ndarray,
    K: np.ndarray,
    mask: np.ndarray,
    tolerance_mm: float,
) -> np.ndarray:
    """Share of the seeable, camera-facing model points that agree with the depth map, per pose.

    R (H, 3, 3), t_mm (H, 3): poses in the camera frame. points_mm / normals (N, 3): model
    surface samples and outward normals in the model frame. depth_m (Hi, Wi) metres (0 or NaN:
    invalid), K (3, 3) OpenCV intrinsics, mask (Hi, Wi) bool: the target's visible mask.
    Returns (H,) float64 in [0, 1].
    """
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(t_mm, dtype=np.float64).reshape(-1, 3)
    pts = np.asarray(points_mm, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    depth_m = np.asarray(depth_m)
    mask = np.asarray(mask, dtype=bool)
    h_img, w_img = depth_m.shape
    p = np.einsum("hij,nj->hni", R, pts) + t[:, None]  # (H, N, 3) camera frame
    n = np.einsum("hij,nj->hni", R, nrm)
    facing = (n * -p).sum(axis=2) > 0  # towards the camera at the camera's origin
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(K[0, 0] * p[..., 0] / z + K[0, 2])
        v = np.round(K[1, 1] * p[..., 1] / z + K[1, 2])
    inside = facing & (z > 0) & np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < w_img) & (v >= 0) & (v < h_img)
    ui = np.where(inside, u, 0).astype(np.int64)
    vi = np.where(inside, v, 0).astype(np.int64)
    # only the projected pixels are read and converted (not the whole image, once per call)
    z_obs = np.where(inside, np.nan_to_num(depth_m[vi, ui].astype(np.float64), nan=0.0) * 1000.0, 0.0)
    in_mask = inside & mask[vi, ui]
    valid = inside & (z_obs > 0)
    near = np.abs(z - z_obs) < tolerance_mm
    agree = valid & in_mask & near
    contradict = (valid & (z < z_obs - tolerance_mm)) | (valid & ~in_mask & near) | (facing & ~inside)
    n_agree = agree.sum(axis=1)
    seen = n_agree + contradict.sum(axis=1)
    return np.where(seen > 0, n_agree / np.maximum(seen, 1), 0.0)
