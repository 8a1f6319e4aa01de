"""BOP19 pose error functions: VSD, MSSD, MSPD (plus ADD / ADI), as pure numpy functions.

Definitions follow Hodan et al., "BOP Challenge 2020 on 6D Object Localization" (ECCVW 2020),
Sec. 2.3, and Hodan, Michel et al., "BOP: Benchmark for 6D Object Pose Estimation" (ECCV 2018):

* VSD (Visible Surface Discrepancy): on *distance* maps (per-pixel range from the camera centre,
  not z), visibility masks estimated with tolerance ``delta`` = 15 mm; test pixels without depth
  count as visible (BOP19 visibility mode); step cost ``|d_est - d_gt| >= tau``; tau relative to
  the object diameter. ``vsd`` takes rendered depth maps, so the caller decides how to render
  (``tasks.scoring.recall`` uses ``sim_scenes.mesh_render.MeshRenderer``).
* MSSD (Maximum Symmetry-Aware Surface Distance): min over symmetries S of the max over model
  vertices of ``|| T_est x - T_gt S x ||`` (mm).
* MSPD (Maximum Symmetry-Aware Projection Distance): the same on 2D projections (px).
* Symmetries: BOP's discretisation of ``models_info`` (``symmetry_transformations``): every
  discrete symmetry (identity first) combined with a continuous one sampled at
  ``ceil(pi / max_sym_disc_step)`` equal steps of 2 pi (315 steps for BOP's 0.01, i.e. the vertex
  farthest from the axis moves at most 1 % of the diameter between steps).

Exact speed-ups (same values as the brute-force definitions; tests compare against them):

* MSSD's ``|| A x + b ||`` is convex in ``x``, so its maximum over the vertices equals its
  maximum over their convex-hull vertices: ``ScoringModel`` passes hull vertices.
* min over S of max over x: a max over a subset of points is a lower bound of each symmetry's
  max; symmetries are evaluated on all points in increasing order of that bound, stopping when
  the next bound cannot beat the best value found.

Units: lengths in mm, depth maps in metres (``depth_m``) with 0 = no depth, pixel centres at
``(col + 0.5, row + 0.5)`` as in ``sim_scenes.conventions`` (BOP uses integer centres; the
difference shifts each ray by half a pixel).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from sim_scenes.types import ModelInfo
from tasks.errors import TasksError

__all__ = [
    "VSD_DELTA_MM",
    "VSD_TAUS",
    "BOP_CORRECT_THRESHOLDS",
    "MSPD_THRESHOLDS_PX",
    "MAX_SYM_DISC_STEP",
    "symmetries_digest",
    "symmetry_transformations",
    "depth_to_distance_mm",
    "vsd",
    "vsd_batch",
    "mssd",
    "mspd",
    "add",
    "adi",
]

#: BOP19 VSD visibility tolerance (mm).
VSD_DELTA_MM = 15.0
#: BOP19 VSD misalignment tolerances, as fractions of the object diameter.
VSD_TAUS = np.round(np.arange(0.05, 0.501, 0.05), 6)
#: BOP19 correctness thresholds: VSD error, and MSSD as a fraction of the diameter.
BOP_CORRECT_THRESHOLDS = np.round(np.arange(0.05, 0.501, 0.05), 6)
#: BOP19 MSPD thresholds in pixels for a 640 px wide image (BOP scales errors by 640 / width).
MSPD_THRESHOLDS_PX = np.arange(5.0, 50.1, 5.0)
#: BOP19 discretisation of continuous symmetries (fraction of the diameter per step).
MAX_SYM_DISC_STEP = 0.01

_BOUND_SUBSET = 256  # points used for the lower bounds of the min-max search


def _rotation_about_axis(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """(3, 3) rotation by ``angle_rad`` about ``axis`` (Rodrigues)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle_rad) * k + (1.0 - math.cos(angle_rad)) * (k @ k)


