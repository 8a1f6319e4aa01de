"""One interface for every grasp planner: ``plan(request) -> list[Grasp]``.

A planner gets what a robot would have -- a ``GraspRequest``: the RGB-D image, intrinsics, the
camera pose in the world, the table plane and, optionally, the target's mask and a pose estimate
with its object model -- and returns ranked grasps (best first) in the OpenCV camera frame, mm,
in the project's grasp frame (``tasks.grasping.candidates``: +z approach, +x closing axis, origin at the TCP).

Two kinds are built in:

* ``pose`` -- ``PosePlanner``: today's planner, ``tasks.grasping.candidates.grasp_from_pose`` on the pose
  estimate and the object's model; without them it returns no grasp (``last_reason`` says why).
  By name (``load_planner("pose")``) it plans exactly as the sweep's default picks; built with
  ``avoid_clutter=True`` (the default of the class, as the oracles use it) its grasps also keep
  clear of everything else the depth image shows.
* ``antipodal`` -- ``tasks.grasping.antipodal.AntipodalPlanner``: model-free, from the depth image alone.

A user's planner is imported from ``package.module:Name`` (``tasks.plugins``): an object with a
``plan(request)`` method, a class building one with no arguments, or a function of the request.
A function with ``grasp_from_pose``'s older signature ``(pose, asset, T_world_cam_mm, table_z_mm)``
still works (it gets the request's pose and model). ``run_planner`` calls any of them and checks
what comes back (``plan_result_problem``): an exception, NaN, an empty list, lengths in metres or
the wrong type each become a miss with a clear reason, never a traceback.
"""

from __future__ import annotations

import inspect
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from tasks.errors import TasksError
from tasks.grasping.candidates import (
    Grasp,
    GraspParams,
    PoseLike,
    grasp_from_pose,
    obstacle_points_from_depth,
)

__all__ = [
    "BUILTIN_PLANNERS",
    "GraspRequest",
    "Planner",
    "PlanOutcome",
    "PosePlanner",
    "load_planner",
    "plan_result_problem",
    "planner_label",
    "run_planner",
    "sorted_by_score",
]

logger = logging.getLogger(__name__)

BUILTIN_PLANNERS = ("pose", "antipodal")
#: Largest pad gap of the Robotiq 2F-85 (``sim_scenes.gripper.MAX_OPENING_MM``; kept here so the
#: interface does not import mujoco).
_MAX_OPENING_MM = 85.0
#: A TCP nearer the camera than this (mm) is a grasp given in metres: a camera sees a table from
#: ~0.3-2 m, and a metre-valued translation is below 2 in every axis.
_MIN_TCP_DISTANCE_MM = 50.0
_MAX_TCP_DISTANCE_MM = 10_000.0
_ROTATION_TOL = 1e-3


@dataclass(frozen=True)
class GraspRequest:
    """What a planner sees: one view of the scene, as a robot would have it.

    rgb: (H, W, 3) uint8. depth_m: (H, W) z-depth in metres (0 = no reading). K: (3, 3) OpenCV
    intrinsics. T_world_cam_mm: (4, 4) OpenCV camera pose in the world (world z up, mm;
    ``sim_scenes.conventions``). table_z_mm: height of the table top in the world (the plane
    z = table_z_mm). target_mask: optional (H, W) bool of the object to take (None: any object
    on the table). pose: optional pose estimate of the target (``R_cam_obj``, ``t_cam_obj_mm``)
    and object_model: its ``ObjectAsset`` or model-frame mesh (mm), for pose-based planners.
    seed: for planners that sample.
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray
    T_world_cam_mm: np.ndarray
    table_z_mm: float
    target_mask: np.ndarray | None = None
    pose: PoseLike | None = None
    object_model: Any = None
    seed: int = 0

    def __post_init__(self) -> None:
        depth = np.asarray(self.depth_m)
        if depth.ndim != 2:
            raise TasksError(f"GraspRequest.depth_m has shape {depth.shape}; expected (H, W) metres")
        if np.asarray(self.K).shape != (3, 3) or np.asarray(self.T_world_cam_mm).shape != (4, 4):
            raise TasksError("GraspRequest needs K (3, 3) and T_world_cam_mm (4, 4)")
        if self.target_mask is not None and np.asarray(self.target_mask).shape != depth.shape:
            raise TasksError(
                f"GraspRequest.target_mask has shape {np.asarray(self.target_mask).shape}, the depth image {depth.shape}"
            )

    @property
    def up_cam(self) -> np.ndarray:
        """(3,) the world's up direction in the camera frame."""
        return np.asarray(self.T_world_cam_mm, dtype=np.float64)[2, :3].copy()


@runtime_checkable
class Planner(Protocol):
    """A grasp planner: ranked grasps (best first, camera frame, mm) for a request; [] for none."""

    def plan(self, request: GraspRequest) -> list[Grasp]: ...


