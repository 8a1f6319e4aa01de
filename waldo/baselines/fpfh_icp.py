"""``fpfh-icp``: the classical, training-free CPU baseline (FPFH + RANSAC + point-to-plane ICP).

What a robotics user without a GPU reaches for today (Rusu et al., ICRA 2009 for FPFH; Open3D's
global-registration pipeline). It runs on exactly WALDO's inputs: the observation points are
``waldo.observation.process_observation``'s (masked valid depth, back-projected, radius-filtered
around the robust centre) and the model points are ``ObjectModel.points_mm`` / ``normals``
(the templates' visible surfaces, model frame, mm).

Pipeline per instance, all lengths scaled by the object diameter so one setting fits every object:

1. Voxel-downsample both clouds at ``voxel = voxel_frac * diameter``; observation normals come
   from the depth map (oriented towards the camera), model normals from the templates (outward),
   so both point out of the surface as FPFH's Darboux frame expects.
2. FPFH on both (feature radius ``feature_radius_vox`` voxels).
3. RANSAC on feature correspondences (observation -> model, 3-point Kabsch samples, edge-length
   and distance pre-checks, ``ransac_max_iterations`` / ``ransac_confidence``), once per hypothesis
   with its own seed.
4. Point-to-plane ICP from each RANSAC pose, coarse then fine (``icp_distances_vox``), observation
   at ``icp_voxel_frac`` resolution against the full model cloud.
5. Score = ICP fitness (fraction of observation points within the fine ICP distance of the model)
   times ``1 - inlier_rmse / distance``: high when most of what is seen lies on the model surface
   and close to it. Hypotheses are returned best first.

``NoEstimate`` (with the reason) for an empty mask, a mask without valid depth, fewer than
``min_points`` downsampled points, or when no hypothesis scores above 0. Malformed input raises
``ObservationError`` / ``ModelError``.

Limits, as for any registration-only method: no visibility reasoning (the model's hidden side
can "explain" the observation), and near-symmetric shapes (a mug without its handle in view)
flip between their look-alike poses.

Settings and how they were chosen: see ``FpfhIcpSettings``.
Randomness: Open3D's RANSAC draws from Open3D's global generator; each call seeds it from
``settings.seed`` and the hypothesis index (``o3d.utility.random.seed``), runs Open3D on one
thread (its threaded RANSAC is not reproducible), and the observation subsampling uses a numpy
Generator from the same seed, so the same input gives the same output.
"""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from waldo.descriptors import open3d_threads
from waldo.errors import ModelError, ObservationError
from waldo.observation import process_observation
from waldo.prior import pipelined_runs
from waldo.types import NoEstimate, ObjectModel, Observation, PoseEstimate

__all__ = ["FpfhIcpSettings", "FpfhIcpEstimator"]

_log = logging.getLogger(__name__)
_reg = o3d.pipelines.registration


