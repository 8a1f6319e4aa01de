"""Execute one grasp with the free-floating 2F-85 in a pick scene and judge it.

The scene (table, objects, robot) is built by ``sim_scenes.pick_scene.build_pick_scene``; this
module steps the attempt and decides its outcome.

The sequence (bounded simulated time, ~3 s with the defaults):

1. **pre-grasp** -- the gripper is placed (teleported, at rest) ``pregrasp_standoff_m`` back
   along the approach axis from the grasp pose, pads at the commanded opening. If it would
   start in contact with anything the attempt fails at once (reason ``pregrasp_collision``).
2. **approach** -- the wrist servos move it along the approach axis to the grasp pose.
3. **close** -- the fingers close with the actuator's force limit.
4. **lift** -- the wrist rises ``lift_m`` (15 cm) straight up in the world.
5. **hold** -- ``hold_s`` (1 s) at the top.

Success: the target's centre of mass ends at least ``success_lift_m`` (10 cm) above its rest
height *and* the target touches both fingers. Only contact forces hold the object.

Grasp frame (the ``T_world_grasp`` argument, metres): origin at the TCP -- the point midway
between the two pads' centres at the commanded opening --, +z the approach axis (the gripper
moves along +z towards the object, fingertips point along +z), +x the closing axis.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim_scenes.gripper import MAX_OPENING_MM, Gripper, Hand
from sim_scenes.pick_scene import ROBOTS, PickScene, body_names, geom_name
from tasks.errors import ActionError, EnvOptionError, TasksError

__all__ = [
    "PickAttempt",
    "PickParams",
    "PickResult",
    "check_robot",
    "checked_grasp",
    "execute_grasp",
    "execute_in_scene",
    "grasp_reachable",
    "smoothstep",
    "wrist_from_grasp",
]


def check_robot(where: str, robot: object) -> str:
    """``robot`` if it names one of ``sim_scenes.pick_scene.ROBOTS`` (what executes the grasps: the
    free-floating 2F-85, or the 2F-85 on a UR5e beside the table, ``tasks.grasping.arm_pick``), else
    ``EnvOptionError`` naming the choices."""
    if robot not in ROBOTS:
        raise EnvOptionError(f"{where} robot={robot!r}: expected one of {list(ROBOTS)}")
    return str(robot)


@dataclass(frozen=True)
class PickParams:
    """Timing and thresholds of one pick attempt (seconds of simulated time, metres)."""

    pregrasp_standoff_m: float = 0.10
    approach_s: float = 0.45
    close_s: float = 0.6
    lift_m: float = 0.15
    lift_s: float = 0.6
    hold_s: float = 1.0
    success_lift_m: float = 0.10
    #: Pre-grasp contacts deeper than this count as a collision (MuJoCo reports near contacts too).
    pregrasp_penetration_tol_m: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("pregrasp_standoff_m", "approach_s", "close_s", "lift_m", "lift_s", "hold_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ActionError(f"PickParams.{name}={value!r}; expected a finite value >= 0")

    @property
    def total_s(self) -> float:
        """Upper bound of the simulated time of one attempt."""
        return self.approach_s + 0.1 + self.close_s + self.lift_s + self.hold_s


@dataclass(frozen=True)
class PickResult:
    """Outcome of one pick attempt.

    lift_height_m: final height of the target's centre of mass above its rest height.
    left_contact / right_contact: the target touches that finger at the end of the hold.
    clutter_contacts: names of the other bodies (clutter objects) the gripper touched at any time.
    support_contact: the gripper touched the table / support at any time.
    sim_time_s: simulated seconds used. reason: "" on success, else why it failed.
    """

    success: bool
    lift_height_m: float
    left_contact: bool
    right_contact: bool
    clutter_contacts: tuple[str, ...]
    support_contact: bool
    sim_time_s: float
    reason: str = ""
    phases_s: dict[str, float] = field(default_factory=dict)
    #: The body judged: the target, or of several candidate targets the one held.
    held_body: int = -1


def execute_in_scene(
    scene: PickScene,
    T_world_grasp_m: np.ndarray,
    opening_mm: float,
    target_body: int | Sequence[int],
    params: PickParams | None = None,
    on_step: Callable[[float], None] | None = None,
    on_step_every: int = 20,
) -> PickResult:
    """One grasp in a pick scene by its robot: ``execute_grasp`` for the floating gripper,
    ``tasks.grasping.arm_pick.execute_arm_grasp`` for the arm (the table as the support)."""
    if scene.arm is None:
        return execute_grasp(scene.model, scene.data, scene.gripper, T_world_grasp_m, opening_mm, target_body,  # type: ignore[arg-type]
                             scene.support_geoms, params, on_step, on_step_every)
    from tasks.grasping.arm_pick import execute_arm_grasp

    return execute_arm_grasp(scene.model, scene.data, scene.arm, T_world_grasp_m, opening_mm, target_body,
                             scene.support_geoms, params, on_step, on_step_every)


def grasp_reachable(scene: PickScene, T_world_grasp_m: np.ndarray, opening_mm: float) -> bool:
    """Whether the scene's robot can reach the grasp (inverse kinematics only, no physics): always
    for the floating gripper; for the arm, ``tasks.grasping.arm_pick.plan_arm_grasp`` succeeds."""
    if scene.arm is None:
        return True
    from tasks.grasping.arm_pick import plan_arm_grasp

    return plan_arm_grasp(scene.data, scene.arm, T_world_grasp_m, opening_mm).reachable


def wrist_from_grasp(gripper: Hand, T_world_grasp_m: np.ndarray, opening_mm: float) -> np.ndarray:
    """Wrist pose (4x4, m) that puts the TCP at ``T_world_grasp_m`` with the pads ``opening_mm`` apart."""
    T = np.array(T_world_grasp_m, dtype=np.float64)
    T[:3, 3] -= T[:3, 2] * gripper.tcp_depth_m(opening_mm)
    return T


def smoothstep(s: float) -> float:
    """Minimum-jerk profile 0 -> 1 (zero velocity and acceleration at both ends)."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def execute_grasp(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    gripper: Gripper,
    T_world_grasp_m: np.ndarray,
    opening_mm: float,
    target_body: int | Sequence[int],
    support_geoms: Iterable[int] = (),
    params: PickParams | None = None,
    on_step: Callable[[float], None] | None = None,
    on_step_every: int = 20,
) -> PickResult:
    """Run pre-grasp, approach, close, lift and hold; return the judged outcome.

    ``T_world_grasp_m``: (4, 4) grasp pose in the world, metres (frame in the module docstring).
    ``opening_mm``: pad gap at pre-grasp, clamped to [0, 85]. ``target_body``: body id of the
    object to lift, or several (clutter clearing: any of them may be taken): the result judges
    the one held between both fingers that rose most, else the one that rose most
    (``PickResult.held_body``); the others count as clutter only when touched. ``support_geoms``: geoms of the table (touching them is reported apart from
    clutter). ``on_step(sim_time_s)`` is called every ``on_step_every`` physics steps (e.g. to
    record video frames). ``data`` is advanced in place.
    """
    params = params or PickParams()
    T, opening_mm = checked_grasp(T_world_grasp_m, opening_mm)
    attempt = PickAttempt(model, data, gripper, target_body, support_geoms, params, on_step, on_step_every)

    T_wrist = wrist_from_grasp(gripper, T, opening_mm)
    T_pre = T_wrist.copy()
    T_pre[:3, 3] -= T[:3, 2] * params.pregrasp_standoff_m
    gripper.teleport(data, T_pre, opening_mm)
    attempt.start()
    collision = attempt.pregrasp_collision(gripper.geoms)
    if collision is not None:
        return collision

    q_pre = gripper.joints_from_T(T_pre)
    q_grasp = gripper.joints_from_T(T_wrist)
    q_grasp[3:] = q_pre[3:]  # same orientation; avoid a branch jump in the Euler angles
    q_lift = q_grasp.copy()
    q_lift[2] += params.lift_m

    drive = gripper.set_wrist_joint_targets
    attempt.phase("approach", params.approach_s, lambda s: q_pre + smoothstep(s) * (q_grasp - q_pre), drive)
    attempt.phase("settle", 0.1, lambda s: None, drive)
    gripper.close(data)
    attempt.phase("close", params.close_s, lambda s: None, drive)
    attempt.phase("lift", params.lift_s, lambda s: q_grasp + smoothstep(s) * (q_lift - q_grasp), drive)
    attempt.phase("hold", params.hold_s, lambda s: None, drive)
    return attempt.judge()