@dataclass
class PosePlanner:
    """The pose-based planner: ``grasp_from_pose`` on the request's pose and object model.

    With ``avoid_clutter`` and a target mask, grasps also keep clear of everything else the depth
    image shows (``obstacle_points_from_depth``). Returns at most one grasp; without a pose or a
    model it returns [] and says why in ``last_reason``.
    """

    avoid_clutter: bool = True
    params: GraspParams | None = None
    name: str = "pose"
    last_reason: str = field(default="", init=False)

    def plan(self, request: GraspRequest) -> list[Grasp]:
        self.last_reason = ""
        if request.pose is None or request.object_model is None:
            missing = " and ".join(n for n, v in (("a pose", request.pose), ("an object model", request.object_model)) if v is None)
            self.last_reason = f"the pose planner needs {missing} of the target; use a model-free planner (antipodal) without them"
            return []
        obstacles = None
        if self.avoid_clutter and request.target_mask is not None:
            obstacles = obstacle_points_from_depth(
                request.depth_m, request.K, request.target_mask, request.T_world_cam_mm, request.table_z_mm
            )
        grasp = grasp_from_pose(
            request.pose, request.object_model, request.T_world_cam_mm, request.table_z_mm,
            params=self.params, obstacles_cam_mm=obstacles,
        )
        if grasp is None:
            self.last_reason = "no executable grasp for this pose"
            return []
        return [grasp]


class _LegacyPlanner:
    """A function with ``grasp_from_pose``'s signature ``(pose, asset, T_world_cam_mm, table_z_mm)``."""

    def __init__(self, fn: Callable[..., Any], spec: str) -> None:
        self.fn, self.name, self.last_reason = fn, spec, ""

    def plan(self, request: GraspRequest) -> list[Any]:
        self.last_reason = ""
        if request.pose is None or request.object_model is None:
            self.last_reason = f"{self.name} plans from a pose and an object model; the request has none"
            return []
        grasp = self.fn(request.pose, request.object_model, request.T_world_cam_mm, request.table_z_mm)
        if grasp is None:
            self.last_reason = "no executable grasp for this pose"
            return []
        return [grasp]


class _FunctionPlanner:
    def __init__(self, fn: Callable[[GraspRequest], Any], spec: str) -> None:
        self.fn, self.name = fn, spec

    def plan(self, request: GraspRequest) -> Any:
        return self.fn(request)


def _required_positional(fn: Callable[..., Any]) -> int:
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return 1
    kinds = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    return sum(1 for p in params if p.kind in kinds and p.default is inspect.Parameter.empty)


def load_planner(spec: str | None, seed: int = 0) -> Any:
    """The planner named ``spec``: ``pose`` (default for None; ``grasp_from_pose`` as the sweep's
    default picks use it, without clutter avoidance), ``antipodal`` or ``package.module:Name``.

    A plug-in may be an object with ``plan``, a class (built with no arguments), a function of the
    request, or a function with ``grasp_from_pose``'s signature. Raises ``PluginError`` naming the
    problem when it is none of these.
    """
    if spec is None or spec == "pose":
        return PosePlanner(avoid_clutter=False)
    if spec == "antipodal":
        from tasks.grasping.antipodal import AntipodalPlanner

        return AntipodalPlanner(seed=seed)
    from tasks.plugins import PluginError, is_plugin_spec, load_object

    if not is_plugin_spec(spec):
        raise PluginError(f"grasp planner {spec!r}: expected one of {list(BUILTIN_PLANNERS)} or package.module:Name")
    obj = load_object(spec, "grasp planner")
    if inspect.isclass(obj):
        try:
            obj = obj()
        except TypeError as exc:
            raise PluginError(f"grasp planner {spec!r} is a class that cannot be built without arguments: {exc}") from exc
    if callable(getattr(obj, "plan", None)):
        return obj
    if callable(obj):
        if _required_positional(obj) >= 4:
            return _LegacyPlanner(obj, spec)
        return _FunctionPlanner(obj, spec)
    raise PluginError(
        f"grasp planner {spec!r} is a {type(obj).__name__}; expected an object with plan(request), a class or a function"
    )


def planner_label(planner: Any) -> str:
    """``'name' (module.Class)`` of a planner, for messages about what it returned."""
    cls = type(planner)
    where = f"{cls.__module__}.{cls.__qualname__}"
    name = getattr(planner, "name", None)
    return f"{name!r} ({where})" if name and name != where else repr(where)


_CONTRACT = "plan() must return a list of tasks.grasping.candidates.Grasp (camera frame, mm; best first), or [] for none"


def _is_grasp(item: Any) -> bool:
    # duck-typed, as the executor reads it: a user's own dataclass with these fields also works
    return all(hasattr(item, k) for k in ("R_cam_grasp", "t_cam_grasp_mm", "opening_mm"))