def symmetry_transformations(info: ModelInfo, max_sym_disc_step: float = MAX_SYM_DISC_STEP) -> np.ndarray:
    """BOP's set of symmetry transformations of a model, identity first.

    Args:
        info: the model's ``ModelInfo`` (``symmetries_discrete`` (S, 4, 4) with t in mm, identity
            excluded; ``symmetries_continuous`` as ``(axis, offset_mm)`` pairs).
        max_sym_disc_step: largest fraction of the diameter the vertex farthest from a
            continuous axis travels between consecutive samples (BOP19: 0.01 -> 315 samples).

    Returns:
        (S, 4, 4) float64 transforms in the model frame (translation in mm). Each discrete
        symmetry D (with the identity) is combined with every sample C of each continuous
        symmetry as ``C @ D``, as in bop_toolkit's ``misc.get_symmetry_transformations``.
    """
    if not 0 < max_sym_disc_step <= 1:
        raise TasksError(
            f"max_sym_disc_step={max_sym_disc_step}; expected a fraction of the diameter in (0, 1]"
        )
    discrete = [np.eye(4)]
    disc = np.asarray(info.symmetries_discrete, dtype=np.float64).reshape(-1, 4, 4)
    discrete.extend(disc)
    continuous = []
    for axis, offset_mm in info.symmetries_continuous:
        offset = np.asarray(offset_mm, dtype=np.float64).reshape(3)
        n_steps = int(math.ceil(math.pi / max_sym_disc_step))
        for i in range(n_steps):
            R = _rotation_about_axis(
                np.asarray(axis, dtype=np.float64).reshape(3), i * 2.0 * math.pi / n_steps
            )
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = offset - R @ offset  # rotation about the axis through `offset`
            continuous.append(T)
    if not continuous:
        return np.stack(discrete)
    return np.stack([C @ D for D in discrete for C in continuous])


def symmetries_digest(info: ModelInfo) -> str:
    """A short digest of the symmetries a model is scored with (order-free, rounded to 1e-4): a record
    keeps it, so a resumed sweep can tell records scored with another derivation of them."""
    import hashlib

    disc = np.asarray(info.symmetries_discrete, dtype=np.float64).reshape(-1, 16)
    rows = sorted(tuple(float(v) for v in np.round(T, 4) + 0.0) for T in disc)
    cont = sorted(
        tuple(float(v) for v in np.round(np.concatenate([np.ravel(a), np.ravel(o)]).astype(np.float64), 4) + 0.0)
        for a, o in info.symmetries_continuous
    )
    return hashlib.sha1(repr((rows, cont)).encode()).hexdigest()[:12]


