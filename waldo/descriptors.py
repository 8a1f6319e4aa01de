"""Training-free geometric point descriptors (FPFH) fed into the point embedding.

The paper's point features come from a pretrained foundation backbone (DINOv2 / ViT-B), which
cannot be had here: the backbone learns from scratch on simulator data. A descriptor that needs
no training gives the matcher a rotation-invariant local-shape signal from step 0, beside the
learnt image features (issue 12). FPFH (Rusu et al., ICRA 2009) through Open3D:

* computed in normalised units (points / object radius), so one radius serves every object size;
* on a voxel-grid downsampling of each cloud (``VOXEL``), with every neighbour inside the radius
  (no ``max_nn`` cap): the observed cloud (2048 points on the visible surface) and the model
  cloud (all template points) have different densities, which the grid evens out, and a capped
  neighbour count would shrink the effective radius of the denser one. Every point takes the
  descriptor of its nearest grid point;
* several radii concatenated (``radii``), each bin divided by 100 and square-rooted, so in [0, sqrt 2]
  (Hellinger mapping: histogram distances become Euclidean ones, which a linear layer reads well);
* normals must be oriented consistently on both sides: observed normals point towards the
  camera, model normals outwards, which agree on every visible surface.

The model side is fixed per object, so ``model_descriptors`` caches it (a bounded LRU keyed by the
points array's identity), and inference and training index that one array.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import numpy as np

from waldo.errors import ObservationError
from waldo.identity_cache import IdentityCache
from waldo.types import ObjectModel

__all__ = [
    "FPFH_BINS", "descriptor_dim", "fitted_normals", "fpfh_descriptors", "model_descriptors", "open3d_cloud", "open3d_threads",
    "voxel_fpfh",
]

FPFH_BINS = 33
#: Voxel size of the cloud the histograms are computed on (normalised units: 1 = object radius).
VOXEL = 0.06

_MODEL_CACHE: IdentityCache[np.ndarray] = IdentityCache(128)


@contextlib.contextmanager
def open3d_threads(n: int | None) -> Iterator[None]:
    """Run the block with Open3D limited to ``n`` threads (None: unchanged), restoring the previous
    limit after: data workers, the trainer and sweep workers share the cores."""
    import open3d as o3d

    previous = o3d.utility.get_max_threads()
    if n is not None:
        o3d.utility.set_max_threads(n)
    try:
        yield
    finally:
        if n is not None:
            o3d.utility.set_max_threads(previous)


def descriptor_dim(radii: tuple[float, ...]) -> int:
    """Width of the descriptor for ``radii`` (0 when descriptors are off)."""
    return FPFH_BINS * len(radii)


def fpfh_descriptors(
    points: np.ndarray, normals: np.ndarray, radii: tuple[float, ...], voxel: float = VOXEL
) -> np.ndarray:
    """(N, 33 * len(radii)) float32 FPFH descriptors of points (N, 3) with normals (N, 3).

    ``points`` in normalised units (``radii`` and ``voxel`` in the same units). The histograms are
    computed on a ``voxel``-grid downsampling of the cloud (a few hundred points: cheap, and the
    same sampling density on the observed and the model side) and each point takes the
    descriptor of its nearest voxel point. Open3D runs single-threaded (``open3d_threads``).
    """
    pts = np.asarray(points, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or nrm.shape != pts.shape:
        raise ObservationError(f"fpfh_descriptors needs points and normals of shape (N, 3); got {pts.shape} and {nrm.shape}")
    if not radii:
        return np.zeros((len(pts), 0), dtype=np.float32)
    if not (np.isfinite(pts).all() and np.isfinite(nrm).all()):
        raise ObservationError("fpfh_descriptors got non-finite points or normals; filter NaN depth before describing")
    from scipy.spatial import cKDTree

    cloud, hist = voxel_fpfh(pts, nrm, radii, voxel)
    desc = hist.astype(np.float32)
    if voxel > 0:
        _, nearest = cKDTree(np.asarray(cloud.points)).query(pts, k=1)
        desc = desc[nearest]
    return desc


def open3d_cloud(points: np.ndarray, normals: np.ndarray, voxel: float = 0.0, unit_normals: bool = False) -> Any:
    """An Open3D ``PointCloud`` of (N, 3) points and normals; downsampled to a ``voxel`` grid when
    > 0, its averaged normals then rescaled to unit length (FPFH and point-to-plane ICP want them).
    ``unit_normals``: rescale the normals of an un-downsampled cloud too."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64))
    cloud.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    if voxel > 0:
        cloud = cloud.voxel_down_sample(float(voxel))
    if voxel > 0 or unit_normals:
        cloud.normalize_normals()
    return cloud


def voxel_fpfh(
    points: np.ndarray, normals: np.ndarray, radii: tuple[float, ...], voxel: float = VOXEL
) -> tuple[Any, np.ndarray]:
    """The ``voxel``-grid downsampling of a cloud (an Open3D ``PointCloud`` with unit normals;
    the cloud itself for ``voxel`` 0) and its Hellinger-mapped FPFH histograms, (M, 33 * len(radii))
    float64, one row per grid point: what ``fpfh_descriptors`` spreads to every point and what the
    registration prior (``waldo.prior``) matches. Open3D runs single-threaded."""
    import open3d as o3d  # heavy import, only where descriptors are used

    cloud = open3d_cloud(points, normals, voxel)
    feats = []
    with open3d_threads(1):
        for r in radii:
            f = o3d.pipelines.registration.compute_fpfh_feature(cloud, o3d.geometry.KDTreeSearchParamRadius(radius=float(r)))
            # (N, 33): Open3D's three 11-bin angle histograms, each summing to 200 (own + neighbours' SPFH)
            feats.append(np.asarray(f.data, dtype=np.float64).T)
    return cloud, np.sqrt(np.clip(np.concatenate(feats, axis=1), 0.0, None) / 100.0)


def model_descriptors(model: ObjectModel, radii: tuple[float, ...]) -> np.ndarray:
    """(N, D) descriptors of every point of ``model.points_mm`` (normalised by its radius), cached."""
    # the array is held by the cache: its id stays unique while the entry lives
    return _MODEL_CACHE.get(
        model.points_mm, lambda: fpfh_descriptors(model.points_mm / model.radius_mm, model.normals, tuple(radii)),
        tag=tuple(radii),
    )


def fitted_normals(points: np.ndarray, viewpoint: np.ndarray, radius: float, max_neighbours: int = 30) -> np.ndarray:
    """(N, 3) float32 unit normals of a cloud from a plane fitted to each point's neighbours (Open3D:
    at most ``max_neighbours`` within ``radius``, the same units as ``points``), oriented towards
    ``viewpoint`` (3,), the camera. Smoother than one-pixel differences of a noisy depth map."""
    import open3d as o3d

    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
        raise ObservationError(f"fitted_normals needs finite points of shape (N, 3); got {pts.shape}")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    with open3d_threads(1):
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=int(max_neighbours)))
    normals = np.asarray(cloud.normals)
    away = ((pts - np.asarray(viewpoint, dtype=np.float64)) * normals).sum(axis=1) > 0
    normals[away] *= -1.0
    return normals.astype(np.float32)