def checked_grasp(T_world_grasp_m: np.ndarray, opening_mm: float) -> tuple[np.ndarray, float]:
    """The grasp pose as a finite (4, 4) float array (else ``ActionError``) and the opening clamped to the gripper's."""
    T = np.asarray(T_world_grasp_m, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ActionError(f"grasp pose must be a finite (4, 4) matrix, got shape {T.shape}")
    return T, float(np.clip(opening_mm, 0.0, MAX_OPENING_MM))


class PickAttempt:
    """The bookkeeping of one pick, shared by the free-floating gripper and the arm: the physics
    stepped phase by phase, every geom the robot touched, the phases' end times, and the judgement."""

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        hand: Hand,
        target_body: int | Sequence[int],
        support_geoms: Iterable[int],
        params: PickParams,
        on_step: Callable[[float], None] | None,
        on_step_every: int,
        robot_geoms: frozenset[int] | None = None,
    ) -> None:
        self.model, self.data, self.hand, self.params = model, data, hand, params
        self.on_step, self.on_step_every = on_step, on_step_every
        #: Everything whose contacts count as the robot's (the gripper's, and an arm's links).
        self.robot_geoms = hand.geoms if robot_geoms is None else robot_geoms
        self.dt = float(model.opt.timestep)
        self.support = frozenset(int(g) for g in support_geoms)
        targets = (int(target_body),) if isinstance(target_body, int | np.integer) else tuple(int(b) for b in target_body)
        if not targets:
            raise TasksError("execute_grasp needs at least one target body")
        self.targets = targets
        self.geoms_of = {b: frozenset(int(g) for g in np.nonzero(model.geom_bodyid == b)[0]) for b in targets}
        self.target_geoms = frozenset().union(*self.geoms_of.values())
        self.rest_z = {b: float(data.xipos[b][2]) for b in targets}
        self.touched: set[int] = set()
        self.phases: dict[str, float] = {}
        self.step_count = 0
        self.unstable = False
        self.stopped = ""  # why a phase's ``stop`` ended the attempt early
        self.start_time = float(data.time)

    def start(self) -> None:
        """The attempt's clock starts now (after the robot was placed)."""
        self.start_time = float(self.data.time)

    def failure(self, reason: str, touched: set[int]) -> PickResult:
        """A failed attempt that ended before the grasp, having touched ``touched``."""
        clutter_names = sorted(body_names(self.model, touched - self.support - self.target_geoms))
        return PickResult(
            success=False,
            lift_height_m=0.0,
            left_contact=False,
            right_contact=False,
            clutter_contacts=tuple(clutter_names),
            support_contact=bool(touched & self.support),
            sim_time_s=float(self.data.time) - self.start_time,
            reason=reason,
            phases_s=dict(self.phases),
        )

    def pregrasp_collision(self, geoms: frozenset[int], data: mujoco.MjData | None = None) -> PickResult | None:
        """The ``pregrasp_collision`` failure when any of ``geoms`` penetrates something else in
        ``data`` (default: the attempt's own state), else None."""
        data = self.data if data is None else data
        touched: set[int] = set()
        for i in range(data.ncon):
            c = data.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if (g1 in geoms) != (g2 in geoms) and c.dist < -self.params.pregrasp_penetration_tol_m:
                other = g2 if g1 in geoms else g1
                touched.add(other)
        if not touched:
            return None
        names = tuple(sorted(geom_name(self.model, g) for g in touched))
        return self.failure(f"pregrasp_collision: the pre-grasp pose intersects {', '.join(names)}", touched)

    def phase(
        self,
        name: str,
        duration_s: float,
        targets: Callable[[float], np.ndarray | None],
        drive: Callable[[mujoco.MjData, np.ndarray], None],
        stop: Callable[[], str] | None = None,
    ) -> None:
        """Step ``duration_s``, commanding ``drive(data, targets(s))`` at progress s in (0, 1] (None:
        hold). ``stop()`` returning a reason ends the attempt there. Skipped once it has ended."""
        if self.unstable or self.stopped:
            return
        model, data, robot = self.model, self.data, self.robot_geoms
        n = int(round(duration_s / self.dt))
        for k in range(n):
            q = targets((k + 1) / max(n, 1))
            if q is not None:
                drive(data, q)
            mujoco.mj_step(model, data)
            self.step_count += 1
            for i in range(data.ncon):
                c = data.contact[i]
                g1, g2 = int(c.geom1), int(c.geom2)
                if (g1 in robot) != (g2 in robot):
                    self.touched.add(g2 if g1 in robot else g1)
            if self.on_step is not None and self.step_count % self.on_step_every == 0:
                self.on_step(float(data.time) - self.start_time)
            if not np.isfinite(data.qacc).all() or data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0:
                self.unstable = True
                break
            if stop is not None:
                self.stopped = stop()
                if self.stopped:
                    break
        self.phases[name] = float(data.time) - self.start_time

    def judge(self) -> PickResult:
        """The outcome at the end of the hold (see ``execute_grasp``)."""
        data, params, targets = self.data, self.params, self.targets
        if self.stopped:
            return self.failure(self.stopped, self.touched)
        judged = {
            b: (*self.hand.contacts_with(data, self.geoms_of[b])[:2], float(data.xipos[b][2]) - self.rest_z[b])
            for b in targets
        }
        held = max(targets, key=lambda b: (judged[b][0] and judged[b][1], judged[b][2]))
        left, right, lift = judged[held]
        clutter = tuple(sorted(body_names(self.model, self.touched - self.support - self.geoms_of[held])))
        if self.unstable:
            reason = "simulation_unstable: the physics diverged during the attempt"
        elif lift < params.success_lift_m:
            reason = (
                f"not_lifted: the object rose {lift * 100:.1f} cm, needs {params.success_lift_m * 100:.0f} cm"
            )
        elif not (left and right):
            reason = "no_finger_contact: the object is not held between both fingers"
        else:
            reason = ""
        return PickResult(
            success=reason == "",
            lift_height_m=lift,
            left_contact=left,
            right_contact=right,
            clutter_contacts=clutter,
            support_contact=bool(self.touched & self.support),
            sim_time_s=float(data.time) - self.start_time,
            reason=reason,
            phases_s=self.phases,
            held_body=held,
        )