@dataclass(frozen=True)
class FpfhIcpSettings:
    """Knobs of the ``fpfh-icp`` baseline; lengths are fractions of the object diameter or voxels.

    How the defaults were chosen: on the validation split (objects 301-309, never trained on or
    published), one knob at a time around the starting settings below, 200 occlusion targets (20 per
    decile, ``waldo-bench scenes --split val --out runs/val_tune --deciles all --count 20 --seed
    4242``), paired UAR difference to the starting point with a 95 % stratified bootstrap interval; a
    knob changes only when that interval lies above 0 (``python -m bench.probes.val_tuning --dataset
    runs/val_tune --grid fpfh-icp``, docs/design-decisions.md "Validation tuning of fpfh-icp and the
    prior"):

    * 8 hypotheses (from 5): +0.039 [+0.018, +0.063] (low-5 deciles +0.049 [+0.016, +0.089]) at
      2.2x the latency (median 0.38 s against 0.18 s); 3 hypotheses -0.031 [-0.052, -0.011].
    * voxel 0.05 x diameter: 0.04 +0.008 [-0.036, +0.053], 0.065 -0.051 [-0.099, -0.003].
    * FPFH radius 8 voxels: 6 -0.021 [-0.054, +0.012], 10 +0.007 [-0.018, +0.033].
    * ICP in two stages, 3 then 1 voxels: (2, 1) -0.002 [-0.013, +0.009], (4, 1.5) -0.007
      [-0.017, +0.001].

    The starting settings came from a one-knob sweep around Open3D's tutorial settings on rendered
    partial views of five YCB objects, three of them test-split objects; RANSAC at 50k iterations
    and confidence 0.999, the 1.5-voxel inlier distance, no mutual filter and the depth-map normals
    averaged per voxel were kept from it untested on validation.

    voxel_frac: downsampling voxel for features and RANSAC, x diameter.
    feature_radius_vox: FPFH feature radius, in voxels.
    ransac_distance_vox: RANSAC inlier distance, in voxels.
    ransac_max_iterations / ransac_confidence: Open3D's RANSAC convergence criteria.
    edge_length_check: Open3D's edge-length pre-check ratio (0.9 = sides of a sample triangle
    must agree within 10 %).
    mutual_filter: keep only mutual nearest-neighbour feature matches.
    icp_voxel_frac: observation downsampling for ICP, x diameter.
    icp_distances_vox: max correspondence distances of the successive ICP stages, in voxels.
    icp_max_iterations: per ICP stage.
    n_hypotheses: independent RANSAC runs (each with its own seed), each refined, ranked by score.
    max_observation_points / radius_filter_scale: passed to ``process_observation``.
    min_points: fewer downsampled observation points than this yields a NoEstimate.
    single_thread: run Open3D on one thread during ``estimate`` (its multi-threaded RANSAC is not
    bit-reproducible even with a fixed seed); the previous thread limit is restored afterwards.
    seed: base seed of the Open3D and numpy generators.
    """

    voxel_frac: float = 0.05
    feature_radius_vox: float = 8.0
    ransac_distance_vox: float = 1.5
    ransac_max_iterations: int = 50_000
    ransac_confidence: float = 0.999
    edge_length_check: float = 0.9
    mutual_filter: bool = False
    icp_voxel_frac: float = 0.015
    icp_distances_vox: tuple[float, ...] = (3.0, 1.0)
    icp_max_iterations: int = 30
    n_hypotheses: int = 8
    max_observation_points: int = 4096
    radius_filter_scale: float = 1.2
    min_points: int = 10
    single_thread: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        positive = {
            "voxel_frac": self.voxel_frac,
            "feature_radius_vox": self.feature_radius_vox,
            "ransac_distance_vox": self.ransac_distance_vox,
            "icp_voxel_frac": self.icp_voxel_frac,
            "radius_filter_scale": self.radius_filter_scale,
        }
        for name, value in positive.items():
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"FpfhIcpSettings.{name}={value} must be a positive number")
        if self.ransac_max_iterations < 1 or self.icp_max_iterations < 1 or self.n_hypotheses < 1:
            raise ValueError("FpfhIcpSettings: ransac_max_iterations, icp_max_iterations and n_hypotheses must be >= 1")
        if not 0.0 < self.ransac_confidence < 1.0:
            raise ValueError(f"FpfhIcpSettings.ransac_confidence={self.ransac_confidence} must be in (0, 1)")
        if not 0.0 < self.edge_length_check <= 1.0:
            raise ValueError(f"FpfhIcpSettings.edge_length_check={self.edge_length_check} must be in (0, 1]")
        if not self.icp_distances_vox or any(d <= 0 for d in self.icp_distances_vox):
            raise ValueError(f"FpfhIcpSettings.icp_distances_vox={self.icp_distances_vox} must be positive voxel counts")
        if self.seed < 0:
            raise ValueError(f"FpfhIcpSettings.seed={self.seed} must be >= 0 (numpy and Open3D seeds)")
        if self.min_points < 3:
            raise ValueError(f"FpfhIcpSettings.min_points={self.min_points} must be >= 3 (RANSAC samples 3 points)")


def _cloud(points_mm: np.ndarray, normals: np.ndarray) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.asarray(points_mm, dtype=np.float64))
    cloud.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return cloud


def _downsample(cloud: o3d.geometry.PointCloud, voxel_mm: float) -> o3d.geometry.PointCloud:
    down = cloud.voxel_down_sample(voxel_mm)
    down.normalize_normals()  # voxel averaging shortens normals; FPFH and point-to-plane want unit ones
    return down


