"""The physics of picking: a rendered frame's objects rebuilt as free bodies on a table, with the
free-floating 2F-85 (``sim_scenes.gripper``) or a UR5e carrying it (``sim_scenes.arm``).

``build_pick_scene`` compiles and settles the scene; ``park_robot`` puts the robot out of the way;
``geom_name`` / ``body_names`` name what a contact touched. Executing and judging a grasp in it is
the harness's (``tasks.grasping.pick``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from sim_scenes.errors import PickSceneError
from sim_scenes.gripper import Gripper, Hand, add_gripper
from sim_scenes.scene import CONTACT_CONDIM, CONTACT_FRICTION, CONTACT_SOLREF, GEOM_TYPES

__all__ = ["ROBOTS", "PickScene", "PlacedObject", "body_names", "build_pick_scene", "geom_name", "park_robot"]

#: What a pick scene carries: the free-floating 2F-85, or the 2F-85 on a UR5e beside the table.
ROBOTS = ("floating", "ur5e")

# The scene generator's contact parameters, so objects rest here as they did there.
_FRICTION = CONTACT_FRICTION
_SOLREF = CONTACT_SOLREF
_CONDIM = CONTACT_CONDIM


@dataclass(frozen=True)
class PlacedObject:
    """One object of a pick scene: its library asset and pose in the world (4x4, metres)."""

    asset: Any  # sim_scenes.objects.ObjectAsset (collision_parts, mass_kg, render_mesh, name)
    T_world_obj_m: np.ndarray


@dataclass(frozen=True)
class PickScene:
    """A compiled physics scene with the gripper: table, objects, and the free-floating 2F-85 or a
    UR5e carrying it.

    ``object_bodies[i]`` is the body id of ``objects[i]``; ``support_geoms`` are the table's.
    ``gripper``: the floating ``Gripper``, or with the arm its ``Hand`` (fingers and contacts);
    ``arm``: the ``sim_scenes.arm.Ur5e`` (None for the floating gripper).
    The ``MjData`` is advanced in place by whoever executes grasps in it (``tasks.grasping.pick``).
    """

    model: mujoco.MjModel
    data: mujoco.MjData
    gripper: Gripper | Hand
    object_bodies: tuple[int, ...]
    support_geoms: tuple[int, ...]
    table_top_z_m: float
    arm: Any = None  # sim_scenes.arm.Ur5e

    @property
    def robot(self) -> str:
        """``floating`` or ``ur5e``."""
        return "floating" if self.arm is None else "ur5e"


def _quat_wxyz(R: np.ndarray) -> list[float]:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q.tolist()


def build_pick_scene(
    objects: Sequence[PlacedObject],
    table_size_xy_m: tuple[float, float] = (1.2, 0.8),
    table_top_z_m: float = 0.75,
    table_thickness_m: float = 0.04,
    timestep_s: float = 0.002,
    settle_s: float = 0.2,
    T_world_cam_m: np.ndarray | None = None,
    camera_fovy_deg: float = 45.0,
    robot: str = "floating",
) -> PickScene:
    """Build the physical scene of a rendered frame, add the gripper, and let it settle.

    Each object becomes a free body at its pose with the library's convex collision parts
    (the same geometry the scene generator settled), its mass spread over the parts by volume
    and its base colour on every part (so ``render_mode`` images show it). The gripper is
    parked 1 m above the table centre. ``settle_s`` of simulation absorbs the tiny differences
    to the generator's own physics before any grasp. ``T_world_cam_m`` (OpenCV camera pose,
    metres) adds a camera ``obs_camera`` with that pose and vertical field of view, for
    ``render_mode`` images from the observation's viewpoint. ``robot``: one of ``ROBOTS``
    (the arm on its base beside the table's -y side, ``sim_scenes.arm.ur5e_base_pose``, at home).
    Raises ``PickSceneError`` for another robot, no objects, or a collision part kind MuJoCo lacks.
    """
    if robot not in ROBOTS:
        raise PickSceneError(f"build_pick_scene robot={robot!r}: expected one of {list(ROBOTS)}")
    if not objects:
        raise PickSceneError("build_pick_scene needs at least one object")
    spec = mujoco.MjSpec()
    spec.option.timestep = timestep_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.visual.quality.shadowsize = 1024
    spec.visual.quality.offsamples = 0
    spec.visual.global_.offwidth = 1920
    spec.visual.global_.offheight = 1440
    light = spec.worldbody.add_light(pos=[0.0, 0.0, table_top_z_m + 2.0], dir=[0.0, 0.0, -1.0])
    light.castshadow = False
    spec.worldbody.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.5 * table_size_xy_m[0], 0.5 * table_size_xy_m[1], 0.5 * table_thickness_m],
        pos=[0.0, 0.0, table_top_z_m - 0.5 * table_thickness_m],
        rgba=[0.75, 0.6, 0.45, 1.0],
        friction=list(_FRICTION),
        solref=list(_SOLREF),
        condim=_CONDIM,
    )
    if T_world_cam_m is not None:
        from sim_scenes.conventions import T_world_cam_to_mujoco_cam

        pos, R_gl = T_world_cam_to_mujoco_cam(np.asarray(T_world_cam_m, dtype=np.float64))
        spec.worldbody.add_camera(
            name="obs_camera", pos=pos.tolist(), quat=_quat_wxyz(R_gl), fovy=camera_fovy_deg
        )
    names = []
    for k, placed in enumerate(objects):
        asset = placed.asset
        T = np.asarray(placed.T_world_obj_m, dtype=np.float64)
        name = f"obj{k}_{asset.name}"
        names.append(name)
        body = spec.worldbody.add_body(name=name, pos=T[:3, 3].tolist(), quat=_quat_wxyz(T[:3, :3]))
        body.add_freejoint()
        parts = asset.collision_parts
        volumes = np.array([max(p.volume_m3(), 1e-9) for p in parts])
        masses = asset.mass_kg * volumes / volumes.sum()
        rgba = list(np.asarray(asset.render_mesh.rgba, dtype=np.float64)[:4])
        for i, part in enumerate(parts):
            part_name = f"{name}/part{i}"
            if part.kind == "mesh":
                spec.add_mesh(name=f"{part_name}/mesh", uservert=np.asarray(part.vertices_m).ravel().tolist())
                body.add_geom(
                    name=part_name,
                    type=mujoco.mjtGeom.mjGEOM_MESH,
                    meshname=f"{part_name}/mesh",
                    mass=float(masses[i]),
                    rgba=rgba,
                    friction=list(_FRICTION),
                    solref=list(_SOLREF),
                    condim=_CONDIM,
                )
            elif part.kind in GEOM_TYPES:
                body.add_geom(
                    name=part_name,
                    type=GEOM_TYPES[part.kind],
                    size=np.asarray(part.size_m, dtype=np.float64).tolist(),
                    pos=np.asarray(part.pos_m, dtype=np.float64).tolist(),
                    quat=np.asarray(part.quat_wxyz, dtype=np.float64).tolist(),
                    mass=float(masses[i]),
                    rgba=rgba,
                    friction=list(_FRICTION),
                    solref=list(_SOLREF),
                    condim=_CONDIM,
                )
            else:
                raise PickSceneError(f"object {asset.name}: collision part kind {part.kind!r} is not supported")
    arm = None
    if robot == "floating":
        add_gripper(spec, park_pos_m=(0.0, 0.0, table_top_z_m + 1.0))
    else:
        from sim_scenes.arm import add_ur5e, ur5e_base_pose

        add_ur5e(spec, ur5e_base_pose(table_size_xy_m, table_top_z_m))
    model = spec.compile()
    data = mujoco.MjData(model)
    if robot == "floating":
        gripper: Gripper | Hand = Gripper(model)
    else:
        from sim_scenes.arm import Ur5e

        arm = Ur5e(model)
        gripper = arm.hand
    scene = PickScene(
        model=model,
        data=data,
        gripper=gripper,
        object_bodies=tuple(model.body(n).id for n in names),
        support_geoms=(model.geom("table").id,),
        table_top_z_m=float(table_top_z_m),
        arm=arm,
    )
    park_robot(scene)
    for _ in range(int(round(settle_s / timestep_s))):
        mujoco.mj_step(model, data)
    return scene


def park_robot(scene: PickScene) -> None:
    """Put the robot out of the way, at rest, pads open: the floating gripper 1 m above the
    table, the arm at home."""
    if scene.arm is None:
        gripper = scene.gripper
        gripper.teleport(scene.data, gripper.T_from_joints(np.zeros(6)), 85.0)  # type: ignore[union-attr]
    else:
        scene.arm.teleport(scene.data, scene.arm.home_q, 85.0)


def body_names(model: mujoco.MjModel, geoms: Iterable[int]) -> set[str]:
    """Names of the bodies the geoms belong to (world geoms are reported by geom name)."""
    out = set()
    for g in geoms:
        b = int(model.geom_bodyid[g])
        out.add(model.body(b).name if b != 0 else geom_name(model, g))
    return out


def geom_name(model: mujoco.MjModel, g: int) -> str:
    """The geom's name, or ``<body>#geom<id>`` for an unnamed one."""
    name = model.geom(g).name
    return name if name else f"{model.body(model.geom_bodyid[g]).name}#geom{g}"
