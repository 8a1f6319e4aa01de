"""Pure geometry: back-projection, outlier filtering, (weighted) Procrustes, rotation utilities.

Device-agnostic functions on numpy arrays or torch tensors; no ``nn.Module`` lives here.
Conventions: OpenCV camera frame, pixel centres at (col + 0.5, row + 0.5), poses map model
points into the camera frame (``p_cam = R @ p_obj + t``).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial import cKDTree

__all__ = [
    "backproject_pixels",
    "radius_filter",
    "weighted_procrustes",
    "kabsch",
    "rotation_angle_deg",
    "random_rotation",
    "depth_normals",
    "transform_points",
    "ball_query",
    "nearest_neighbour_labels",
]


def backproject_pixels(depth_m: np.ndarray, K: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(N, 3) float64 camera-frame points in mm of the given pixels (depth must be valid there)."""
    z_mm = np.asarray(depth_m, dtype=np.float64)[rows, cols] * 1000.0
    K = np.asarray(K, dtype=np.float64)
    x = (cols + 0.5 - K[0, 2]) * z_mm / K[0, 0]
    y = (rows + 0.5 - K[1, 2]) * z_mm / K[1, 1]
    return np.stack([x, y, z_mm], axis=1)


def radius_filter(points: np.ndarray, radius: float, scale: float = 1.5) -> np.ndarray:
    """(N,) bool: points within ``scale * radius`` of the cloud's robust centre.

    The centre is the per-axis median so that a few far outliers (depth of the occluder or the
    table leaking into the mask) cannot drag it away. Units follow ``points``.
    """
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    centre = np.median(points, axis=0)
    keep = np.linalg.norm(points - centre, axis=1) < scale * radius
    if not keep.any():  # everything far from the median: keep the densest half instead
        d = np.linalg.norm(points - centre, axis=1)
        keep = d <= np.median(d)
    return keep


