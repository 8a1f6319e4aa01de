"""A training-free registration prior for the coarse stage: FPFH + RANSAC, read as point features.

The paper's coarse matcher starts from pretrained foundation features (DINOv2 in SAM-6D and
WALDO) that already say roughly *where on the object* a pixel lies. Nothing pretrained can be
had here, and the descriptors this project tried instead carry too little of that signal for a
2-core CPU to learn from (``waldo/train/README.md``: plain FPFH nearest neighbour finds the right
region for ~15 % of the points, and 4,000 samples do not teach the matcher more). This module
gives the matcher that "where" signal without any training:

1. Global registration of the observed cloud to the model cloud (Open3D's RANSAC on FPFH
   correspondences, Rusu et al. 2009), on voxel grids of both clouds in normalised units,
   ``runs`` times with different seeds; each run is refined by point-to-plane ICP (0.1 then 0.04
   radius) and scored as the ``fpfh-icp`` baseline scores its hypotheses (ICP fitness x
   (1 - rmse / distance)); the best run is kept. On 100 unseen validation samples the ICP score
   picks better than RANSAC's own fitness (0.52 against 0.48 coarse correspondence accuracy at
   3 runs; ``docs/design-decisions.md``).
2. Every point is described in the model frame under that pose: an observed point p by the
   model coordinates R^T (p - t) it would have, a model point m by its own coordinates m; each
   also by how close it comes to the other cloud under the pose (an observed point far from the
   model is background or a failed prior; a model point far from every observed point is
   occluded or faces away). Coordinates enter as Fourier features (sin / cos at five
   frequencies), so "same place on the object" is a similarity a small MLP can read.

The prior is a feature, not a pose: the network still matches, tokens, hypotheses, sampling and
refinement run as the paper's, and a wrong prior (symmetric look-alikes, heavy occlusion) is one
input among the learnt ones. ``sam6d`` gets the same prior, so the two presets still differ only
in WALDO's extensions. Randomness: Open3D's global generator, seeded per run from ``seed``, on one
thread, so the same input gives the same prior.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from scipy.spatial import cKDTree

from waldo.descriptors import open3d_cloud, open3d_threads, voxel_fpfh
from waldo.errors import ObservationError
from waldo.geometry import invert_rigid
from waldo.identity_cache import IdentityCache
from waldo.types import ObjectModel

__all__ = [
    "FPFH_ICP_REGISTRATION", "NO_PRIOR", "PRIOR_DIM", "REGISTRATIONS", "RegistrationPrior", "RegistrationSettings", "model_reference",
    "best_registration", "pipelined_runs", "point_to_plane_icp", "reference_cloud", "registration_prior", "registration_runs",
    "prior_features",
]

_Guess = TypeVar("_Guess")  # a RANSAC result
_Run = TypeVar("_Run")  # its refinement

#: Fourier frequencies (cycles per radius) of the coordinate features: 0.25 resolves the object's
#: halves, 4 resolves ~0.1 radius, finer than the 0.2-radius coarse correspondence tolerance.
FREQUENCIES = (0.25, 0.5, 1.0, 2.0, 4.0)
#: coordinates (3 x sin/cos x frequencies), closeness to the other cloud, prior-found flag
PRIOR_DIM = 3 * 2 * len(FREQUENCIES) + 2
#: the closeness scale of the features (normalised units; 0.15 = the label threshold)
INLIER_DISTANCE = 0.15
ICP_ITERATIONS = 20
RANSAC_CONFIDENCE = 0.999
MIN_VOXELS = 6


@dataclass(frozen=True)
class RegistrationSettings:
    """How the prior registers the observed cloud to the model; lengths in normalised units
    (object radius = 1).

    voxel: the grid both clouds are downsampled to for FPFH and RANSAC.
    fpfh_radii: FPFH feature radii; the histograms of several radii are concatenated
    (Hellinger-mapped, so nearest-neighbour matching weighs every bin alike).
    inlier_distance: RANSAC's inlier distance and distance pre-check.
    icp_distances: the successive point-to-plane ICP stages refining each RANSAC run; the last
    one also scores the run (fitness x (1 - inlier rmse / distance)).
    icp_voxel: 0: ICP registers the RANSAC grids; > 0: the observed cloud downsampled to this
    voxel against the whole model reference (finer, and dearer).
    ransac_iterations: Open3D's RANSAC iteration cap (confidence 0.999).

    The defaults are the ``compact`` recipe (the descriptor recipe's radii, a 0.04 fine ICP);
    ``FPFH_ICP_REGISTRATION`` is the ``fpfh-icp`` baseline's tuned settings in these units.
    """

    voxel: float = 0.06
    fpfh_radii: tuple[float, ...] = (0.2, 0.4)
    inlier_distance: float = INLIER_DISTANCE
    icp_distances: tuple[float, ...] = (0.1, 0.04)
    icp_voxel: float = 0.0
    ransac_iterations: int = 50_000

    def __post_init__(self) -> None:
        lengths = (self.voxel, self.inlier_distance, *self.fpfh_radii, *self.icp_distances)
        if not self.fpfh_radii or not self.icp_distances or not all(np.isfinite(v) and v > 0 for v in lengths):
            raise ValueError(
                f"RegistrationSettings: voxel, inlier_distance, fpfh_radii and icp_distances must be positive "
                f"(normalised units, radius = 1); got {self}"
            )
        if not np.isfinite(self.icp_voxel) or self.icp_voxel < 0 or self.ransac_iterations < 1:
            raise ValueError(f"RegistrationSettings: icp_voxel must be >= 0 and ransac_iterations >= 1; got {self}")


#: ``waldo.baselines.fpfh_icp``'s defaults (voxel 0.05 diameter, FPFH radius 8 voxels, inlier
#: distance 1.5 voxels, ICP at 3 then 1 voxels on a 0.015-diameter observed cloud) in radius units
FPFH_ICP_REGISTRATION = RegistrationSettings(
    voxel=0.1, fpfh_radii=(0.8,), inlier_distance=0.15, icp_distances=(0.3, 0.1), icp_voxel=0.03
)

#: the named registration recipes ``pipeline.prior_registration`` chooses from
REGISTRATIONS: dict[str, RegistrationSettings] = {"compact": RegistrationSettings(), "fpfh-icp": FPFH_ICP_REGISTRATION}

#: per object and settings: the model side's voxel grid and features, and its normalised reference cloud
_MODEL_CACHE: IdentityCache[tuple[object, object]] = IdentityCache(64)
_REFERENCE_CACHE: IdentityCache[tuple[np.ndarray, np.ndarray]] = IdentityCache(64)
_REFERENCE_CLOUD_CACHE: IdentityCache[object] = IdentityCache(64)


@dataclass(frozen=True)
class RegistrationPrior:
    """A global-registration pose in normalised units: p_obs = R p_model + t.

    found: False when a cloud was too small to register (R, t are then identity / zero and the
    features carry only the flag). fitness: the kept run's score, ICP fitness (share of observed
    voxels within 0.04 radius of the model) x (1 - inlier rmse / 0.04), in [0, 1].
    """

    R: np.ndarray
    t: np.ndarray
    fitness: float
    found: bool


#: no registration (a cloud too small to register, or the prior withheld on purpose): its features
#: are zero and its kernel adds nothing
NO_PRIOR = RegistrationPrior(R=np.eye(3), t=np.zeros(3), fitness=0.0, found=False)


def model_reference(model: ObjectModel) -> tuple[np.ndarray, np.ndarray]:
    """The whole model cloud (every template point) in normalised units, with its normals: the
    registration target, the same array for an object every time it is asked (cached), so
    training (whose model clouds hold only some views) and inference register against the same
    cloud and the model side's features are computed once."""
    def compute() -> tuple[np.ndarray, np.ndarray]:
        pts = (np.asarray(model.points_mm, dtype=np.float64) / model.radius_mm).astype(np.float32)
        return pts, np.asarray(model.normals, dtype=np.float32)

    return _REFERENCE_CACHE.get(model.points_mm, compute)


