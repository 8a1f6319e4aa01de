"""``waldo/OccludedPose-v0``: estimate the 6D pose of one partly hidden object in one step.

Also home of ``OccludedSceneEnv``, the shared base of both environments: it turns a reset's
options into a ``sim_scenes`` scene request, renders the frame, and builds the observation
and the privileged ``info``. Subclasses fill the ManiSkill-style template methods
``_load_scene``, ``_initialize_episode`` and ``evaluate``.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from tasks.envs.options import (
    ResetOptions,
    check_band,
    check_count,
    check_image_size,
    check_objects,
    check_scene_fields,
    parse_reset_options,
)
from tasks.errors import ActionError, EnvOptionError, TasksError

__all__ = ["OccludedSceneEnv", "OccludedPoseEnv", "action_array", "action_pose", "check_rotation", "validate_pose_action"]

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


def action_array(action: Mapping[str, Any], key: str, shape: tuple[int, ...], expected: str) -> np.ndarray:
    """``action[key]`` as finite float64 numbers of ``shape`` (any shape with as many numbers is
    reshaped, except for a matrix), or ``ActionError`` naming the key, what it received and what it
    expects: strings, ragged lists and None must not reach numpy's own errors, which escape ``step``."""
    value = action[key]
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ActionError(f"{key}={_short(value)} is not numeric; expected {expected}") from None
    if array.shape != shape and (len(shape) > 1 or array.size != math.prod(shape)):
        raise ActionError(f"{key}={_short(value)} has shape {array.shape}, expected {expected}")
    if not np.isfinite(array).all():
        raise ActionError(f"{key} contains NaN or inf ({_short(value)}); expected {expected}")
    return array.reshape(shape)


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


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


def action_pose(action: Any, required: Sequence[str], described: str) -> tuple[np.ndarray, np.ndarray]:
    """(R (3, 3), t_mm (3,)) of an action that must be a dict with the ``required`` keys (all keys:
    ``described``), or ``ActionError`` naming what is wrong."""
    if not isinstance(action, Mapping):
        # an estimator's PoseEstimate passed as it is: say how to turn it into an action
        hint = (" (a PoseEstimate: pass {'R': est.R_cam_obj, 't_mm': est.t_cam_obj_mm, 'score': [est.score]})"
                if hasattr(action, "R_cam_obj") else "")
        raise ActionError(f"the action must be a dict with keys {described}; got {type(action).__name__}{hint}")
    missing = [k for k in required if k not in action]
    if missing:
        raise ActionError(f"the action lacks {missing}; expected keys {described}")
    R = action_array(action, "R", (3, 3), "a (3, 3) rotation matrix")
    check_rotation(R)
    t = action_array(action, "t_mm", (3,), "3 finite numbers (mm)")
    if np.abs(t).max() > MAX_T_MM:
        raise ActionError(f"t_mm={t.tolist()} is beyond {MAX_T_MM:.0f} mm; translations are in mm, not m")
    return R, t


