"""Pick scenes: a generated frame's objects rebuilt as resting free bodies beside the robot, with the
scene generator's geom types and contact parameters."""

from types import SimpleNamespace

import mujoco
import numpy as np
import pytest
import trimesh

from sim_scenes import pick_scene, scene
from sim_scenes.errors import PickSceneError, SimScenesError
from sim_scenes.objects import CollisionPart, ObjectLibrary
from sim_scenes.pick_scene import PlacedObject, body_names, build_pick_scene, geom_name, park_robot
from sim_scenes.render import TableLook
from sim_scenes.scene import SceneConfig, SceneGenerator

IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    root = tmp_path_factory.mktemp("pick_lib")
    lib = ObjectLibrary(cache_dir=root / "cache")
    for name, mesh in {
        "crate": trimesh.creation.box(extents=(60.0, 50.0, 80.0)),
        "tin": trimesh.creation.cylinder(radius=30.0, height=90.0, sections=32),
        "brick": trimesh.creation.box(extents=(70.0, 40.0, 40.0)),
    }.items():
        mesh.export(root / f"{name}.stl")
        lib.add_mesh(root / f"{name}.stl", unit="mm")
    return lib


def _placed(library, frame):
    """The frame's instances at their ground-truth poses in the world (metres), as the pick env places them."""
    T_world_cam = np.asarray(frame.T_world_cam, dtype=np.float64).copy()
    T_world_cam[:3, 3] /= 1000.0
    placed = []
    for inst in frame.instances:
        T_cam_obj = np.eye(4)
        T_cam_obj[:3, :3] = inst.R_cam_obj
        T_cam_obj[:3, 3] = np.asarray(inst.t_cam_obj_mm) / 1000.0
        placed.append(PlacedObject(library.get(int(inst.obj_id)), T_world_cam @ T_cam_obj))
    return T_world_cam, placed


def test_a_generated_frame_rebuilds_as_bodies_that_stay_where_they_rested(library):
    config = SceneConfig(width=160, height=120, targets=("crate",), distractors=2, occluders=0, seed=0)
    with SceneGenerator(library) as generator:
        frame = generator.generate(config)
    T_world_cam, placed = _placed(library, frame)
    built = build_pick_scene(
        placed,
        table_size_xy_m=config.table_size_xy_m,
        table_top_z_m=config.table_height_m,
        table_thickness_m=TableLook().thickness_m,
        T_world_cam_m=T_world_cam,
    )
    model, data = built.model, built.data
    assert built.robot == "floating" and built.arm is None
    assert built.support_geoms == (model.geom("table").id,)
    assert [model.body(b).name for b in built.object_bodies] == [
        f"obj{k}_{inst.name}" for k, inst in enumerate(frame.instances)
    ]
    assert model.camera("obs_camera").id >= 0
    for body, p in zip(built.object_bodies, placed, strict=True):
        # the mass is the library's, spread over the parts; the settling moves nothing
        geoms = np.nonzero(model.geom_bodyid == body)[0]
        assert model.body_mass[body] == pytest.approx(p.asset.mass_kg)
        np.testing.assert_allclose(data.xpos[body], p.T_world_obj_m[:3, 3], atol=2e-3)
        np.testing.assert_allclose(data.xmat[body].reshape(3, 3), p.T_world_obj_m[:3, :3], atol=0.02)
        # with the generator's contact parameters, so they rest here as they did there
        np.testing.assert_allclose(model.geom_friction[geoms], [scene.CONTACT_FRICTION] * len(geoms))
        assert (model.geom_condim[geoms] == scene.CONTACT_CONDIM).all()
    # parked 1 m above the table centre, pads open, far from the objects
    wrist = built.gripper.wrist_pose(data)
    np.testing.assert_allclose(wrist[:3, 3], [0.0, 0.0, config.table_height_m + 1.0], atol=1e-6)
    assert built.gripper.opening_mm(data) == pytest.approx(85.0, abs=1.0)


def test_primitive_parts_take_the_scene_generators_geom_types():
    assert pick_scene.GEOM_TYPES is scene.GEOM_TYPES  # one table, not a copy
    kinds = {"box": (0.02, 0.02, 0.02), "sphere": (0.02, 0, 0), "cylinder": (0.02, 0.02, 0),
             "capsule": (0.015, 0.02, 0), "ellipsoid": (0.02, 0.03, 0.015)}
    parts = tuple(CollisionPart(kind, np.array([0.06 * i, 0.0, 0.0]), IDENTITY_QUAT, np.array(size))
                  for i, (kind, size) in enumerate(kinds.items()))
    asset = SimpleNamespace(name="primitives", collision_parts=parts, mass_kg=0.5,
                            render_mesh=SimpleNamespace(rgba=(0.2, 0.4, 0.6, 1.0)))
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 0.9]
    built = build_pick_scene([PlacedObject(asset, T)], settle_s=0.0)
    for i, kind in enumerate(kinds):
        g = built.model.geom(f"obj0_primitives/part{i}")
        assert g.type[0] == scene.GEOM_TYPES[kind]
        np.testing.assert_allclose(g.rgba, [0.2, 0.4, 0.6, 1.0])
    assert built.model.body_mass[built.object_bodies[0]] == pytest.approx(0.5)


def test_the_names_of_what_a_contact_touched(library):
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 0.8]
    built = build_pick_scene([PlacedObject(library.get("brick"), T)], settle_s=0.0)
    model = built.model
    table = model.geom("table").id
    part = model.geom("obj0_brick/part0").id
    assert geom_name(model, part) == "obj0_brick/part0"
    assert body_names(model, [table, part]) == {"table", "obj0_brick"}  # world geoms by their own name
    unnamed = next(g for g in range(model.ngeom) if not model.geom(g).name)
    assert geom_name(model, unnamed) == f"{model.body(model.geom_bodyid[unnamed]).name}#geom{unnamed}"


def test_park_robot_puts_the_arm_back_home(library):
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.05, 0.8]
    built = build_pick_scene([PlacedObject(library.get("crate"), T)], table_size_xy_m=(1.2, 0.9), robot="ur5e",
                             settle_s=0.0)
    arm, data = built.arm, built.data
    assert built.robot == "ur5e" and built.gripper is arm.hand
    np.testing.assert_allclose(arm.q(data), arm.home_q)
    arm.teleport(data, arm.home_q + 0.3, 20.0)
    park_robot(built)
    np.testing.assert_allclose(arm.q(data), arm.home_q)
    assert arm.hand.opening_mm(data) == pytest.approx(85.0, abs=1.0)


def test_bad_requests():
    assert issubclass(PickSceneError, SimScenesError) and issubclass(PickSceneError, ValueError)
    with pytest.raises(PickSceneError, match="at least one object"):
        build_pick_scene([])
    with pytest.raises(PickSceneError, match=r"robot='ur10'.*\['floating', 'ur5e'\]"):
        build_pick_scene([], robot="ur10")
    plane = CollisionPart("plane", np.zeros(3), IDENTITY_QUAT, np.array([0.1, 0.1, 0.01]))
    asset = SimpleNamespace(name="flat", collision_parts=(plane,), mass_kg=0.1,
                            render_mesh=SimpleNamespace(rgba=(1.0, 1.0, 1.0, 1.0)))
    with pytest.raises(PickSceneError, match="flat: collision part kind 'plane'"):
        build_pick_scene([PlacedObject(asset, np.eye(4))])
    assert mujoco.mjtGeom.mjGEOM_PLANE not in scene.GEOM_TYPES.values()
