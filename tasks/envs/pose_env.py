"""``waldo/OccludedPose-v0``: estimate the 6D pose of one partly hidden object in one step.

Also home of ``OccludedSceneEnv``, the shared base of both environments: it turns a reset's
options into a ``sim_scenes`` scene request, renders the frame, and builds the observation
and the privileged ``info``. Subclasses fill the ManiSkill-style template methods
``_load_scene``, ``_initialize_episode`` and ``evaluate``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from tasks.errors import ActionError, TasksError

__all__ = ["OccludedSceneEnv", "OccludedPoseEnv", "check_rotation", "validate_pose_action"]

logger = logging.getLogger(__name__)

# Headless rendering unless the user chose a backend; only effective before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

#: Largest translation an action may carry (mm): a camera sees a table from ~0.3-2 m.
MAX_T_MM = 10_000.0
#: Bounds of the observation and action spaces (depth in metres, K in pixels, any score scale).
MAX_DEPTH_M = 100.0
MAX_K_ENTRY = 1e5
MAX_SCORE = 1e9
#: Tolerance of the orthonormality test of an action's rotation (float32 estimates pass).
ROTATION_TOL = 1e-3


def check_rotation(R: np.ndarray, name: str = "R") -> None:
    """Raise ``ActionError`` unless ``R`` is a finite (3, 3) proper rotation (within ``ROTATION_TOL``)."""
    R = np.asarray(R)
    if R.shape != (3, 3):
        raise ActionError(f"{name} must have shape (3, 3), got {R.shape}")
    if not np.isfinite(R).all():
        raise ActionError(f"{name} contains NaN or inf")
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > ROTATION_TOL:
        raise ActionError(
            f"{name} is not orthonormal (max |R^T R - I| = {err:.3g} > {ROTATION_TOL}); orthonormalise it"
        )
    if np.linalg.det(R) < 0.0:
        raise ActionError(f"{name} is a reflection (det < 0); pass a proper rotation")


def validate_pose_action(action: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, float]:
    """(R (3, 3), t_mm (3,), score) from a pose action, or ``ActionError`` naming the problem."""
    if not isinstance(action, Mapping):
        raise ActionError(f"the action must be a dict with keys R, t_mm, score; got {type(action).__name__}")
    missing = [k for k in ("R", "t_mm") if k not in action]
    if missing:
        raise ActionError(f"the action lacks {missing}; expected keys R (3x3), t_mm (3,), score (1,)")
    R = np.asarray(action["R"], dtype=np.float64)
    t = np.asarray(action["t_mm"], dtype=np.float64).reshape(-1)
    score = float(np.asarray(action.get("score", 1.0), dtype=np.float64).reshape(-1)[0])
    check_rotation(R)
    if t.shape != (3,) or not np.isfinite(t).all():
        raise ActionError(f"t_mm must be 3 finite numbers (mm), got {t.tolist()}")
    if np.abs(t).max() > MAX_T_MM:
        raise ActionError(f"t_mm={t.tolist()} is beyond {MAX_T_MM:.0f} mm; translations are in mm, not m")
    if not math.isfinite(score):
        raise ActionError(f"score must be finite, got {score}")
    return R, t, score


class OccludedSceneEnv(gym.Env):
    """Base: a table scene with one target object whose visible fraction is controlled.

    Observation (Dict): ``rgb`` (H, W, 3) uint8; ``depth`` (H, W) float32 z-depth in metres (0 =
    no reading); ``K`` (3, 3) float64 OpenCV intrinsics; ``mask`` (H, W) int8, 1 on the target's
    visible pixels; ``obj_id`` the target's library id. Poses are in the OpenCV camera frame with
    translations in mm (``sim_scenes.conventions``).

    Reset options (each overrides the constructor default for one episode):
    ``visibility`` (lo, hi) band of the target's visible fraction (None, the default: no
    occlusion control, only natural clutter); ``object`` the target's name
    or id (default: drawn from ``objects``); ``distractors`` number of other objects;
    ``depth_noise`` (level >= 0: 0 exact depth, the default; 1 the default sensor model) and
    ``mask_noise`` (corruption severity in [0, 1] of the observed mask; 0, the default, is the
    ground-truth visible mask), applied as ``tasks.sensor.apply_sensor`` does for a sweep's cell
    (noise streams seeded by the scene seed); any other ``sim_scenes.scene.SceneConfig`` field by
    name (``scene`` holds a dict of them too).

    ``info`` after reset (privileged ground truth, never needed to act): ``R_cam_obj``,
    ``t_cam_obj_mm``, ``visib_fract`` (achieved), ``mask_full`` (amodal, bool), ``obj_name``,
    ``T_world_cam_mm``, ``requested_visibility`` and ``scene_config`` (JSON-able dict).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        render_mode: str | None = None,
        width: int = 640,
        height: int = 480,
        visibility: tuple[float, float] | None = None,
        objects: Sequence[str | int] | None = None,
        distractors: int = 3,
        library: Any = None,
        scene: Mapping[str, Any] | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise TasksError(
                f"render_mode={render_mode!r}; supported: {self.metadata['render_modes']} or None"
            )
        if width < 16 or height < 16:
            raise TasksError(f"image size {width}x{height} is too small; use at least 16x16 pixels")
        self.render_mode = render_mode
        self.width = int(width)
        self.height = int(height)
        self.default_visibility = _check_band(visibility)
        self.default_distractors = _check_distractors(distractors)
        self.scene_defaults = dict(scene or {})
        if library is None:
            from sim_scenes.objects import ObjectLibrary

            library = ObjectLibrary.default()
        self.library = library
        pool = self._default_objects() if objects is None else list(objects)
        if not pool:
            raise TasksError("the object pool is empty; pass objects=[names or ids] from the library")
        self.object_pool = tuple(int(self.library.get(o).obj_id) for o in pool)
        max_id = max(int(i) for i in self.library.ids())
        self.observation_space = spaces.Dict(
            {
                "rgb": spaces.Box(0, 255, (self.height, self.width, 3), np.uint8),
                "depth": spaces.Box(0.0, MAX_DEPTH_M, (self.height, self.width), np.float32),
                "K": spaces.Box(0.0, MAX_K_ENTRY, (3, 3), np.float64),
                "mask": spaces.MultiBinary((self.height, self.width)),
                "obj_id": spaces.Discrete(max_id + 1),
            }
        )
        self._generator: Any = None
        self._sensor: Any = None
        self._scene_seed = 0
        self._info: dict[str, Any] = {}
        self.frame: Any = None
        self._obs: dict[str, Any] | None = None
        self._done = True
        self._load_scene()

    # -- template methods ---------------------------------------------------------------------
    def _default_objects(self) -> list[str | int]:
        """Objects drawn as targets when ``objects`` is not given (the unseen test split)."""
        return list(self.library.names(split="test"))

    def _load_scene(self) -> None:
        """Create what every episode reuses (the scene generator; renderers come lazily)."""
        from sim_scenes.scene import SceneGenerator

        self._generator = SceneGenerator(self.library)

    def _initialize_episode(self, rng: np.random.Generator, options: Mapping[str, Any]) -> None:
        """Hook run after the frame is rendered (the pick env builds its physics here)."""

    def evaluate(self, action: Mapping[str, Any]) -> dict[str, Any]:
        """Judge an action; returns a dict with at least ``success`` (bool) and ``reward``."""
        raise NotImplementedError

    # -- gymnasium API ------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        from tasks.sensor import SensorFactors

        self._sensor = SensorFactors(float(options.pop("depth_noise", 0.0)), float(options.pop("mask_noise", 0.0)))
        config = self._scene_config(self.np_random, options)
        self._scene_seed = int(config.seed)
        self.frame = self._generator.generate(config)
        if self.frame.target_index is None:
            raise TasksError("the scene generator returned a frame without a target; report this as a bug")
        self._initialize_episode(self.np_random, options)
        self._obs = self._observation()
        self._done = False
        self._info = self._reset_info(config)
        return self._obs, self._info

    def restart_episode(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """The current scene again, for another action: the episode state (the pick env's physics)
        is rebuilt from the same frame without generating or rendering a new scene. Returns the
        observation and info of the episode (the same as its reset's)."""
        if self.frame is None:
            raise TasksError("call reset() before restart_episode()")
        self._initialize_episode(self.np_random, {})
        self._done = False
        return {k: (v if k == "obj_id" else np.copy(v)) for k, v in self._obs.items()}, dict(self._info)

    def step(self, action: Any) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise TasksError("call reset() before step()")
        if self._done:
            raise TasksError("the episode is over (one step per episode); call reset()")
        self._done = True
        try:
            result = self.evaluate(action)
        except ActionError as exc:  # a bad action ends the episode as a failure, never raises
            result = {"success": False, "reward": 0.0, "reason": f"invalid_action: {exc}"}
        reward = float(result.pop("reward"))
        # A fresh copy: callers keep observations, and reset's must not change under them.
        obs = {k: (v if k == "obj_id" else np.copy(v)) for k, v in self._obs.items()}
        return obs, reward, True, False, result

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array" or self.frame is None:
            return None
        return self.frame.rgb.copy()

    # -- helpers ------------------------------------------------------------------------------
    @property
    def target(self) -> Any:
        """The target's ``InstanceGT`` of the current frame (privileged)."""
        return self.frame.target

    @property
    def target_asset(self) -> Any:
        """The target's ``ObjectAsset``."""
        return self.library.get(int(self.frame.target.obj_id))

    def _scene_config(self, rng: np.random.Generator, options: Mapping[str, Any]) -> Any:
        from sim_scenes.scene import SceneConfig

        options = dict(options)
        band = _check_band(options.pop("visibility", self.default_visibility))
        distractors = _check_distractors(options.pop("distractors", self.default_distractors))
        target = options.pop("object", None)
        if target is None:
            target_id = int(self.object_pool[int(rng.integers(len(self.object_pool)))])
        else:
            target_id = int(self.library.get(target).obj_id)
        fields = {**self.scene_defaults, **dict(options.pop("scene", {}) or {}), **options}
        known = {f.name for f in dataclasses.fields(SceneConfig)}
        unknown = sorted(set(fields) - known)
        if unknown:
            raise TasksError(
                f"unknown reset option(s) {unknown}; use visibility, object, distractors or a SceneConfig field: {sorted(known)}"
            )
        fields.update(
            {
                "targets": (target_id,),
                "distractors": distractors,
                "visibility": band,
                "width": self.width,
                "height": self.height,
                "seed": int(rng.integers(2**31 - 1)),
            }
        )
        return SceneConfig(**fields)

    def _observation(self) -> dict[str, Any]:
        from tasks.sensor import apply_sensor

        frame = self.frame
        target = frame.target
        depth_m, mask = apply_sensor(frame.depth_m, target.mask_visib, self._sensor, self._scene_seed)
        return {
            "rgb": np.ascontiguousarray(frame.rgb, dtype=np.uint8),
            "depth": np.ascontiguousarray(depth_m, dtype=np.float32),
            "K": np.asarray(frame.K, dtype=np.float64).copy(),
            "mask": mask.astype(np.int8),
            "obj_id": np.int64(target.obj_id),
        }

    def _reset_info(self, config: Any) -> dict[str, Any]:
        target = self.frame.target
        return {
            "obj_id": int(target.obj_id),
            "obj_name": self.target_asset.name,
            "R_cam_obj": np.asarray(target.R_cam_obj, dtype=np.float64).copy(),
            "t_cam_obj_mm": np.asarray(target.t_cam_obj_mm, dtype=np.float64).copy(),
            "visib_fract": float(target.visib_fract),
            "mask_full": np.asarray(target.mask_full, dtype=bool).copy(),
            "T_world_cam_mm": np.asarray(self.frame.T_world_cam, dtype=np.float64).copy(),
            "requested_visibility": None
            if config.visibility is None
            else tuple(float(v) for v in config.visibility),
            "scene_config": config.to_dict(),
            "sensor": {"depth_noise": self._sensor.depth_noise, "mask_noise": self._sensor.mask_noise},
        }


def _check_band(band: Any) -> tuple[float, float] | None:
    if band is None:
        return None
    try:
        lo, hi = (float(v) for v in band)
    except (TypeError, ValueError) as exc:
        raise TasksError(f"visibility={band!r}; expected a (lo, hi) pair of fractions in [0, 1]") from exc
    if not (0.0 <= lo < hi <= 1.0):
        raise TasksError(f"visibility=({lo}, {hi}); expected 0 <= lo < hi <= 1")
    return lo, hi


def _check_distractors(k: Any) -> int:
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 0:
        raise TasksError(f"distractors={k!r}; expected an integer >= 0")
    return int(k)


class OccludedPoseEnv(OccludedSceneEnv):
    """Estimate one occluded object's 6D pose from RGB-D and its visible mask.

    **Task Description.** One step per episode. The observation shows a table scene with the
    target (``obj_id``) and its visible mask; the action is a pose estimate: a Dict with ``R``
    (3, 3) rotation and ``t_mm`` (3,) translation (model -> OpenCV camera frame, mm, as BOP's
    ``cam_R_m2c`` / ``cam_t_m2c``) and ``score`` (1,). The episode then ends.

    **Randomizations.** Target drawn uniformly from ``objects`` (default: the unseen test
    split), distractors, occluder placement, camera distance/elevation, lighting and table look
    (all from the scene generator, seeded by the reset seed). The visibility band is the reset
    option ``visibility``.

    **Success Conditions.** reward = the estimate's *correctness*: the mean over VSD, MSSD and
    MSPD of the fraction of BOP19 thresholds it passes (VSD: tau 0.05..0.5 x diameter x
    thresholds 0.05..0.5; MSSD: 0.05..0.5 x diameter; MSPD: 5..50 px x width/640), which is what
    this instance would add to AR when matched (``tasks.scoring.pose_correctness``). success =
    correctness >= 0.5. ``info`` holds ``vsd_errors`` (10,), ``mssd_mm``, ``mspd_px``, ``ar_vsd``,
    ``ar_mssd``, ``ar_mspd``, ``correctness``. A malformed action (NaN, non-orthonormal ``R``,
    ``t`` beyond 10 m) ends the episode with reward 0 and the reason in ``info["reason"]``. A
    translation that looks like a unit or scale mistake (``|t|`` < 5 mm, ``t_z`` far from the
    target's observed depth, ``|t|`` below the object's diameter) is scored as given, with
    ``info["reason"]`` = ``"implausible_translation: ..."`` naming the likely unit.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.action_space = spaces.Dict(
            {
                "R": spaces.Box(-1.0, 1.0, (3, 3), np.float64),
                "t_mm": spaces.Box(-MAX_T_MM, MAX_T_MM, (3,), np.float64),
                "score": spaces.Box(-MAX_SCORE, MAX_SCORE, (1,), np.float64),
            }
        )
        self._scoring_models: dict[int, Any] = {}
        self._renderer: Any = None

    def _scoring_model(self, obj_id: int) -> Any:
        if obj_id not in self._scoring_models:
            from tasks.scoring import ScoringModel

            asset = self.library.get(obj_id)
            self._scoring_models[obj_id] = ScoringModel.from_mesh(asset.mesh_mm, asset.model_info)
        return self._scoring_models[obj_id]

    def evaluate(self, action: Mapping[str, Any]) -> dict[str, Any]:
        """Score a pose action against the ground truth (see the class docstring)."""
        R, t, score = validate_pose_action(action)
        from tasks.scoring import pose_correctness

        if self._renderer is None:  # created in the process that steps (never pickled)
            from sim_scenes.mesh_render import MeshRenderer

            self._renderer = MeshRenderer()
        target = self.frame.target
        result = pose_correctness(
            R,
            t,
            target,
            self._scoring_model(int(target.obj_id)),
            self.frame.K,
            self.frame.depth_m,
            self._renderer,
        )
        correctness = float(result.correctness)
        # a unit or scale mistake (t in metres, t_z far from the target's observed depth) is scored
        # as given but named, instead of a silent reward 0
        from tasks.scoring.pose_checks import scale_problem

        diameter = float(self._scoring_model(int(target.obj_id)).diameter_mm)
        warning = scale_problem(t, diameter, self.frame.depth_m, target.mask_visib)
        if warning:
            logger.warning("OccludedPose-v0: implausible translation: %s", warning)
        return {
            "success": correctness >= 0.5,
            "reward": correctness,
            "reason": f"implausible_translation: {warning}" if warning else "",
            "correctness": correctness,
            "vsd_errors": np.asarray(result.vsd_errors, dtype=np.float64),
            "mssd_mm": float(result.mssd_mm),
            "mspd_px": float(result.mspd_px),
            "ar_vsd": float(result.ar_vsd),
            "ar_mssd": float(result.ar_mssd),
            "ar_mspd": float(result.ar_mspd),
            "score": score,
        }

    def close(self) -> None:
        if self._renderer is not None and hasattr(self._renderer, "close"):
            self._renderer.close()
        self._renderer = None
        super().close()