def _fpfh_cloud(points: np.ndarray, normals: np.ndarray, settings: RegistrationSettings) -> tuple[Any, Any]:
    """The voxel grid of a cloud and its FPFH histograms as an Open3D ``Feature`` (dims x points)."""
    import open3d as o3d

    cloud, hist = voxel_fpfh(points, normals, settings.fpfh_radii, settings.voxel)
    feature = o3d.pipelines.registration.Feature()
    feature.data = hist.T
    return cloud, feature


def _model_side(model_points: np.ndarray, model_normals: np.ndarray, settings: RegistrationSettings) -> tuple[Any, Any]:
    tag = (settings.voxel, settings.fpfh_radii)
    return _MODEL_CACHE.get(model_points, lambda: _fpfh_cloud(model_points, model_normals, settings), tag=tag)


def reference_cloud(model_points: np.ndarray, model_normals: np.ndarray) -> object:
    """The whole reference cloud (``model_reference``'s arrays) as an Open3D cloud with unit normals,
    cached by the identity of ``model_points``: the fine ICP's target."""
    return _REFERENCE_CLOUD_CACHE.get(model_points, lambda: open3d_cloud(model_points, model_normals, unit_normals=True))


def point_to_plane_icp(
    source: Any, target: Any, T: np.ndarray, distances: tuple[float, ...], iterations: int
) -> tuple[np.ndarray, Any]:
    """Successive point-to-plane ICP stages (one per max correspondence distance) from ``T``
    (4x4, source -> target): the final transform and the last stage's Open3D result."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    result = None
    for dist in distances:
        result = reg.registration_icp(
            source, target, dist, T, reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(max_iteration=iterations),
        )
        T = result.transformation
    return np.asarray(T), result


def registration_runs(
    obs_points: np.ndarray,
    obs_normals: np.ndarray,
    model_points: np.ndarray,
    model_normals: np.ndarray,
    runs: int = 3,
    seed: int = 0,
    settings: RegistrationSettings | None = None,
    stop_above: float = 1.0,
    overlap_icp: bool = True,
) -> list[RegistrationPrior]:
    """Every one of ``runs`` FPFH-RANSAC registrations of the observed cloud to the model cloud,
    each refined by ICP and scored (``RegistrationPrior.fitness``), in run order; empty when a
    cloud is too small to register. The runs stop early after the first whose score is above
    ``stop_above`` (scores lie in [0, 1], so the default 1.0 makes every run): the runs made are
    the first ones of the full list, since run ``r``'s seed does not depend on the others.

    obs_points / obs_normals: (No, 3) normalised observation frame (normals towards the camera);
    model_points / model_normals: (Nm, 3) model frame / radius (normals outwards). The model
    side's voxel grid and features are cached by the identity of ``model_points`` (pass the same
    array for the same object). settings: ``RegistrationSettings`` (default: its defaults).
    Run ``r`` seeds Open3D's generator with ``seed * 7919 + r``. overlap_icp: when every run is
    made, run ``r``'s ICP runs in a second thread beside run ``r + 1``'s RANSAC (the same runs, bit
    for bit; False: one after the other, the timing reference).
    """
    s = settings or RegistrationSettings()
    import open3d as o3d

    for name, a in (("obs_points", obs_points), ("obs_normals", obs_normals), ("model_points", model_points), ("model_normals", model_normals)):
        arr = np.asarray(a)
        if arr.ndim != 2 or arr.shape[1] != 3 or not np.isfinite(arr).all():
            raise ObservationError(f"registration_prior: {name} must be finite (N, 3); got shape {arr.shape}")
    if runs < 1:
        raise ValueError(f"registration_prior: runs={runs} must be >= 1")
    reg = o3d.pipelines.registration
    out: list[RegistrationPrior] = []
    with open3d_threads(1):  # Open3D's threaded RANSAC is not reproducible
        obs_cloud, obs_feat = _fpfh_cloud(obs_points, obs_normals, s)
        mdl_cloud, mdl_feat = _model_side(model_points, model_normals, s)
        if len(obs_cloud.points) < MIN_VOXELS or len(mdl_cloud.points) < MIN_VOXELS:
            return out
        if s.icp_voxel > 0:  # a finer observed cloud against the whole reference
            icp_source = open3d_cloud(obs_points, obs_normals, s.icp_voxel)
            icp_target = reference_cloud(model_points, model_normals)
        else:
            icp_source, icp_target = obs_cloud, mdl_cloud
        checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(s.inlier_distance)]

        def refine(T0: np.ndarray) -> RegistrationPrior:
            T, icp = point_to_plane_icp(icp_source, icp_target, T0, s.icp_distances, ICP_ITERATIONS)
            score = float(icp.fitness) * max(0.0, 1.0 - float(icp.inlier_rmse) / s.icp_distances[-1])
            # T maps observation -> model; inverted to the convention used everywhere: p_obs = R p_model + t
            R, t = invert_rigid(T[:3, :3], T[:3, 3])
            return RegistrationPrior(R=R, t=t, fitness=score, found=True)

        def ransac(run: int) -> np.ndarray:
            o3d.utility.random.seed(int(seed * 7919 + run) % (2**31 - 1))
            res = reg.registration_ransac_based_on_feature_matching(
                obs_cloud, mdl_cloud, obs_feat, mdl_feat, False, s.inlier_distance,
                reg.TransformationEstimationPointToPoint(False), 3, checkers,
                reg.RANSACConvergenceCriteria(s.ransac_iterations, RANSAC_CONFIDENCE),
            )
            return np.asarray(res.transformation)

        if stop_above >= 1.0:  # every run is made
            return pipelined_runs(ransac, refine, runs, overlap_icp)
        for run in range(runs):  # with a stop, each run's score decides whether the next one runs
            out.append(refine(ransac(run)))
            if out[-1].fitness > stop_above:  # confident enough: the later runs would rarely beat it
                break
    return out


def pipelined_runs(
    ransac: Callable[[int], _Guess], refine: Callable[[_Guess], _Run], runs: int, overlap: bool = True
) -> list[_Run]:
    """``[refine(ransac(r)) for r in range(runs)]``; with ``overlap``, run r's ``refine`` goes to a
    second thread while run r + 1's ``ransac`` draws. ``refine`` (ICP: deterministic, no random
    draws; Open3D releases the GIL) must not touch Open3D's global generator, which ``ransac`` alone
    reads, always from this thread and in run order: so the runs are the serial loop's bit for bit.
    The registration prior's runs and fpfh-icp's hypotheses both go through here."""
    if not overlap:
        return [refine(ransac(run)) for run in range(runs)]
    with ThreadPoolExecutor(max_workers=1) as icp_pool:
        jobs = [icp_pool.submit(refine, ransac(run)) for run in range(runs)]  # ransac(run) here, in order
        return [job.result() for job in jobs]


def best_registration(runs: list[RegistrationPrior]) -> RegistrationPrior:
    """The run with the highest score (the first of equals), or ``NO_PRIOR`` when there is none or
    its score is 0 (no observed point within the last ICP distance)."""
    best = None
    for run in runs:
        if best is None or run.fitness > best.fitness:
            best = run
    return NO_PRIOR if best is None or best.fitness <= 0.0 else best


def registration_prior(
    obs_points: np.ndarray,
    obs_normals: np.ndarray,
    model_points: np.ndarray,
    model_normals: np.ndarray,
    runs: int = 3,
    seed: int = 0,
    settings: RegistrationSettings | None = None,
    stop_above: float = 1.0,
) -> RegistrationPrior:
    """The best of ``runs`` FPFH-RANSAC registrations of the observed cloud to the model cloud:
    ``best_registration`` of ``registration_runs`` (same arguments)."""
    return best_registration(
        registration_runs(obs_points, obs_normals, model_points, model_normals, runs, seed, settings, stop_above)
    )


def _fourier(x: np.ndarray) -> np.ndarray:
    ang = 2.0 * np.pi * x[:, :, None] * np.asarray(FREQUENCIES)[None, None]  # (N, 3, F)
    return np.concatenate([np.sin(ang), np.cos(ang)], axis=2).reshape(len(x), -1)


def prior_features(
    prior: RegistrationPrior, points: np.ndarray, side: str, other_points: np.ndarray | cKDTree
) -> np.ndarray:
    """(N, PRIOR_DIM) float32 features of ``points`` on ``side`` ("obs" or "model").

    obs: points in the normalised observation frame, described by R^T (p - t) and their
    distance to ``other_points`` (the model cloud, model frame); model: points in the model frame,
    described by themselves and the distance of R m + t to ``other_points`` (the observed cloud).
    ``other_points`` may be a prebuilt ``cKDTree`` of that cloud.
    Closeness is exp(-(d / 0.15)^2). Without a prior every feature is 0, the flag too.
    """
    pts = np.asarray(points, dtype=np.float64)
    n = len(pts)
    if not prior.found:
        return np.zeros((n, PRIOR_DIM), dtype=np.float32)
    if side == "obs":
        coords = query = (pts - prior.t) @ prior.R  # rows of R^T (p - t)
    elif side == "model":
        coords, query = pts, pts @ prior.R.T + prior.t
    else:
        raise ValueError(f"prior_features: side={side!r}; expected 'obs' or 'model'")
    tree = other_points if isinstance(other_points, cKDTree) else cKDTree(np.asarray(other_points, dtype=np.float64))
    d, _ = tree.query(query, k=1)
    close = np.exp(-((d / INLIER_DISTANCE) ** 2))
    out = np.concatenate([_fourier(coords), close[:, None], np.ones((n, 1))], axis=1)
    return out.astype(np.float32)