def depth_to_distance_mm(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) float64 distance from the camera centre (mm) of each pixel's surface point; 0 where no depth.

    ``K`` is the (3, 3) intrinsics of this (possibly cropped) image; pixel centres at (col+0.5, row+0.5).
    """
    depth_mm = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0) * 1000.0
    h, w = depth_mm.shape[-2:]
    x = (np.arange(w) + 0.5 - K[0, 2]) / K[0, 0]
    y = (np.arange(h) + 0.5 - K[1, 2]) / K[1, 1]
    scale = np.sqrt(1.0 + x[None, :] ** 2 + y[:, None] ** 2)
    return depth_mm * scale


def vsd_batch(
    depth_est_m: np.ndarray,
    depth_gt_m: np.ndarray,
    depth_test_m: np.ndarray,
    K: np.ndarray,
    diameter_mm: float,
    taus: np.ndarray = VSD_TAUS,
    delta_mm: float = VSD_DELTA_MM,
) -> np.ndarray:
    """VSD errors of N estimates against one ground truth, for every tau.

    Args:
        depth_est_m: (N, H, W) rendered model depth at the estimated poses (m, 0 off the model).
        depth_gt_m: (H, W) rendered model depth at the ground-truth pose.
        depth_test_m: (H, W) the test image's depth (m; 0 or NaN = missing, counted as visible).
        K: (3, 3) intrinsics of these (possibly cropped) maps.
        diameter_mm: object diameter; ``taus`` are fractions of it.

    Returns:
        (N, T) float64 VSD errors in [0, 1]; 1.0 where neither silhouette has a visible pixel.
    """
    depth_est_m = np.asarray(depth_est_m)
    if (
        depth_est_m.ndim != 3
        or depth_est_m.shape[1:] != np.shape(depth_gt_m)
        or np.shape(depth_gt_m) != np.shape(depth_test_m)
    ):
        raise TasksError(
            f"VSD needs depth maps of one size: est {depth_est_m.shape} (N, H, W), gt {np.shape(depth_gt_m)}, "
            f"test {np.shape(depth_test_m)}"
        )
    taus_mm = np.asarray(taus, dtype=np.float64) * float(diameter_mm)
    dist_test = depth_to_distance_mm(depth_test_m, K)
    dist_gt = depth_to_distance_mm(depth_gt_m, K)
    test_missing = dist_test == 0
    # BOP19 visibility: model depth present, and in front of (or within delta of) the test
    # surface, or no test depth at all.
    visib_gt = (dist_gt > 0) & ((dist_gt - dist_test <= delta_mm) | test_missing)
    errors = np.ones((len(depth_est_m), len(taus_mm)))
    for i, d_est in enumerate(depth_est_m):
        dist_est = depth_to_distance_mm(d_est, K)
        has_est = dist_est > 0
        visib_est = (has_est & ((dist_est - dist_test <= delta_mm) | test_missing)) | (visib_gt & has_est)
        inter = visib_gt & visib_est
        union_count = int(np.count_nonzero(visib_gt | visib_est))
        if union_count == 0:
            continue
        comp_count = union_count - int(np.count_nonzero(inter))
        dists = np.abs(dist_gt[inter] - dist_est[inter])
        # step cost per tau, vectorised: count of pixels with distance >= tau
        wrong = np.searchsorted(np.sort(dists), taus_mm, side="left")
        errors[i] = (len(dists) - wrong + comp_count) / union_count
    return errors


def vsd(
    depth_est_m: np.ndarray,
    depth_gt_m: np.ndarray,
    depth_test_m: np.ndarray,
    K: np.ndarray,
    diameter_mm: float,
    taus: np.ndarray = VSD_TAUS,
    delta_mm: float = VSD_DELTA_MM,
) -> np.ndarray:
    """VSD errors (T,) of one estimate; see ``vsd_batch`` (depth_est_m here is (H, W))."""
    return vsd_batch(np.asarray(depth_est_m)[None], depth_gt_m, depth_test_m, K, diameter_mm, taus, delta_mm)[
        0
    ]


def _as_pose(R: np.ndarray, t_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(R, dtype=np.float64).reshape(3, 3), np.asarray(t_mm, dtype=np.float64).reshape(3)


def _min_over_symmetries_of_max(
    max_error: Callable[[np.ndarray, np.ndarray], np.ndarray], points: np.ndarray, n_sym: int
) -> float:
    """min over symmetries s of max over points of an error, exactly, with a lower-bound pruning.

    ``max_error(sym_indices, pts)`` returns (len(sym_indices),) maxima over ``pts``.
    """
    all_syms = np.arange(n_sym)
    if n_sym == 1 or len(points) <= _BOUND_SUBSET:
        return float(max_error(all_syms, points).min())
    stride = int(math.ceil(len(points) / _BOUND_SUBSET))
    bounds = max_error(all_syms, points[::stride])
    order = np.argsort(bounds, kind="stable")
    best = math.inf
    chunk = 8
    for start in range(0, n_sym, chunk):
        idx = order[start : start + chunk]
        idx = idx[bounds[idx] < best]
        if len(idx) == 0:
            break
        best = min(best, float(max_error(idx, points).min()))
    return best


def mssd(
    R_est: np.ndarray,
    t_est_mm: np.ndarray,
    R_gt: np.ndarray,
    t_gt_mm: np.ndarray,
    points_mm: np.ndarray,
    symmetries: np.ndarray,
) -> float:
    """MSSD in mm (BOP19): min over symmetries of the max vertex distance.

    Args:
        points_mm: (N, 3) model vertices (their convex-hull vertices give the same value).
        symmetries: (S, 4, 4) from ``symmetry_transformations`` (identity included).
    """
    R_e, t_e = _as_pose(R_est, t_est_mm)
    R_g, t_g = _as_pose(R_gt, t_gt_mm)
    syms = np.asarray(symmetries, dtype=np.float64).reshape(-1, 4, 4)
    pts = np.asarray(points_mm, dtype=np.float64)
    # T_est x - T_gt S x = A_s x + b_s
    A = R_e[None] - R_g[None] @ syms[:, :3, :3]
    b = t_e[None] - (syms[:, :3, 3] @ R_g.T + t_g[None])

    def max_error(idx: np.ndarray, p: np.ndarray) -> np.ndarray:
        diff = np.einsum("sij,nj->sni", A[idx], p) + b[idx, None, :]
        return np.sqrt(np.einsum("sni,sni->sn", diff, diff).max(axis=1))

    return _min_over_symmetries_of_max(max_error, pts, len(syms))


def mspd(
    R_est: np.ndarray,
    t_est_mm: np.ndarray,
    R_gt: np.ndarray,
    t_gt_mm: np.ndarray,
    K: np.ndarray,
    points_mm: np.ndarray,
    symmetries: np.ndarray,
) -> float:
    """MSPD in pixels (BOP19): min over symmetries of the max 2D distance of projected vertices.

    Args:
        K: (3, 3) intrinsics. points_mm: (N, 3) model vertices. symmetries: (S, 4, 4).
    """
    R_e, t_e = _as_pose(R_est, t_est_mm)
    R_g, t_g = _as_pose(R_gt, t_gt_mm)
    K = np.asarray(K, dtype=np.float64)
    syms = np.asarray(symmetries, dtype=np.float64).reshape(-1, 4, 4)
    pts = np.asarray(points_mm, dtype=np.float64)
    # projections are linear in homogeneous form: K (R x + t); combine K into the transforms
    M_e = K @ R_e
    c_e = K @ t_e
    M_s = K[None] @ R_g[None] @ syms[:, :3, :3]
    c_s = (syms[:, :3, 3] @ R_g.T + t_g[None]) @ K.T

    def max_error(idx: np.ndarray, p: np.ndarray) -> np.ndarray:
        h_e = p @ M_e.T + c_e
        uv_e = h_e[:, :2] / h_e[:, 2:3]
        h_s = np.einsum("sij,nj->sni", M_s[idx], p) + c_s[idx, None, :]
        uv_s = h_s[..., :2] / h_s[..., 2:3]
        d = uv_s - uv_e[None]
        return np.sqrt(np.einsum("sni,sni->sn", d, d).max(axis=1))

    # chunk the points so (S, N, 3) temporaries stay small for big meshes
    return _min_over_symmetries_of_max(_chunked(max_error, 20000), pts, len(syms))


def _chunked(
    max_error: Callable[[np.ndarray, np.ndarray], np.ndarray], chunk: int
) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    def wrapped(idx: np.ndarray, p: np.ndarray) -> np.ndarray:
        if len(p) <= chunk:
            return max_error(idx, p)
        return np.max([max_error(idx, p[i : i + chunk]) for i in range(0, len(p), chunk)], axis=0)

    return wrapped


def add(
    R_est: np.ndarray, t_est_mm: np.ndarray, R_gt: np.ndarray, t_gt_mm: np.ndarray, points_mm: np.ndarray
) -> float:
    """ADD in mm (Hinterstoisser et al., ACCV 2012): mean distance of corresponding vertices."""
    R_e, t_e = _as_pose(R_est, t_est_mm)
    R_g, t_g = _as_pose(R_gt, t_gt_mm)
    pts = np.asarray(points_mm, dtype=np.float64)
    return float(np.linalg.norm(pts @ (R_e - R_g).T + (t_e - t_g), axis=1).mean())


def adi(
    R_est: np.ndarray, t_est_mm: np.ndarray, R_gt: np.ndarray, t_gt_mm: np.ndarray, points_mm: np.ndarray
) -> float:
    """ADI / ADD-S in mm: mean distance from each GT-posed vertex to the nearest estimate-posed vertex."""
    R_e, t_e = _as_pose(R_est, t_est_mm)
    R_g, t_g = _as_pose(R_gt, t_gt_mm)
    pts = np.asarray(points_mm, dtype=np.float64)
    dists, _ = cKDTree(pts @ R_e.T + t_e).query(pts @ R_g.T + t_g, k=1)
    return float(np.mean(dists))
