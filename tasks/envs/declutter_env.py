"""``waldo/Declutter-v0``: clear a table of objects one grasp at a time (the VGN/GIGA protocol).

The clutter-removal protocol of VGN (Breyer et al., CoRL 2020) and GIGA (Jiang et al., RSS 2021):
``objects_per_scene`` objects are laid out ``packed`` (upright, side by side) or as a ``pile``
(dropped from above and settled); each step is one grasp by a free-floating Robotiq 2F-85; a
grasp that lifts and holds an object removes it; the episode ends when the table is clear,
after two consecutive failed grasps, or at the step limit (``2 x objects_per_scene``). The
scene is re-rendered after every step, so the occlusion changes as the table clears.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from tasks.envs.options import check_image_size, check_objects
from tasks.envs.pose_env import MAX_DEPTH_M, MAX_K_ENTRY, MAX_T_MM
from tasks.errors import ActionError, EnvOptionError, TasksError

__all__ = ["DeclutterEnv", "LAYOUTS", "MAX_CONSECUTIVE_FAILURES"]

logger = logging.getLogger(__name__)

LAYOUTS = ("packed", "pile")
#: VGN's stopping rule: a round ends after this many failed grasps in a row.
MAX_CONSECUTIVE_FAILURES = 2
#: The workspace the objects are laid out in: a square of this side (m) at the table's centre
#: (VGN's is 30 cm); the grasp TCP must stay within ``_REACH_MARGIN_M`` of it.
_WORKSPACE_M = 0.30
_REACH_MARGIN_M = 0.10
_TABLE_SIZE_XY_M = (1.2, 0.8)
_TABLE_TOP_Z_M = 0.75
#: An object whose centre ends out of the grasps' reach (``_WORKSPACE_M / 2 + _REACH_MARGIN_M``
#: in x or y from the workspace centre), or below the table top, has left the scene: it is taken
#: away and counted as not cleared, as VGN removes objects that leave its workspace.
_SETTLE_MAX_S = 2.0


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _upright(points_m: np.ndarray) -> np.ndarray:
    """Rotation standing an object on its base: its longest extent along world z (VGN's packed scenes
    stand the objects up), the other two along x and y."""
    order = np.argsort(np.ptp(points_m, axis=0))[::-1]
    R = np.zeros((3, 3))
    R[2, order[0]] = 1.0
    R[0, order[1]] = 1.0
    R[1, order[2]] = 1.0
    if np.linalg.det(R) < 0:
        R[1] *= -1.0
    return R


def layout_poses(
    assets: Sequence[Any], layout: str, rng: np.random.Generator, table_top_z_m: float = _TABLE_TOP_Z_M
) -> list[np.ndarray]:
    """Initial world poses (4x4, m) of ``assets`` before settling.

    ``packed``: upright with a random yaw at random spots of the workspace, each kept clear of
    those already placed (an object that finds no room after 100 draws is left out: its pose is
    None). ``pile``: random orientations, stacked one above the other over a 10 cm disc at the
    workspace centre, to fall and settle into a pile.
    """
    poses: list[np.ndarray] = []
    placed: list[tuple[np.ndarray, float]] = []
    half = 0.5 * _WORKSPACE_M
    drop_z = table_top_z_m + 0.02
    for asset in assets:
        pts = np.asarray(asset.collision_points_m, dtype=np.float64)
        T = np.eye(4)
        if layout == "packed":
            R = _rot_z(float(rng.uniform(0, 2 * math.pi))) @ _upright(pts)
            world = pts @ R.T
            centre = 0.5 * (world[:, :2].max(axis=0) + world[:, :2].min(axis=0))
            radius = float(np.linalg.norm(world[:, :2] - centre, axis=1).max())
            for _ in range(100):
                xy = rng.uniform(-half + radius, half - radius, size=2) if radius < half else np.zeros(2)
                if all(np.linalg.norm(xy - q) > radius + r + 0.005 for q, r in placed):
                    break
            else:
                poses.append(None)  # type: ignore[arg-type]
                continue
            placed.append((xy, radius))
            T[:3, :3] = R
            T[:2, 3] = xy - centre
            T[2, 3] = table_top_z_m - float(world[:, 2].min()) + 0.002
        elif layout == "pile":
            R = _random_rotation(rng)
            world = pts @ R.T
            xy = rng.uniform(-0.05, 0.05, size=2)
            T[:3, :3] = R
            T[:2, 3] = xy - 0.5 * (world[:, :2].max(axis=0) + world[:, :2].min(axis=0))
            T[2, 3] = drop_z - float(world[:, 2].min())
            drop_z += float(np.ptp(world[:, 2])) + 0.01
        else:
            raise EnvOptionError(f"layout={layout!r}: expected one of {list(LAYOUTS)}")
        poses.append(T)
    return poses


class DeclutterEnv(gym.Env):
    """Clear the table: grasp and remove objects one at a time (the VGN/GIGA clutter-removal protocol).

    **Task Description.** Each step is one grasp. The observation is what a robot sees: a Dict of
    ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 z-depth in metres (0 = no reading), ``K``
    (3, 3) OpenCV intrinsics, ``T_world_cam_mm`` (4, 4) the OpenCV camera pose in the world
    (world z up, mm) and ``table_z_mm`` (1,) the table top's height: no masks and no object ids
    (the planners under test need none). The action is a grasp as in ``OccludedPick-v0``: ``R``
    (3, 3) grasp axes in the camera frame (x closing, z approach), ``t_mm`` (3,) the TCP in the
    camera frame (mm), ``opening_mm`` (1,) the pad gap before closing; the grasp is simulated
    with contact physics (pre-grasp, approach, close, lift 15 cm, hold 1 s). An object lifted
    >= 10 cm and held between both fingers is removed; the rest settle and the camera (fixed for
    the episode) renders them again.

    **Randomizations.** ``objects_per_scene`` distinct objects drawn from ``objects`` (default:
    ``PICKABLE_OBJECTS``), their layout (``packed``: upright side by side in a 30 cm square;
    ``pile``: dropped on top of one another and settled), the camera's azimuth (any), elevation
    (45-70 deg) and distance (0.55-0.75 m), looking at the workspace's centre. Reset options:
    ``layout`` and ``objects_per_scene`` override the constructor's for one episode. ``info`` after
    reset: ``objects`` (drawn), ``placed`` (on the table once settled: a packed object that finds
    no room, or one that falls off, is left out), ``visib_fract``, ``T_world_cam_mm``, ``max_steps``.

    **Success Conditions.** reward 1.0 for each grasp that removes an object, else 0.0.
    terminated: the table is clear, or ``MAX_CONSECUTIVE_FAILURES`` (2) grasps in a row failed;
    truncated: ``max_steps`` (default 2 x the objects) grasps were made. ``info`` after every
    step: ``success``, ``reason`` ("" on success), ``grasped`` (name of the object removed, or
    None), ``aimed`` (the object nearest the grasp's TCP) and ``aimed_visib_fract`` (its visible
    fraction in the image the grasp was planned on), ``visib_fract`` (name -> visible fraction
    of every object still on the table, after the step), ``left_scene`` (objects that fell off
    the workspace and were taken away), ``remaining``, ``consecutive_failures``, ``step``. A
    malformed action, or a TCP outside the workspace, is a failed grasp with the reason.

    ``oracle_grasps()`` returns grasps from the ground-truth poses (the pose-based planner on
    each visible object), for reference.

    ``robot``: ``floating`` (default, the free-floating 2F-85) or ``ur5e`` (the 2F-85 on a UR5e
    beside the table, parked at home between grasps; ``tasks.grasping.arm_pick``): a grasp out of its reach
    fails as ``unreachable``, and ``first_reachable(actions)`` picks the first of a planner's
    ranked grasps it can reach.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        render_mode: str | None = None,
        width: int = 640,
        height: int = 480,
        objects: Sequence[str | int] | None = None,
        objects_per_scene: int = 5,
        layout: str = "packed",
        max_steps: int | None = None,
        library: Any = None,
        robot: str = "floating",
    ) -> None:
        from tasks.grasping.pick import check_robot

        where = "DeclutterEnv option"
        self.robot = check_robot(where, robot)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise EnvOptionError(f"{where} render_mode={render_mode!r}: expected one of {self.metadata['render_modes']} or None")
        self.render_mode = render_mode
        self.width, self.height = check_image_size(where, width, height)
        self.default_layout = self._check_layout(where, layout)
        self.default_count = self._check_count(where, "objects_per_scene", objects_per_scene)
        if max_steps is not None:
            self._check_count(where, "max_steps", max_steps)
        self.max_steps_option = max_steps
        if library is None:
            from sim_scenes.objects import ObjectLibrary

            library = ObjectLibrary.default()
        self.library = library
        if objects is None:
            from tasks.envs.pick_env import PICKABLE_OBJECTS

            pool: list[str | int] = [n for n in PICKABLE_OBJECTS if n in library]
        else:
            pool = check_objects(where, objects)
        self.object_pool = tuple(library.get(o).name for o in pool)
        if len(self.object_pool) < self.default_count:
            raise EnvOptionError(
                f"{where} objects_per_scene={self.default_count} but the pool has {len(self.object_pool)} objects; "
                "pass more objects or a smaller count"
            )
        self.observation_space = spaces.Dict(
            {
                "rgb": spaces.Box(0, 255, (self.height, self.width, 3), np.uint8),
                "depth": spaces.Box(0.0, MAX_DEPTH_M, (self.height, self.width), np.float32),
                "K": spaces.Box(0.0, MAX_K_ENTRY, (3, 3), np.float64),
                "T_world_cam_mm": spaces.Box(-MAX_T_MM, MAX_T_MM, (4, 4), np.float64),
                "table_z_mm": spaces.Box(-MAX_T_MM, MAX_T_MM, (1,), np.float64),
            }
        )
        self.action_space = spaces.Dict(
            {
                "R": spaces.Box(-1.0, 1.0, (3, 3), np.float64),
                "t_mm": spaces.Box(-MAX_T_MM, MAX_T_MM, (3,), np.float64),
                "opening_mm": spaces.Box(0.0, 85.0, (1,), np.float64),
            }
        )
        self._generator: Any = None
        self._scene: Any = None  # sim_scenes.pick_scene.PickScene
        self._names: list[str] = []  # object i of the physics <-> self._names[i]
        self._drawn: list[str] = []  # the objects drawn for the episode (some may find no room)
        self._present: list[int] = []  # indices still on the table
        self.frame: Any = None
        self._obs: dict[str, Any] | None = None
        self._done = True
        self._steps = 0
        self._fails = 0
        self._max_steps = 0
        self._T_world_cam_m = np.eye(4)
        self._renderer: Any = None

    @staticmethod
    def _check_layout(where: str, layout: Any) -> str:
        if layout not in LAYOUTS:
            raise EnvOptionError(f"{where} layout={layout!r}: expected one of {list(LAYOUTS)}")
        return str(layout)

    @staticmethod
    def _check_count(where: str, name: str, value: Any) -> int:
        if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < 1:
            raise EnvOptionError(f"{where} {name}={value!r}: expected an integer >= 1")
        return int(value)

    # -- gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        self._obs, self._done = None, True
        options = dict(options or {})
        unknown = sorted(set(options) - {"layout", "objects_per_scene"})
        if unknown:
            raise EnvOptionError(f"unknown reset option(s) {unknown}; use layout or objects_per_scene")
        layout = self._check_layout("reset option", options.get("layout", self.default_layout))
        count = self._check_count("reset option", "objects_per_scene", options.get("objects_per_scene", self.default_count))
        if count > len(self.object_pool):
            raise EnvOptionError(f"reset option objects_per_scene={count} but the pool has {len(self.object_pool)} objects")
        super().reset(seed=seed)
        rng = self.np_random
        names = [str(n) for n in rng.choice(self.object_pool, size=count, replace=False)]
        self._build(names, layout, rng)
        self._steps, self._fails = 0, 0
        self._max_steps = self.max_steps_option or 2 * count
        self._render_frame()
        self._done = not self._present
        self._obs = self._observation()
        info = {
            "layout": layout,
            "objects": list(self._drawn),
            "placed": [self._names[i] for i in self._present],
            "visib_fract": self.visibility(),
            "T_world_cam_mm": np.asarray(self.frame.T_world_cam, dtype=np.float64).copy(),
            "max_steps": self._max_steps,
        }
        return self._copy_obs(), info

    def step(self, action: Any) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise TasksError("call reset() first: step() needs an episode and none has been reset yet")
        if self._done:
            raise TasksError("the episode is over (the table is clear or it was stopped); call reset()")
        before = self.visibility()
        try:
            result = self._execute(action)
        except ActionError as exc:  # a bad action is a failed grasp, never an exception
            result = {"success": False, "reason": f"invalid_action: {exc}", "grasped": None, "aimed": None}
        self._steps += 1
        self._fails = 0 if result["success"] else self._fails + 1
        left = self._settle_and_prune()
        self._render_frame()
        self._obs = self._observation()
        terminated = not self._present or self._fails >= MAX_CONSECUTIVE_FAILURES
        truncated = not terminated and self._steps >= self._max_steps
        self._done = terminated or truncated
        aimed = result.get("aimed")
        info = {
            **result,
            "aimed_visib_fract": None if aimed is None else before.get(aimed),
            "visib_fract": self.visibility(),
            "left_scene": left,
            "remaining": len(self._present),
            "consecutive_failures": self._fails,
            "step": self._steps,
        }
        return self._copy_obs(), 1.0 if result["success"] else 0.0, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array" or self.frame is None:
            return None
        return self.frame.rgb.copy()

    def close(self) -> None:
        if self._generator is not None:
            self._generator.close()
        self._generator = None
        super().close()

    # -- the protocol ---------------------------------------------------------------------------
    @property
    def table_top_z_mm(self) -> float:
        return _TABLE_TOP_Z_M * 1000.0

    @property
    def remaining(self) -> list[str]:
        """Names of the objects still on the table."""
        return [self._names[i] for i in self._present]

    def visibility(self) -> dict[str, float]:
        """Visible fraction (BOP ``visib_fract``, from the renderer's masks) of each object on the table."""
        if self.frame is None:
            return {}
        return {inst.name: float(inst.visib_fract) for inst in self.frame.instances}

    def oracle_grasps(self) -> list[Any]:
        """Grasps from the ground-truth poses, best first: the pose-based planner on every object
        the camera sees (its visible mask keeps the others as obstacles)."""
        if self._obs is None:
            raise TasksError("call reset() first: oracle_grasps() needs an episode")
        from tasks.grasping.planners import GraspRequest, PosePlanner, sorted_by_score

        planner = PosePlanner()
        grasps = []
        for inst in self.frame.instances:
            if inst.px_count_visib == 0:
                continue
            request = GraspRequest(
                rgb=self.frame.rgb, depth_m=self.frame.depth_m, K=self.frame.K,
                T_world_cam_mm=self.frame.T_world_cam, table_z_mm=self.table_top_z_mm,
                target_mask=inst.mask_visib, pose=inst, object_model=self.library.get(inst.name),
            )
            grasps += planner.plan(request)
        return sorted_by_score(grasps)

    def _build(self, names: list[str], layout: str, rng: np.random.Generator) -> None:
        from sim_scenes.conventions import look_at_T_world_cam
        from sim_scenes.pick_scene import PlacedObject, build_pick_scene

        assets = [self.library.get(n) for n in names]
        poses = layout_poses(assets, layout, rng)
        kept = [(n, a, T) for n, a, T in zip(names, assets, poses, strict=True) if T is not None]
        if len(kept) < len(names):
            logger.debug("declutter: %d of %d objects found no room", len(names) - len(kept), len(names))
        self._names = [n for n, _, _ in kept]
        self._drawn = list(names)
        azimuth = float(rng.uniform(0.0, 2.0 * math.pi))
        elevation = math.radians(float(rng.uniform(45.0, 70.0)))
        distance = float(rng.uniform(0.55, 0.75))
        centre = np.array([0.0, 0.0, _TABLE_TOP_Z_M + 0.03])
        eye = centre + distance * np.array(
            [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)]
        )
        self._T_world_cam_m = look_at_T_world_cam(eye, centre)
        from sim_scenes.render import TableLook

        self._scene = build_pick_scene(
            [PlacedObject(a, T) for _, a, T in kept],
            table_size_xy_m=_TABLE_SIZE_XY_M,
            table_top_z_m=_TABLE_TOP_Z_M,
            table_thickness_m=TableLook().thickness_m,
            settle_s=0.0,
            robot=self.robot,
        )
        self._present = list(range(len(kept)))
        self._settle_and_prune()

    def _body_pose(self, i: int) -> np.ndarray:
        data, b = self._scene.data, self._scene.object_bodies[i]
        T = np.eye(4)
        T[:3, :3] = data.xmat[b].reshape(3, 3)
        T[:3, 3] = data.xpos[b]
        return T

    def _take_away(self, i: int) -> None:
        """Remove object ``i`` from the physics: no contacts, no gravity, far below the floor."""
        import mujoco

        scene = self._scene
        model, data, b = scene.model, scene.data, scene.object_bodies[i]
        geoms = np.nonzero(model.geom_bodyid == b)[0]
        model.geom_contype[geoms] = 0
        model.geom_conaffinity[geoms] = 0
        model.body_gravcomp[b] = 1.0
        adr = model.jnt_qposadr[model.body_jntadr[b]]
        dof = model.jnt_dofadr[model.body_jntadr[b]]
        data.qpos[adr : adr + 3] = [0.0, 0.0, -10.0 - i]
        data.qvel[dof : dof + 6] = 0.0
        mujoco.mj_forward(model, data)
        self._present.remove(i)

    def _settle_and_prune(self) -> list[str]:
        """Park the robot with the pads open, let the objects come to rest, take away those that left the scene."""
        import mujoco

        from sim_scenes.pick_scene import park_robot

        scene = self._scene
        model, data = scene.model, scene.data
        park_robot(scene)
        dt = float(model.opt.timestep)
        bodies = [scene.object_bodies[i] for i in self._present]
        dofs = np.concatenate(
            [np.arange(model.jnt_dofadr[model.body_jntadr[b]], model.jnt_dofadr[model.body_jntadr[b]] + 6) for b in bodies]
        ) if bodies else np.zeros(0, dtype=int)
        t = 0.0
        while t < _SETTLE_MAX_S and len(dofs):
            mujoco.mj_step(model, data, nstep=25)
            t += 25 * dt
            v = data.qvel[dofs].reshape(-1, 6)
            if t >= 0.2 and np.abs(v[:, :3]).max() < 0.005 and np.abs(v[:, 3:]).max() < 0.1:
                break
        left = []
        for i in list(self._present):
            p = self._body_pose(i)[:3, 3]
            if np.abs(p[:2]).max() > 0.5 * _WORKSPACE_M + _REACH_MARGIN_M or p[2] < _TABLE_TOP_Z_M - 0.01:
                left.append(self._names[i])
                self._take_away(i)
        return left

    def _render_frame(self) -> None:
        from sim_scenes.render import Lighting, TableLook
        from sim_scenes.scene import SceneConfig, SceneGenerator

        if self._generator is None:
            self._generator = SceneGenerator(self.library)
        config = SceneConfig(width=self.width, height=self.height, table_size_xy_m=_TABLE_SIZE_XY_M, table_height_m=_TABLE_TOP_Z_M)
        table = TableLook(size_xy_m=_TABLE_SIZE_XY_M, height_m=_TABLE_TOP_Z_M, texture="wood")
        poses = {self._names[i]: self._body_pose(i) for i in self._present}
        if not poses:  # a clear table: an image of the table alone
            self.frame = _empty_frame(self._generator, self._T_world_cam_m, config, table)
            return
        self.frame = self._generator.render_poses(poses, self._T_world_cam_m, config=config, table=table, lighting=Lighting())

    def _observation(self) -> dict[str, Any]:
        frame = self.frame
        return {
            "rgb": np.ascontiguousarray(frame.rgb, dtype=np.uint8),
            "depth": np.ascontiguousarray(frame.depth_m, dtype=np.float32),
            "K": np.asarray(frame.K, dtype=np.float64).copy(),
            "T_world_cam_mm": np.asarray(frame.T_world_cam, dtype=np.float64).copy(),
            "table_z_mm": np.array([self.table_top_z_mm], dtype=np.float64),
        }

    def _copy_obs(self) -> dict[str, Any]:
        assert self._obs is not None
        return {k: np.copy(v) for k, v in self._obs.items()}

    def first_reachable(self, actions: Sequence[Any]) -> int | None:
        """Index of the first grasp action (a planner's ranked grasps) the robot can reach, by inverse
        kinematics alone (the episode is not advanced); None if none is. The floating gripper
        reaches any well-formed grasp in the workspace."""
        if self._obs is None:
            raise TasksError("call reset() first: first_reachable() needs an episode")
        from tasks.envs.pick_env import first_reachable_action

        return first_reachable_action(self._scene, actions, self._world_grasp)

    def _world_grasp(self, action: Any) -> tuple[np.ndarray, float]:
        """A checked grasp action as (T_world_grasp (4, 4), metres; opening_mm), or ``ActionError``."""
        from tasks.envs.pick_env import validate_grasp_action

        R, t_mm, opening = validate_grasp_action(action)
        T_cam_grasp = np.eye(4)
        T_cam_grasp[:3, :3] = R
        T_cam_grasp[:3, 3] = t_mm
        T_world_grasp = np.asarray(self.frame.T_world_cam, dtype=np.float64) @ T_cam_grasp
        T_world_grasp[:3, 3] /= 1000.0
        tcp = T_world_grasp[:3, 3]
        reach = 0.5 * _WORKSPACE_M + _REACH_MARGIN_M
        if max(abs(tcp[0]), abs(tcp[1])) > reach or not _TABLE_TOP_Z_M - 0.02 <= tcp[2] <= _TABLE_TOP_Z_M + 0.6:
            raise ActionError(
                f"out_of_workspace: the grasp TCP at world ({tcp[0]:.2f}, {tcp[1]:.2f}, {tcp[2]:.2f}) m is outside the "
                f"workspace (|x|, |y| <= {reach:.2f} m, up to 0.6 m above the table); t_mm is in the camera frame, in mm"
            )
        return T_world_grasp, opening

    def _execute(self, action: Any) -> dict[str, Any]:
        from tasks.grasping.pick import execute_in_scene

        T_world_grasp, opening = self._world_grasp(action)
        aimed = self._nearest(T_world_grasp[:3, 3])
        scene = self._scene
        bodies = [scene.object_bodies[i] for i in self._present]
        result = execute_in_scene(scene, T_world_grasp, opening, bodies)
        grasped = None
        if result.success:
            i = scene.object_bodies.index(result.held_body)
            grasped = self._names[i]
            self._take_away(i)
        return {
            "success": bool(result.success),
            "reason": result.reason,
            "grasped": grasped,
            "aimed": grasped or aimed,
            "lift_height_m": float(result.lift_height_m),
            "clutter_contacts": list(result.clutter_contacts),
            "support_contact": bool(result.support_contact),
            "sim_time_s": float(result.sim_time_s),
        }

    def _nearest(self, tcp_m: np.ndarray) -> str | None:
        """The object on the table whose collision geometry lies nearest the TCP (world, m)."""
        best, best_d = None, math.inf
        for i in self._present:
            T = self._body_pose(i)
            pts = np.asarray(self.library.get(self._names[i]).collision_points_m) @ T[:3, :3].T + T[:3, 3]
            d = float(np.linalg.norm(pts - tcp_m, axis=1).min())
            if d < best_d:
                best, best_d = self._names[i], d
        return best


def _empty_frame(generator: Any, T_world_cam_m: np.ndarray, config: Any, table: Any) -> Any:
    """The table alone: the renderer's RGB-D with no object in view."""
    from sim_scenes.conventions import MM_PER_M
    from sim_scenes.render import Lighting
    from sim_scenes.types import Frame

    renderer = generator.renderer(config.width, config.height)
    renderer.set_camera(T_world_cam_m, config.K, config.width, config.height)
    renderer.set_scene({}, table, Lighting())
    rgb, depth = renderer.render_rgbd()
    T_mm = np.asarray(T_world_cam_m, dtype=np.float64).copy()
    T_mm[:3, 3] *= MM_PER_M
    return Frame(
        rgb=rgb, depth_m=depth.astype(np.float32), segmentation=np.full(depth.shape, -1, dtype=np.int32),
        K=config.K, T_world_cam=T_mm, instances=(), target_index=None, meta={"objects": []},
    )
