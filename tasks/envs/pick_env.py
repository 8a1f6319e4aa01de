"""``waldo/OccludedPick-v0``: pick up a partly hidden object with a free-floating Robotiq 2F-85."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from tasks.envs.pose_env import MAX_T_MM, OccludedSceneEnv, action_array, action_pose
from tasks.errors import ActionError, TasksError

__all__ = ["OccludedPickEnv", "PICKABLE_OBJECTS", "validate_grasp_action"]

logger = logging.getLogger(__name__)

#: Default target pool: built-in objects with an executable oracle grasp in at least half of their
#: rest poses and >= 90 % oracle success there (10 fully visible single-object episodes each,
#: ``python -m bench.envs --oracle``). The others are too wide for the 85 mm opening in
#: most stable poses (master chef can, cracker / sugar / pudding / macaroni boxes, wood block,
#: mustard and bleach bottles, tuna and potted-meat cans, black bowl), too heavy for their only
#: narrow part (frying pan: every grasp has too long a lever arm), or slip out (pitcher handle,
#: plate rim). Any library object can still be requested with ``object=``.
PICKABLE_OBJECTS: tuple[str, ...] = (
    "005_tomato_soup_can",
    "009_gelatin_box",
    "011_banana",
    "024_bowl",
    "025_mug",
    "035_power_drill",
    "037_scissors",
    "040_large_marker",
    "051_large_clamp",
    "052_extra_large_clamp",
    "061_foam_brick",
    "alphabet_soup",
    "bbq_sauce",
    "butter",
    "chocolate_pudding",
    "cookies",
    "cream_cheese",
    "ketchup",
    "milk",
    "orange_juice",
    "popcorn",
    "salad_dressing",
    "tomato_sauce",
    "basket",
    "glazed_rim_porcelain_ramekin",
    "white_bowl",
)

#: Workspace of a grasp's TCP around the table: this far beyond its edges (m), and up to
#: ``_WORKSPACE_HEIGHT_M`` above its top.
_WORKSPACE_MARGIN_M = 0.10
_WORKSPACE_HEIGHT_M = 0.6


def validate_grasp_action(action: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, float]:
    """(R_cam_grasp (3, 3), t_cam_grasp_mm (3,), opening_mm) from a grasp action, or ``ActionError``."""
    R, t = action_pose(action, ("R", "t_mm", "opening_mm"), "R (3x3), t_mm (3,), opening_mm (1,)")
    opening = float(action_array(action, "opening_mm", (1,), "one number in [0, 85] mm")[0])
    if not 0.0 <= opening <= 85.0:
        raise ActionError(f"opening_mm={opening}; expected one number in [0, 85] mm")
    return R, t, opening


class OccludedPickEnv(OccludedSceneEnv):
    """Pick up the target object, seen partly hidden, with a free-floating Robotiq 2F-85.

    **Task Description.** One step per episode. The observation is the pose env's (RGB-D, K,
    the target's visible mask, its id). The action is a grasp in the **OpenCV camera frame, mm**:
    a Dict with ``R`` (3, 3) -- the grasp frame's axes as columns: x = closing axis (pad to
    pad), y = z x x, z = **approach axis** (the gripper moves along +z towards the object,
    fingertips point along +z) --, ``t_mm`` (3,) the TCP (midway between the pads' centres at
    the commanded opening), and ``opening_mm`` (1,) the pad gap before closing (0..85 mm). The
    environment then simulates, with real contact physics and no welding: pre-grasp 10 cm back
    along the approach axis, approach, close, lift 15 cm, hold 1 s (~2.8 s simulated, bounded).
    ``tasks.grasping.candidates.grasp_from_pose(pose, asset, info["T_world_cam_mm"], table_z)`` turns a pose
    estimate into such an action; ``oracle_action()`` does so from the ground-truth pose.

    **Randomizations.** As ``OccludedPose-v0``; the default target pool is
    ``PICKABLE_OBJECTS`` (objects that fit the gripper).

    **Success Conditions.** success = the target's centre of mass ends >= 10 cm above its rest
    height AND it touches both fingers; reward = 1.0 on success else 0.0. ``info``:
    ``lift_height_m``, ``left_contact``, ``right_contact``, ``clutter_contacts`` (names of other
    objects the gripper touched), ``support_contact`` (touched the table), ``sim_time_s``,
    ``reason`` ("" on success), ``gripper_path_world_m`` (T, 3) the wrist's path (and ``robot`` with the arm). A malformed
    action (not numeric, wrong shape, NaN, non-orthonormal ``R``, opening outside 0..85 mm) or a TCP outside the workspace (10 cm around the table, up to 60 cm above it) ends
    the episode as a failure with the reason; a pre-grasp pose inside an object fails at once.

    **Robot.** ``robot="floating"`` (default): the free-floating gripper, placed at the pre-grasp.
    ``robot="ur5e"``: the same 2F-85 on a UR5e beside the table (``sim_scenes.arm``) that moves
    from home to the pre-grasp in joint space first (``tasks.grasping.arm_pick``): a grasp out of its reach
    fails with reason ``unreachable``, the arm hitting the table or an object before the grasp with
    ``arm_collision``. ``first_reachable(actions)`` picks the first of a planner's ranked grasps
    the robot can reach.
    """

    def __init__(self, robot: str = "floating", **kwargs: Any) -> None:
        from tasks.grasping.pick import check_robot

        self.robot = check_robot("OccludedPickEnv option", robot)
        super().__init__(**kwargs)
        self.action_space = spaces.Dict(
            {
                "R": spaces.Box(-1.0, 1.0, (3, 3), np.float64),
                "t_mm": spaces.Box(-MAX_T_MM, MAX_T_MM, (3,), np.float64),
                "opening_mm": spaces.Box(0.0, 85.0, (1,), np.float64),
            }
        )
        self.pick_scene: Any = None
        self._renderer: Any = None
        self._renderer_model: Any = None
        self._table: tuple[tuple[float, float], float, float] = ((1.2, 0.8), 0.75, 0.04)

    def _default_objects(self) -> list[str | int]:
        return [n for n in PICKABLE_OBJECTS if n in self.library]

    def _initialize_episode(self, rng: np.random.Generator, options: Mapping[str, Any]) -> None:
        """Rebuild the frame's scene as physics (library collision parts at the GT poses) plus the gripper."""
        from sim_scenes.pick_scene import PlacedObject, build_pick_scene

        frame = self.frame
        T_world_cam_m = np.asarray(frame.T_world_cam, dtype=np.float64).copy()
        T_world_cam_m[:3, 3] /= 1000.0
        placed = []
        for inst in frame.instances:
            T_cam_obj = np.eye(4)
            T_cam_obj[:3, :3] = inst.R_cam_obj
            T_cam_obj[:3, 3] = np.asarray(inst.t_cam_obj_mm) / 1000.0
            placed.append(PlacedObject(self.library.get(int(inst.obj_id)), T_world_cam_m @ T_cam_obj))
        self._table = _table_of(frame)
        size_xy, top_z, thickness = self._table
        from sim_scenes.conventions import fovy_deg_from_intrinsics

        self.pick_scene = build_pick_scene(
            placed,
            table_size_xy_m=size_xy,
            table_top_z_m=top_z,
            table_thickness_m=thickness,
            T_world_cam_m=T_world_cam_m,
            camera_fovy_deg=fovy_deg_from_intrinsics(frame.K, frame.height),
            robot=self.robot,
        )
        self._last_result: dict[str, Any] | None = None

    @property
    def table_top_z_mm(self) -> float:
        """Height of the table top in the world (mm)."""
        return self._table[1] * 1000.0

    def oracle_action(self, avoid_clutter: bool = True) -> dict[str, np.ndarray] | None:
        """The best grasp from the ground-truth pose as an action (None if the object admits none).

        With ``avoid_clutter`` the grasp also keeps clear of everything else the depth image
        shows (``tasks.grasping.candidates.obstacle_points_from_depth``), as a perception pipeline could.
        """
        self._require_episode("oracle_action()")
        from tasks.grasping.candidates import grasp_from_pose, obstacle_points_from_depth

        frame = self.frame
        obstacles = None
        if avoid_clutter:
            obstacles = obstacle_points_from_depth(
                frame.depth_m, frame.K, frame.target.mask_visib, frame.T_world_cam, self.table_top_z_mm
            )
        grasp = grasp_from_pose(
            frame.target,
            self.target_asset,
            frame.T_world_cam,
            self.table_top_z_mm,
            obstacles_cam_mm=obstacles,
        )
        return None if grasp is None else grasp.to_action()

    def first_reachable(self, actions: Sequence[Mapping[str, Any]]) -> int | None:
        """Index of the first grasp action (a planner's ranked grasps) the robot can reach, by inverse
        kinematics alone (no physics, the episode is not advanced); None if none is. The floating
        gripper reaches any well-formed grasp in the workspace."""
        self._require_episode("first_reachable()")
        return first_reachable_action(self.pick_scene, actions, self._world_grasp)

    def _world_grasp(self, action: Mapping[str, Any]) -> tuple[np.ndarray, float]:
        """A checked grasp action as (T_world_grasp (4, 4), metres; opening_mm), or ``ActionError``."""
        R, t_mm, opening = validate_grasp_action(action)
        T_cam_grasp = np.eye(4)
        T_cam_grasp[:3, :3] = R
        T_cam_grasp[:3, 3] = t_mm
        T_world_grasp = np.asarray(self.frame.T_world_cam, dtype=np.float64) @ T_cam_grasp
        T_world_grasp[:3, 3] /= 1000.0
        self._check_workspace(T_world_grasp[:3, 3])
        return T_world_grasp, opening

    def evaluate(self, action: Mapping[str, Any]) -> dict[str, Any]:
        """Execute a grasp action and judge it (see the class docstring)."""
        from tasks.grasping.pick import execute_in_scene

        T_world_grasp, opening = self._world_grasp(action)
        scene = self.pick_scene
        target_body = scene.object_bodies[int(self.frame.target_index)]
        path: list[np.ndarray] = []  # the wrist's world position every 20 physics steps

        def record(_sim_time_s: float) -> None:
            path.append(scene.gripper.wrist_pose(scene.data)[:3, 3].copy())

        result = execute_in_scene(scene, T_world_grasp, opening, target_body, on_step=record)
        out = {
            "success": bool(result.success),
            "reward": 1.0 if result.success else 0.0,
            "reason": result.reason,
            "lift_height_m": float(result.lift_height_m),
            "left_contact": bool(result.left_contact),
            "right_contact": bool(result.right_contact),
            "clutter_contacts": list(result.clutter_contacts),
            "support_contact": bool(result.support_contact),
            "sim_time_s": float(result.sim_time_s),
            "T_world_grasp_m": T_world_grasp,
            "gripper_path_world_m": np.asarray(path, dtype=np.float64).reshape(-1, 3),
        }
        if self.robot != "floating":  # the floating gripper's info stays as it always was
            out["robot"] = self.robot
        return out

    def _check_workspace(self, p_world_m: np.ndarray) -> None:
        (sx, sy), top_z, _ = self._table
        x, y, z = (float(v) for v in p_world_m)
        if (
            abs(x) > 0.5 * sx + _WORKSPACE_MARGIN_M
            or abs(y) > 0.5 * sy + _WORKSPACE_MARGIN_M
            or not top_z - 0.02 <= z <= top_z + _WORKSPACE_HEIGHT_M
        ):
            raise ActionError(
                f"out_of_workspace: the grasp TCP at world ({x:.2f}, {y:.2f}, {z:.2f}) m is outside the "
                f"table's workspace (|x| <= {0.5 * sx + _WORKSPACE_MARGIN_M:.2f}, |y| <= "
                f"{0.5 * sy + _WORKSPACE_MARGIN_M:.2f}, z in [{top_z - 0.02:.2f}, {top_z + _WORKSPACE_HEIGHT_M:.2f}]); "
                "t_mm is in the camera frame, in mm"
            )

    def render(self) -> np.ndarray | None:
        """The physics scene (collision geometry and the gripper) from the observation camera."""
        if self.render_mode != "rgb_array" or self.pick_scene is None:
            return None
        import mujoco

        scene = self.pick_scene
        if self._renderer is None or self._renderer_model is not scene.model:
            if self._renderer is not None:
                self._renderer.close()
            self._renderer = mujoco.Renderer(scene.model, self.height, self.width)
            self._renderer_model = scene.model
        option = mujoco.MjvOption()
        option.geomgroup[:] = 1  # collision geoms (group 3) carry the objects' colours
        self._renderer.update_scene(scene.data, camera="obs_camera", scene_option=option)
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = None
        super().close()