def weighted_procrustes(
    src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor | None = None, eps: float = 1e-8
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rigid (R, t) minimising sum_i w_i |R src_i + t - dst_i|^2 (weighted Kabsch / Umeyama, no scale).

    src, dst: (B, N, 3) or (N, 3). weights: (B, N) / (N,) non-negative, or None for uniform.
    Returns R (B, 3, 3) and t (B, 3) (or unbatched). Reflections are corrected via det sign.
    """
    unbatched = src.dim() == 2
    if unbatched:
        src, dst = src[None], dst[None]
        weights = None if weights is None else weights[None]
    if weights is None:
        weights = torch.ones(src.shape[:2], dtype=src.dtype, device=src.device)
    w = weights.clamp_min(0.0)
    w = w / (w.sum(dim=1, keepdim=True) + eps)
    src_c = (w[..., None] * src).sum(dim=1)
    dst_c = (w[..., None] * dst).sum(dim=1)
    src0 = src - src_c[:, None]
    dst0 = dst - dst_c[:, None]
    H = (w[..., None] * src0).transpose(1, 2) @ dst0  # (B, 3, 3) cross-covariance
    # SVD in float64: 3x3 SVDs are cheap and single precision loses ~1e-4 deg here.
    U, _, Vh = torch.linalg.svd(H.double())
    V = Vh.transpose(1, 2)
    d = torch.sign(torch.det(V @ U.transpose(1, 2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=1))
    R = (V @ D @ U.transpose(1, 2)).to(src.dtype)
    t = dst_c - (R @ src_c[..., None])[..., 0]
    if unbatched:
        return R[0], t[0]
    return R, t


def kabsch(src: torch.Tensor, dst: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unweighted rigid fit ``dst ~ R src + t``; see ``weighted_procrustes``."""
    return weighted_procrustes(src, dst, None)


def transform_points(R: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) points ``R @ p + t`` (numpy, any float dtype)."""
    return points @ np.asarray(R).T + np.asarray(t).reshape(1, 3)


def invert_rigid(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of p' = R p + t: (R^T, -R^T t)."""
    R_inv = np.asarray(R).T.copy()
    return R_inv, -(R_inv @ np.asarray(t))


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle in degrees between two (3, 3) rotations."""
    cos = (np.trace(np.asarray(R_a).T @ np.asarray(R_b)) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(cos, -1.0, 1.0))))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) float64 rotation drawn uniformly (Haar) from ``rng``."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def depth_normals(depth_m: np.ndarray, K: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 unit camera-frame normals from a depth map, oriented towards the camera.

    Central differences of the back-projected point map; where a neighbour is invalid the
    one-sided difference is used, and pixels with no valid neighbour get (0, 0, -1).
    """
    depth = np.where(valid, np.asarray(depth_m, dtype=np.float64), np.nan)
    H, W = depth.shape
    K = np.asarray(K, dtype=np.float64)
    cols, rows = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    pts = np.stack([(cols - K[0, 2]) * depth / K[0, 0], (rows - K[1, 2]) * depth / K[1, 1], depth], axis=-1)

    def _diff(axis: int) -> np.ndarray:
        fwd = np.roll(pts, -1, axis=axis) - pts
        bwd = pts - np.roll(pts, 1, axis=axis)
        # np.roll wraps around the image border: invalidate the wrapped differences
        if axis == 0:
            fwd[-1] = np.nan
            bwd[0] = np.nan
        else:
            fwd[:, -1] = np.nan
            bwd[:, 0] = np.nan
        central = 0.5 * (fwd + bwd)
        out = np.where(np.isnan(central), np.where(np.isnan(fwd), bwd, fwd), central)
        return out

    du = _diff(1)
    dv = _diff(0)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    ok = np.isfinite(norm[..., 0]) & (norm[..., 0] > 1e-12)
    n = np.where(ok[..., None], n / np.where(ok[..., None], norm, 1.0), np.array([0.0, 0.0, -1.0]))
    # orient towards the camera: the normal must point against the viewing ray (p itself)
    flip = (n * np.nan_to_num(pts)).sum(-1) > 0
    n[flip] *= -1.0
    return n.astype(np.float32)


def ball_query(points: np.ndarray, radius: float, n_samples: int) -> np.ndarray:
    """(N, n_samples) int64 neighbours within ``radius`` of each point (PointNet++ grouping).

    The nearest ``n_samples`` points inside the ball, the point itself first; missing slots are
    filled with the point itself. Indices depend only on pairwise distances, so they are the
    same for any rigid motion of the set.
    """
    points = np.asarray(points, dtype=np.float64)
    k = min(n_samples, len(points))
    _, idx = cKDTree(points).query(points, k=k, distance_upper_bound=radius)
    idx = np.asarray(idx).reshape(len(points), k)
    own = np.arange(len(points))[:, None]
    idx = np.where(idx >= len(points), own, idx)
    if k < n_samples:
        idx = np.concatenate([idx, np.repeat(own, n_samples - k, axis=1)], axis=1)
    return idx.astype(np.int64)


def nearest_neighbour_labels(
    pts_o: np.ndarray, pts_m: np.ndarray, R: np.ndarray, t: np.ndarray, threshold: float = 0.15
) -> tuple[np.ndarray, np.ndarray]:
    """Correspondence labels under a known pose (paper Eqs. 6-8), normalised units.

    pts_o (No, 3) observation frame, pts_m (Nm, 3) model frame, pose p_o = R p_m + t.
    Returns y_o (No,) in 0..Nm (0 = background, j + 1 = model point j) and y_m (Nm,) in
    0..No (0 = occluded, i + 1 = observed point i); a label is 0 when the nearest neighbour
    is ``threshold`` or farther.
    """
    o_in_m = (np.asarray(pts_o, dtype=np.float64) - np.asarray(t).reshape(1, 3)) @ np.asarray(R)
    pts_m = np.asarray(pts_m, dtype=np.float64)
    d_o, j = cKDTree(pts_m).query(o_in_m, k=1)
    d_m, i = cKDTree(o_in_m).query(pts_m, k=1)
    y_o = np.where(d_o < threshold, j + 1, 0).astype(np.int64)
    y_m = np.where(d_m < threshold, i + 1, 0).astype(np.int64)
    return y_o, y_m
