"""Execute one grasp with a UR5e carrying the 2F-85 (``sim_scenes.arm``) and judge it.

The free-floating gripper (``tasks.grasping.pick``) is placed at the pre-grasp; an arm has to get there.
The sequence, all of it simulated with contacts against the table and every object:

1. **plan** -- inverse kinematics (``sim_scenes.arm.solve_ik``) for the pre-grasp (``pregrasp_standoff_m``
   back along the approach axis), for waypoints every ``WAYPOINT_SPACING_M`` down the approach to the
   grasp, and up the 15 cm lift, each seeded from the one before so the arm stays on one branch. If
   any fails within the tolerances (the pose is out of reach or needs a joint past its limit), or a
   step between waypoints jumps more than ``MAX_WAYPOINT_STEP_RAD`` in a joint (a singularity or a
   branch change on the way), the attempt fails at once with reason ``unreachable``.
2. **pre-grasp check** -- the arm at the pre-grasp configuration must not intersect anything
   (``pregrasp_collision``, as for the floating gripper; the arm's links count).
3. **transit** -- from home (``sim_scenes.arm.HOME_Q_RAD``) to the pre-grasp, interpolated in joint
   space (minimum-jerk, the slowest joint at ``TRANSIT_SPEED_RAD_S``). Any contact of the arm or
   the gripper with the table or an object ends the attempt (``arm_collision``).
4. **approach** along the waypoints; the arm's links (not the fingers) touching the table or
   clutter end it (``arm_collision``). Then **close**, **lift** along its waypoints, **hold**,
   judged as the floating gripper's picks are (``tasks.grasping.pick.execute_grasp``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from sim_scenes.arm import IK_ANGLE_TOL_DEG, IK_POSITION_TOL_MM, IkResult, Ur5e
from sim_scenes.pick_scene import geom_name
from tasks.grasping.pick import (
    PickAttempt,
    PickParams,
    PickResult,
    checked_grasp,
    smoothstep,
    wrist_from_grasp,
)

__all__ = [
    "MAX_WAYPOINT_STEP_RAD",
    "TRANSIT_SPEED_RAD_S",
    "WAYPOINT_SPACING_M",
    "ArmPlan",
    "execute_arm_grasp",
    "plan_arm_grasp",
]

#: Cartesian waypoints along the approach and the lift are this far apart (m): the joint-space
#: interpolation between two keeps the TCP within ~0.1 mm of the straight line.
WAYPOINT_SPACING_M = 0.02
#: A joint moving more than this between neighbouring waypoints (rad) means the path crosses a
#: singularity or changes branch: not a straight approach.
MAX_WAYPOINT_STEP_RAD = 0.5
#: The slowest joint's mean speed on the way from home to the pre-grasp (rad/s), and the least time.
TRANSIT_SPEED_RAD_S = 1.0
_MIN_TRANSIT_S = 0.5


@dataclass(frozen=True)
class ArmPlan:
    """Joint-space plan of one arm pick. reachable: every pose solved; reason: why not (starting
    ``unreachable:``). q_pre: (6,) pre-grasp configuration; approach / lift: (K, 6) waypoints from
    the pre-grasp down to the grasp and from the grasp up; worst: the IK result that failed or
    came closest to failing (its errors are the plan's worst)."""

    reachable: bool
    reason: str
    q_pre: np.ndarray
    approach: np.ndarray
    lift: np.ndarray
    worst: IkResult


def _line(T_from: np.ndarray, T_to: np.ndarray) -> list[np.ndarray]:
    """Poses from ``T_from`` (excluded) to ``T_to`` (included), same orientation, <= WAYPOINT_SPACING_M apart."""
    d = float(np.linalg.norm(T_to[:3, 3] - T_from[:3, 3]))
    n = max(1, math.ceil(d / WAYPOINT_SPACING_M))
    out = []
    for k in range(1, n + 1):
        T = T_to.copy()
        T[:3, 3] = T_from[:3, 3] + (k / n) * (T_to[:3, 3] - T_from[:3, 3])
        out.append(T)
    return out


def plan_arm_grasp(
    data: mujoco.MjData,
    arm: Ur5e,
    T_world_grasp_m: np.ndarray,
    opening_mm: float,
    params: PickParams | None = None,
    seed: int = 0,
) -> ArmPlan:
    """Inverse kinematics for the pre-grasp, the approach and the lift of one grasp (no physics).

    ``T_world_grasp_m`` / ``opening_mm`` as in ``tasks.grasping.pick.execute_grasp``. The pre-grasp is
    solved from home, then with seeded restarts (``seed``); every waypoint after it from its
    predecessor only. ``data`` is not changed.
    """
    params = params or PickParams()
    T, opening_mm = checked_grasp(T_world_grasp_m, opening_mm)
    T_wrist = wrist_from_grasp(arm.hand, T, opening_mm)
    T_pre = T_wrist.copy()
    T_pre[:3, 3] -= T[:3, 2] * params.pregrasp_standoff_m
    T_lift = T_wrist.copy()
    T_lift[2, 3] += params.lift_m
    empty = np.zeros((0, 6))

    def unreachable(what: str, ik: IkResult, q_pre: np.ndarray) -> ArmPlan:
        reason = (
            f"unreachable: no UR5e configuration within {IK_POSITION_TOL_MM:g} mm / {IK_ANGLE_TOL_DEG:g} deg puts the "
            f"gripper at the {what} (closest {ik.position_error_mm:.1f} mm, {ik.angle_error_deg:.1f} deg off)"
        )
        return ArmPlan(False, reason, q_pre, empty, empty, ik)

    pre = arm.solve_ik(data, T_pre, q_init=arm.home_q, seed=seed)
    if not pre.success:
        return unreachable("pre-grasp", pre, pre.q)
    worst = pre
    paths: list[np.ndarray] = []
    q = pre.q
    for label, poses in (("grasp", _line(T_pre, T_wrist)), ("lift", _line(T_wrist, T_lift))):
        path = []
        for T_way in poses:
            ik = arm.solve_ik(data, T_way, q_init=q, restarts=0)
            if not ik.success:
                return unreachable(f"{label} (on the straight {'approach' if label == 'grasp' else 'lift'})", ik, pre.q)
            jump = float(np.abs(ik.q - q).max())
            if jump > MAX_WAYPOINT_STEP_RAD:
                reason = (
                    f"unreachable: the straight {'approach' if label == 'grasp' else 'lift'} needs a joint to swing "
                    f"{math.degrees(jump):.0f} deg within {WAYPOINT_SPACING_M * 100:.0f} cm (a singularity on the way)"
                )
                return ArmPlan(False, reason, pre.q, empty, empty, ik)
            if ik.position_error_mm > worst.position_error_mm:
                worst = ik
            path.append(ik.q)
            q = ik.q
        paths.append(np.array(path))
    return ArmPlan(True, "", pre.q, paths[0], paths[1], worst)


def _along(start: np.ndarray, waypoints: np.ndarray) -> Callable[[float], np.ndarray]:
    """Joint targets over progress s in [0, 1]: minimum-jerk in time, piecewise linear through the waypoints."""
    points = np.vstack([start[None], waypoints])

    def at(s: float) -> np.ndarray:
        u = smoothstep(s) * (len(points) - 1)
        k = min(int(u), len(points) - 2)
        return points[k] + (u - k) * (points[k + 1] - points[k])

    return at


class _Tracking:
    """Joint commands that track a reference path without the servos' lag: each reference ``q`` is
    sent with the velocity feed-forward ``servo_lag_s x dq/dt`` (a PD tracking law on P-D servos)."""

    def __init__(self, arm: Ur5e, dt_s: float) -> None:
        self.arm, self.dt_s = arm, dt_s
        self.previous: np.ndarray | None = None

    def __call__(self, data: mujoco.MjData, q: np.ndarray) -> None:
        velocity = np.zeros_like(q) if self.previous is None else (q - self.previous) / self.dt_s
        self.previous = np.array(q, dtype=np.float64)
        self.arm.set_joint_targets(data, q + self.arm.servo_lag_s * velocity)


def execute_arm_grasp(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    arm: Ur5e,
    T_world_grasp_m: np.ndarray,
    opening_mm: float,
    target_body: int | Sequence[int],
    support_geoms: Iterable[int] = (),
    params: PickParams | None = None,
    on_step: Callable[[float], None] | None = None,
    on_step_every: int = 20,
    seed: int = 0,
) -> PickResult:
    """Plan, move from home, approach, close, lift and hold with the arm; return the judged outcome.

    Arguments and result as ``tasks.grasping.pick.execute_grasp`` (the module docstring lists the arm's
    own failure reasons, ``unreachable`` and ``arm_collision``); ``seed`` seeds the IK restarts.
    The arm starts at home, at rest, pads at ``opening_mm``. ``data`` is advanced in place.
    """
    params = params or PickParams()
    T, opening_mm = checked_grasp(T_world_grasp_m, opening_mm)
    attempt = PickAttempt(model, data, arm.hand, target_body, support_geoms, params, on_step, on_step_every,
                       robot_geoms=arm.geoms)
    arm.teleport(data, arm.home_q, opening_mm)
    attempt.start()
    plan = plan_arm_grasp(data, arm, T, opening_mm, params, seed=seed)
    if not plan.reachable:
        return attempt.failure(plan.reason, set())

    # The pre-grasp configuration checked in a copy of the state: the arm is not teleported there.
    probe = mujoco.MjData(model)
    probe.qpos[:], probe.ctrl[:] = data.qpos, data.ctrl
    arm.teleport(probe, plan.q_pre, opening_mm)
    collision = attempt.pregrasp_collision(arm.geoms, probe)
    if collision is not None:
        return collision

    def touching(geoms: frozenset[int], where: str) -> Callable[[], str]:
        def stop() -> str:
            hits = set()
            for i in range(data.ncon):
                c = data.contact[i]
                g1, g2 = int(c.geom1), int(c.geom2)
                if (g1 in geoms) and g2 not in arm.geoms:
                    hits.add(g2)
                elif (g2 in geoms) and g1 not in arm.geoms:
                    hits.add(g1)
            if not hits:
                return ""
            return f"arm_collision: the {'arm' if geoms is arm.link_geoms else 'robot'} touched " \
                   f"{', '.join(sorted(geom_name(model, g) for g in hits))} {where}"
        return stop

    drive = _Tracking(arm, float(model.opt.timestep))
    home = arm.home_q
    transit_s = max(_MIN_TRANSIT_S, float(np.abs(plan.q_pre - home).max()) / TRANSIT_SPEED_RAD_S)
    attempt.phase("transit", transit_s, lambda s: home + smoothstep(s) * (plan.q_pre - home), drive,
                  stop=touching(arm.geoms, "on its way to the pre-grasp"))
    attempt.phase("approach", params.approach_s, _along(plan.q_pre, plan.approach), drive,
                  stop=touching(arm.link_geoms, "during the approach"))
    attempt.phase("settle", 0.1, lambda s: None, drive)
    arm.hand.close(data)
    attempt.phase("close", params.close_s, lambda s: None, drive)
    attempt.phase("lift", params.lift_s, _along(plan.approach[-1], plan.lift), drive)
    attempt.phase("hold", params.hold_s, lambda s: None, drive)
    return attempt.judge()