def _table_of(frame: Any) -> tuple[tuple[float, float], float, float]:
    """(size_xy_m, top_z_m, thickness_m) of the frame's table, from its recorded ``SceneConfig``."""
    from sim_scenes.render import TableLook

    config = frame.meta.get("config") if isinstance(frame.meta, Mapping) else None
    if not isinstance(config, Mapping) or "table_height_m" not in config:
        raise TasksError(
            "the frame's meta has no config with table_height_m; the pick env needs the table geometry"
        )
    size = tuple(float(v) for v in config["table_size_xy_m"])
    return (size[0], size[1]), float(config["table_height_m"]), float(TableLook().thickness_m)


def first_reachable_action(scene: Any, actions: Sequence[Any], world_grasp: Any) -> int | None:
    """Index of the first of ``actions`` whose grasp the scene's robot reaches (inverse kinematics
    alone, nothing is advanced), or None. ``world_grasp(action)`` turns an action into
    (T_world_grasp (4, 4) metres, opening_mm) or raises ``ActionError``; malformed ones are skipped."""
    from tasks.grasping.pick import grasp_reachable

    for k, action in enumerate(actions):
        try:
            T_world_grasp, opening = world_grasp(action)
        except ActionError:
            continue
        if grasp_reachable(scene, T_world_grasp, opening):
            return k
    return None