def _fpfh(cloud: o3d.geometry.PointCloud, radius_mm: float) -> o3d.pipelines.registration.Feature:
    return _reg.compute_fpfh_feature(cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=radius_mm, max_nn=100))


def _validate_model(model: ObjectModel) -> None:
    points = np.asarray(model.points_mm)
    normals = np.asarray(model.normals)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ModelError(f"object {model.obj_id}: points_mm must be a non-empty (N, 3) array, got {points.shape}")
    if normals.shape != points.shape:
        raise ModelError(f"object {model.obj_id}: normals {normals.shape} must match points_mm {points.shape}")
    if not np.all(np.isfinite(points)) or not np.all(np.isfinite(normals)):
        raise ModelError(f"object {model.obj_id}: points_mm / normals contain NaN or inf; rebuild the object model")
    if not np.isfinite(model.diameter_mm) or model.diameter_mm <= 0:
        raise ModelError(f"object {model.obj_id}: diameter_mm={model.diameter_mm} must be positive (mm)")


class FpfhIcpEstimator:
    """Classical baseline: FPFH + RANSAC global registration + point-to-plane ICP (Open3D, CPU).

    Implements ``waldo.types.Estimator`` under the name ``"fpfh-icp"``. Needs no training and no
    templates beyond ``ObjectModel.points_mm`` / ``normals``. Model-side clouds and features are
    cached per object (keyed by ``obj_id`` and a digest of the points, normals and diameter)
    since they do not depend on the scene. overlap: each hypothesis's ICP runs in a thread beside
    the next one's RANSAC (the same estimates bit for bit; False: one after the other).
    """

    name = "fpfh-icp"

    def __init__(self, settings: FpfhIcpSettings | None = None, overlap: bool = True) -> None:
        self.settings = settings or FpfhIcpSettings()
        self.overlap = overlap
        self._model_cache: dict[tuple[int, str], tuple] = {}

    def _model_clouds(self, model: ObjectModel) -> tuple:
        """(voxel-downsampled model cloud, its FPFH, full-resolution model cloud) for ``model``."""
        digest = hashlib.blake2b(digest_size=16)  # content key: cheap (~50 kB) and safe for edited models
        for array in (model.points_mm, model.normals, np.float64(model.diameter_mm)):
            digest.update(np.ascontiguousarray(array).tobytes())
        key = (model.obj_id, digest.hexdigest())
        if key not in self._model_cache:
            s = self.settings
            voxel = s.voxel_frac * model.diameter_mm
            full = _cloud(model.points_mm, model.normals)
            full.normalize_normals()
            down = _downsample(full, voxel)
            feat = _fpfh(down, s.feature_radius_vox * voxel)
            if len(self._model_cache) > 64:  # bound memory over long runs with many objects
                self._model_cache.clear()
            self._model_cache[key] = (down, feat, full)
        return self._model_cache[key]

    def estimate(self, observation: Observation, model: ObjectModel) -> list[PoseEstimate] | NoEstimate:
        """Ranked poses (model -> OpenCV camera, mm), best first, or NoEstimate with the reason."""
        # Open3D warns on stdout (e.g. its mutual-filter fallback) on many calls; keep errors only.
        threads = 1 if self.settings.single_thread else None
        with open3d_threads(threads), o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            return self._estimate(observation, model)

    def _estimate(self, observation: Observation, model: ObjectModel) -> list[PoseEstimate] | NoEstimate:
        s = self.settings
        t_start = time.perf_counter()
        if observation.obj_id != model.obj_id:
            raise ObservationError(
                f"observation is of obj_id={observation.obj_id} but the model is obj_id={model.obj_id}; "
                "pass the object model that matches the observation"
            )
        _validate_model(model)
        rng = np.random.default_rng(s.seed)
        processed = process_observation(
            observation,
            model.radius_mm,
            rng,
            max_points=s.max_observation_points,
            radius_filter_scale=s.radius_filter_scale,
        )
        timings: dict[str, float] = {}
        if isinstance(processed, str):
            timings["total"] = time.perf_counter() - t_start
            return NoEstimate(model.obj_id, processed, timings)
        voxel = s.voxel_frac * model.diameter_mm
        obs_full = _cloud(processed.points_mm, processed.normals)
        obs_down = _downsample(obs_full, voxel)
        if len(obs_down.points) < s.min_points:
            timings["total"] = time.perf_counter() - t_start
            return NoEstimate(
                model.obj_id,
                f"only {len(obs_down.points)} observation points after {voxel:.1f} mm voxels (need {s.min_points})",
                timings,
            )
        obs_icp = _downsample(obs_full, s.icp_voxel_frac * model.diameter_mm)
        timings["preprocess"] = time.perf_counter() - t_start

        t0 = time.perf_counter()
        model_down, model_feat, model_full = self._model_clouds(model)
        obs_feat = _fpfh(obs_down, s.feature_radius_vox * voxel)
        timings["features"] = time.perf_counter() - t0

        ransac_distance = s.ransac_distance_vox * voxel
        checkers = [
            _reg.CorrespondenceCheckerBasedOnEdgeLength(s.edge_length_check),
            _reg.CorrespondenceCheckerBasedOnDistance(ransac_distance),
        ]
        criteria = _reg.RANSACConvergenceCriteria(s.ransac_max_iterations, s.ransac_confidence)
        icp_criteria = _reg.ICPConvergenceCriteria(max_iteration=s.icp_max_iterations)
        point_to_plane = _reg.TransformationEstimationPointToPlane()
        fine_distance = s.icp_distances_vox[-1] * voxel

        def refine(T_obj_cam: np.ndarray) -> tuple[float, np.ndarray, float]:
            t0 = time.perf_counter()
            for distance_vox in s.icp_distances_vox:
                result = _reg.registration_icp(
                    obs_icp, model_full, distance_vox * voxel, T_obj_cam, point_to_plane, icp_criteria
                )
                T_obj_cam = np.asarray(result.transformation)
            score = float(result.fitness) * max(0.0, 1.0 - float(result.inlier_rmse) / fine_distance)
            return score, T_obj_cam.copy(), time.perf_counter() - t0

        def ransac(h: int) -> np.ndarray:
            t0 = time.perf_counter()
            # Open3D takes a C int: fold (seed, hypothesis) into [0, 2^31 - 1)
            o3d.utility.random.seed((int(s.seed) * 1000 + h) % (2**31 - 1))
            # source = observation, target = model: the result maps camera points into the model frame.
            coarse = _reg.registration_ransac_based_on_feature_matching(
                obs_down, model_down, obs_feat, model_feat, s.mutual_filter, ransac_distance,
                _reg.TransformationEstimationPointToPoint(False), 3, checkers, criteria,
            )
            timings["ransac"] += time.perf_counter() - t0
            return np.asarray(coarse.transformation)

        timings["ransac"] = 0.0
        # with ``overlap``, hypothesis h's ICP runs beside hypothesis h + 1's RANSAC, the same
        # hypotheses bit for bit (waldo.prior.pipelined_runs, as the registration prior's runs)
        runs = pipelined_runs(ransac, refine, s.n_hypotheses, self.overlap)
        timings["icp"] = sum(r[2] for r in runs)  # summed over hypotheses; overlapped with RANSAC when overlap is on
        hypotheses: list[tuple[float, np.ndarray]] = [(score, T) for score, T, _ in runs]

        timings["total"] = time.perf_counter() - t_start
        hypotheses.sort(key=lambda item: -item[0])
        if hypotheses[0][0] <= 0.0:  # RANSAC found nothing ICP could attach to the surface
            return NoEstimate(
                model.obj_id, "no hypothesis puts any observation point within the ICP distance of the model", timings
            )
        estimates = []
        for score, T_obj_cam in hypotheses:
            R_obj_cam = T_obj_cam[:3, :3]
            # invert the rigid transform: model -> camera
            R_cam_obj = R_obj_cam.T
            t_cam_obj = -R_cam_obj @ T_obj_cam[:3, 3]
            estimates.append(PoseEstimate(R_cam_obj.copy(), t_cam_obj.copy(), score, model.obj_id, dict(timings)))
        return estimates