def validate_pose_action(action: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, float]:
    """(R (3, 3), t_mm (3,), score) from a pose action, or ``ActionError`` naming the problem."""
    R, t = action_pose(action, ("R", "t_mm"), "R (3x3), t_mm (3,), score (1,)")
    score = float(action_array(action, "score", (1,), "one finite number")[0]) if "score" in action else 1.0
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
    ground-truth visible mask), applied as ``tasks.evaluation.sensor.apply_sensor`` does for a sweep's cell
    (noise streams seeded by the scene seed); any other ``sim_scenes.scene.SceneConfig`` field by
    name (``scene`` holds a dict of them too), except those the environment sets itself (targets,
    width, height, seed). Every option is checked before a scene is generated
    (``tasks.envs.options``): a wrong type or value raises ``EnvOptionError`` naming it.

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
        # every option is checked before anything is built (see tasks.envs.options)
        where = f"{type(self).__name__} option"
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise EnvOptionError(
                f"{where} render_mode={render_mode!r}: expected one of {self.metadata['render_modes']} or None"
            )
        self.render_mode = render_mode
        self.width, self.height = check_image_size(where, width, height)
        self.default_visibility = check_band(where, visibility)
        self.default_distractors = check_count(where, "distractors", distractors)
        self.scene_defaults = check_scene_fields(where, scene)
        pool = None if objects is None else check_objects(where, objects)
        if library is None:
            from sim_scenes.objects import ObjectLibrary

            library = ObjectLibrary.default()
        elif not all(callable(getattr(library, a, None)) for a in ("get", "ids", "names")):
            raise EnvOptionError(
                f"{where} library={_short(library)}: expected a sim_scenes.objects.ObjectLibrary (or None for the built-in one)"
            )
        self.library = library
        pool = self._default_objects() if pool is None else pool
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
        # a reset that fails (a bad option, a visibility band it cannot meet) leaves no episode to
        # step: an action must never be judged against the previous scene
        self._obs, self._done = None, True
        # every option is checked before the seed is used or a scene is generated
        parsed = parse_reset_options(
            options, visibility=self.default_visibility, distractors=self.default_distractors, scene=self.scene_defaults
        )
        super().reset(seed=seed)
        from tasks.evaluation.sensor import SensorFactors

        self._sensor = SensorFactors(parsed.depth_noise, parsed.mask_noise)
        config = self._scene_config(self.np_random, parsed)
        self._scene_seed = int(config.seed)
        self.frame = self._generator.generate(config)
        if self.frame.target_index is None:
            raise TasksError("the scene generator returned a frame without a target; report this as a bug")
        self._initialize_episode(self.np_random, dict(options or {}))
        self._obs = self._observation()
        self._done = False
        self._info = self._reset_info(config)
        return self._obs, self._info

    def restart_episode(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """The current scene again, for another action: the episode state (the pick env's physics)
        is rebuilt from the same frame without generating or rendering a new scene. Returns the
        observation and info of the episode (the same as its reset's)."""
        self._require_episode("restart_episode()")
        self._initialize_episode(self.np_random, {})
        self._done = False
        assert self._obs is not None  # _require_episode: a reset has succeeded
        return {k: (v if k == "obj_id" else np.copy(v)) for k, v in self._obs.items()}, dict(self._info)

    def step(self, action: Any) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        self._require_episode("step()")
        if self._done:
            raise TasksError("the episode is over (one step per episode); call reset()")
        self._done = True
        try:
            result = self.evaluate(action)
        except ActionError as exc:  # a bad action ends the episode as a failure, never raises
            result = {"success": False, "reward": 0.0, "reason": f"invalid_action: {exc}"}
        reward = float(result.pop("reward"))
        # A fresh copy: callers keep observations, and reset's must not change under them.
        assert self._obs is not None
        obs = {k: (v if k == "obj_id" else np.copy(v)) for k, v in self._obs.items()}
        return obs, reward, True, False, result

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array" or self.frame is None:
            return None
        return self.frame.rgb.copy()

    # -- helpers ------------------------------------------------------------------------------
    def _require_episode(self, what: str) -> None:
        """Raise ``TasksError`` when no reset has succeeded yet (nothing to act on)."""
        if self._obs is None or self.frame is None:
            raise TasksError(f"call reset() first: {what} needs an episode and none has been reset yet")

    @property
    def target(self) -> Any:
        """The target's ``InstanceGT`` of the current frame (privileged)."""
        self._require_episode("target")
        return self.frame.target

    @property
    def target_asset(self) -> Any:
        """The target's ``ObjectAsset``."""
        self._require_episode("target_asset")
        return self.library.get(int(self.frame.target.obj_id))

    def _scene_config(self, rng: np.random.Generator, options: ResetOptions) -> Any:
        from sim_scenes.scene import SceneConfig

        if options.target is None:
            target_id = int(self.object_pool[int(rng.integers(len(self.object_pool)))])
        else:
            target_id = int(self.library.get(options.target).obj_id)
        fields = dict(options.scene)
        fields.update(
            {
                "targets": (target_id,),
                "distractors": options.distractors,
                "visibility": options.visibility,
                "width": self.width,
                "height": self.height,
                "seed": int(rng.integers(2**31 - 1)),
            }
        )
        return SceneConfig(**fields)

    def _observation(self) -> dict[str, Any]:
        from tasks.evaluation.sensor import apply_sensor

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
    ``ar_mssd``, ``ar_mspd``, ``correctness``. A malformed action (not numeric, wrong shape, NaN,
    non-orthonormal ``R``, ``t`` beyond 10 m) ends the episode with reward 0 and the reason in
    ``info["reason"]``. A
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
