"""A method-agnostic verification stage: any estimator's candidates re-ranked by waldo's score.

A benchmark compares methods fairly only when every method gets the same candidate budget and
the same verification. ``waldo``'s presets rank their candidate poses by Eq. 3 times the squared
depth consistency (``pipeline.fit_score="eq3_depth"``), while ``fpfh-icp`` ranks its RANSAC+ICP
runs by ICP fitness alone. ``VerifiedEstimator`` wraps any ``waldo.types.Estimator`` (built-in or
a user's plug-in) and gives it waldo's verification:

1. the base estimator runs as usual; a ``NoEstimate`` passes through unchanged;
2. its first ``VerifySettings.budget`` hypotheses (best first by the base's own ranking) are kept:
   the **candidate budget**, 9 by default. ``tasks.methods.build_estimator`` builds
   ``fpfh-icp+verify`` with ``n_hypotheses = budget`` (9 RANSAC+ICP runs, each with its own seed),
   so the classical baseline is verified over as many candidates as the budget allows; a method
   that returns fewer is verified over all of them (the ``waldo`` preset returns its K = 3
   hypotheses, ``sam6d`` its one, so for them the stage re-scores what they already ranked by
   the same score: ``waldo+verify`` returns ``waldo``'s poses and scores);
3. with ``VerifySettings.icp``, each is refined by point-to-plane ICP on the observed depth
   (``waldo.depth_refinement.icp_refine``, the ``waldo-icp`` preset's refinement);
4. each is scored by ``waldo.verification.PoseFit``: Eq. 3 over the observed points against the
   whole model cloud (``ObjectModel.points_mm``), times the squared depth consistency, the one
   implementation waldo's pipeline ranks by. The observed points are waldo's:
   ``waldo.observation.process_observation`` then ``waldo.matching.observed_cloud`` (the preset's
   ``observed_points``, ``radius_filter_scale``), drawn from the generator waldo seeds with
   (seed, scene, image, object); so ``waldo+verify`` at waldo's seed scores waldo's candidates on
   the very points waldo scored them on, and the returned score is on waldo's scale (Eq. 3 in units
   of the object radius);
5. the candidates are returned re-ranked, best first (ties keep the base's order), each
   ``PoseEstimate.score`` being its verification score. The first carries the base's timings plus
   ``verification`` (seconds spent here) and a ``total`` that includes it.

Deterministic: nothing is drawn but from the seeded generator, and ICP draws nothing at random.
If waldo's observation processing finds no point the base could have used (an empty mask after
its radius filter), the base's candidates are returned in its own order, truncated to the budget.
Simulator-free (numpy, scipy, torch for Eq. 3, Open3D only for the ICP variant).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from waldo.config import preset
from waldo.matching import observed_cloud
from waldo.observation import process_observation
from waldo.prior import model_reference
from waldo.types import NoEstimate, ObjectModel, Observation, PoseEstimate
from waldo.verification import PoseFit, consistency_tolerance_mm

__all__ = ["DEFAULT_BUDGET", "VerifySettings", "VerifiedEstimator"]

#: The candidate budget every verified method gets by default.
DEFAULT_BUDGET = 9


@dataclass(frozen=True)
class VerifySettings:
    """Settings of the verification stage.

    budget: how many of the base estimator's hypotheses are verified (its first ones, best first
    by its own ranking); a count >= 1. The rest are dropped.
    icp: refine each kept hypothesis by point-to-plane ICP of the observed depth points onto the
    whole model cloud before scoring (``waldo.depth_refinement.icp_refine``: stages at 0.3 then
    0.1 object radii); the refined poses are returned.
    seed: seed of waldo's observed-point subsampling, combined with (scene, image, object) as
    ``WaldoEstimator`` does; with waldo's seed the verifier scores on waldo's own points.
    """

    budget: int = DEFAULT_BUDGET
    icp: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.budget, bool) or not isinstance(self.budget, int | np.integer) or self.budget < 1:
            raise ValueError(f"VerifySettings.budget={self.budget!r} must be a whole number of hypotheses >= 1")
        if not isinstance(self.icp, bool | np.bool_):
            raise ValueError(f"VerifySettings.icp={self.icp!r} must be True or False")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer) or self.seed < 0:
            raise ValueError(f"VerifySettings.seed={self.seed!r} must be a whole number >= 0")


def _candidates(result: Sequence[Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """(H, 3, 3), (H, 3) float64 poses of a list of PoseEstimates; None when one is not a finite
    pose of those shapes (left to the caller's checks, which name the problem)."""
    try:
        R = np.stack([np.asarray(e.R_cam_obj, dtype=np.float64) for e in result])
        t = np.stack([np.asarray(e.t_cam_obj_mm, dtype=np.float64).reshape(-1) for e in result])
    except (AttributeError, TypeError, ValueError):
        return None
    if R.shape[1:] != (3, 3) or t.shape[1:] != (3,) or not (np.isfinite(R).all() and np.isfinite(t).all()):
        return None
    return R, t


class VerifiedEstimator:
    """``base``'s hypotheses re-ranked by waldo's verification (see the module docstring).

    base: any ``waldo.types.Estimator``. settings: ``VerifySettings`` (default: budget 9, no ICP).
    name: the method's name (default ``<base.name>+verify``, ``+verify-icp`` with ICP).
    ``config``, ``weights_description`` and ``last_diagnostics`` are the base's, where it has them.
    """

    def __init__(self, base: Any, settings: VerifySettings | None = None, name: str | None = None) -> None:
        if not callable(getattr(base, "estimate", None)):
            raise TypeError(f"VerifiedEstimator: base {base!r} has no estimate(observation, model) method")
        self.base = base
        self.settings = settings or VerifySettings()
        suffix = "+verify-icp" if self.settings.icp else "+verify"
        self.name = name or f"{getattr(base, 'name', type(base).__name__)}{suffix}"
        p = preset("waldo")
        self._observed_points = p.pipeline.observed_points
        self._radius_filter_scale = p.pipeline.radius_filter_scale
        self._crop_size = p.backbone.image_size
        self._trees: dict[int, tuple[np.ndarray, cKDTree]] = {}

    def __getattr__(self, attr: str) -> Any:
        # only these pass through; __dict__ is read directly so unpickling (no base yet) stays safe
        if attr in ("config", "weights_description", "last_diagnostics"):
            base = self.__dict__.get("base")
            if base is not None:
                return getattr(base, attr)
        raise AttributeError(attr)

    def _tree(self, ref_pts: np.ndarray) -> cKDTree:
        """A k-d tree of the model's reference cloud, cached (``model_reference`` returns the same
        array for an object every time; it is kept here, so its id is not reused)."""
        hit = self._trees.get(id(ref_pts))
        if hit is None or hit[0] is not ref_pts:
            if len(self._trees) > 64:  # bound memory over long runs with many objects
                self._trees.clear()
            hit = (ref_pts, cKDTree(ref_pts.astype(np.float64)))
            self._trees[id(ref_pts)] = hit
        return hit[1]

    def estimate(self, observation: Observation, model: ObjectModel) -> list[PoseEstimate] | NoEstimate:
        """The base's first ``budget`` hypotheses, (ICP-refined and) re-ranked by Eq. 3 x squared
        depth consistency, best first; the base's ``NoEstimate`` unchanged."""
        t_call = time.perf_counter()
        result: Any = self.base.estimate(observation, model)  # a plug-in may return anything: checked below
        t_base = time.perf_counter() - t_call
        if isinstance(result, NoEstimate) or not isinstance(result, list | tuple) or not result:
            return result  # type: ignore[return-value]  # passed on as given, for the caller's checks to name
        kept = list(result)[: self.settings.budget]
        poses = _candidates(kept)
        if poses is None:  # not poses: returned as given, for the caller's checks to name
            return result  # type: ignore[return-value]
        t0 = time.perf_counter()
        base_timings = dict(getattr(kept[0], "timings_s", None) or {})
        with torch.inference_mode():
            ranked = self._rerank(observation, model, kept, *poses)
        verification_s = time.perf_counter() - t0
        base_total = base_timings.get("total")
        if base_total is None:  # the base's own time, its one-off model preparation excluded
            base_total = t_base - float(base_timings.get("model_preparation", 0.0))
        timings = {**base_timings, "verification": verification_s, "total": float(base_total) + verification_s}
        first = ranked[0]
        ranked[0] = PoseEstimate(first.R_cam_obj, first.t_cam_obj_mm, first.score, first.obj_id, timings)
        return ranked

    def _rerank(
        self, observation: Observation, model: ObjectModel, kept: list[PoseEstimate], R_mm: np.ndarray, t_mm: np.ndarray
    ) -> list[PoseEstimate]:
        obj_id = int(getattr(kept[0], "obj_id", observation.obj_id))
        rng = np.random.default_rng([self.settings.seed, observation.scene_id, observation.im_id, observation.obj_id])
        processed = process_observation(
            observation, model.radius_mm, rng, self._crop_size, radius_filter_scale=self._radius_filter_scale
        )
        if isinstance(processed, str):  # nothing to verify on: the base's ranking, truncated
            return [PoseEstimate(R_mm[k], t_mm[k], float(e.score), obj_id, {}) for k, e in enumerate(kept)]
        obs = observed_cloud(processed, self._observed_points, rng)
        ref_pts, ref_nrm = model_reference(model)
        fit = PoseFit(
            torch.as_tensor(obs.points), torch.as_tensor(ref_pts), self._tree(ref_pts),
            ref_pts.astype(np.float64) * model.radius_mm, ref_nrm, obs.centroid_mm, obs.radius_mm,
            observation.depth_m, observation.K, observation.mask, consistency_tolerance_mm(model.diameter_mm),
            with_depth=True,
        )
        R, t = fit.to_normalised(R_mm, t_mm)
        if self.settings.icp:
            from waldo.depth_refinement import icp_refine

            R_icp, t_icp = icp_refine(R.double().numpy(), t.double().numpy(), obs.points, obs.normals, ref_pts, ref_nrm)
            R_mm, t_mm = R_icp, t_icp * obs.radius_mm + obs.centroid_mm
            R, t = torch.as_tensor(R_icp), torch.as_tensor(t_icp)
        scores = fit(R, t).double().numpy()
        order = np.argsort(-scores, kind="stable")
        return [PoseEstimate(R_mm[k].copy(), t_mm[k].copy(), float(scores[k]), obj_id, {}) for k in order]