def _grasp_problem(item: Any) -> str | None:
    """Why one grasp cannot be executed, or None."""
    try:
        R = np.asarray(item.R_cam_grasp, dtype=np.float64)
        t = np.asarray(item.t_cam_grasp_mm, dtype=np.float64).reshape(-1)
        opening = float(item.opening_mm)
    except (TypeError, ValueError) as exc:
        return f"its fields are not numeric ({exc})"
    if R.shape != (3, 3) or t.shape != (3,):
        return f"R_cam_grasp has shape {R.shape} and t_cam_grasp_mm {t.shape}; expected (3, 3) and (3,)"
    if not (np.isfinite(R).all() and np.isfinite(t).all() and math.isfinite(opening)):
        return "it contains NaN or inf"
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > _ROTATION_TOL or np.linalg.det(R) < 0.0:
        return f"R_cam_grasp is not a rotation (max |R^T R - I| = {err:.3g}, det {np.linalg.det(R):.3g}); orthonormalise it"
    distance = float(np.linalg.norm(t))
    if distance < _MIN_TCP_DISTANCE_MM:
        return (f"t_cam_grasp_mm={np.round(t, 4).tolist()} is {distance:.3g} mm from the camera: "
                "it looks like metres; grasps are in mm")
    if distance > _MAX_TCP_DISTANCE_MM:
        return f"t_cam_grasp_mm={np.round(t, 1).tolist()} is beyond {_MAX_TCP_DISTANCE_MM:.0f} mm from the camera"
    if not 0.0 <= opening <= _MAX_OPENING_MM:
        return f"opening_mm={opening:.4g}; the 2F-85 opens 0..{_MAX_OPENING_MM:.0f} mm"
    if 0.0 < opening < 1.0:
        return f"opening_mm={opening:.4g} is under a millimetre: it looks like metres; openings are in mm"
    return None


def plan_result_problem(result: Any, planner: Any) -> tuple[str, str] | None:
    """Why a planner's return value cannot be executed, as (status, reason), or None when it can.

    ``("no_grasp", reason)``: an empty list (the planner's ``last_reason`` when it gives one).
    ``("invalid_grasp", reason)``: not a list, an item that is not a ``Grasp``, or a grasp with
    NaN, a non-rotation, or lengths that look like metres (TCP under 5 cm from the camera, an
    opening under 1 mm) or beyond the gripper (opening over 85 mm).
    """
    who = f"grasp planner {planner_label(planner)}"
    if _is_grasp(result):
        return "invalid_grasp", f"{who} returned one {type(result).__name__}, not a list: {_CONTRACT}; wrap it as [grasp]"
    if isinstance(result, str | bytes | dict) or not isinstance(result, list | tuple):
        return "invalid_grasp", f"{who} returned {type(result).__name__}: {_CONTRACT}"
    if not result:
        reason = str(getattr(planner, "last_reason", "") or "")
        return "no_grasp", reason or f"{who} returned no grasp"
    for i, item in enumerate(result):
        if not _is_grasp(item):
            return "invalid_grasp", f"{who} returned {type(item).__name__} (item {i} of its list): {_CONTRACT}"
        problem = _grasp_problem(item)
        if problem is not None:
            return "invalid_grasp", f"{who}: grasp {i}: {problem}"
    return None


@dataclass(frozen=True)
class PlanOutcome:
    """A checked plan: the grasps (empty on a miss), status ``ok`` | ``no_grasp`` |
    ``invalid_grasp`` | ``planner_error``, the reason of a miss and the planner's wall time."""

    grasps: tuple[Grasp, ...]
    status: str
    reason: str
    plan_s: float

    @property
    def best(self) -> Grasp | None:
        return self.grasps[0] if self.grasps else None


def run_planner(planner: Any, request: GraspRequest) -> PlanOutcome:
    """Call ``planner.plan(request)`` and check the result: never raises for the planner's faults."""
    t0 = time.perf_counter()
    try:
        result = planner.plan(request)
    except Exception as exc:  # noqa: BLE001 - a user's planner failing on one scene must not end a run
        wall = time.perf_counter() - t0
        logger.warning("grasp planner %s raised %s: %s (recorded as a miss)", planner_label(planner), type(exc).__name__, exc)
        return PlanOutcome((), "planner_error", f"{type(exc).__name__}: {exc}", wall)
    wall = time.perf_counter() - t0
    problem = plan_result_problem(result, planner)
    if problem is not None:
        if problem[0] == "invalid_grasp":
            logger.warning("%s (recorded as a miss)", problem[1])
        return PlanOutcome((), problem[0], problem[1], wall)
    return PlanOutcome(tuple(_as_grasp(g) for g in result), "ok", "", wall)


def _as_grasp(item: Any) -> Grasp:
    if isinstance(item, Grasp):
        return item
    return Grasp(
        R_cam_grasp=np.asarray(item.R_cam_grasp, dtype=np.float64),
        t_cam_grasp_mm=np.asarray(item.t_cam_grasp_mm, dtype=np.float64).reshape(3),
        opening_mm=float(item.opening_mm),
        width_mm=float(getattr(item, "width_mm", item.opening_mm)),
        score=float(getattr(item, "score", 0.0)),
    )


def sorted_by_score(grasps: Sequence[Grasp]) -> list[Grasp]:
    """Grasps best first (stable for equal scores)."""
    return sorted(grasps, key=lambda g: -float(g.score))
