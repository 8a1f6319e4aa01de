"""Picks with the UR5e: reachable grasps lift, out-of-reach ones fail as unreachable, seeded runs repeat."""

import numpy as np
import pytest
import trimesh

from sim_scenes.errors import PickSceneError
from sim_scenes.objects import ObjectLibrary
from sim_scenes.pick_scene import PlacedObject, build_pick_scene
from tasks.errors import EnvOptionError, TasksError
from tasks.grasping.pick import execute_in_scene, grasp_reachable

TABLE_Z_M = 0.75
TABLE_XY_M = (1.2, 0.9)


@pytest.fixture(scope="module")
def box(tmp_path_factory):
    folder = tmp_path_factory.mktemp("meshes")
    lib = ObjectLibrary(cache_dir=folder / "cache")
    trimesh.creation.box(extents=[50.0, 60.0, 100.0]).export(folder / "box.stl")
    lib.add_mesh(folder / "box.stl", unit="mm", density_kg_m3=300.0)
    return lib.get("box")


def _scene(box, x_m, y_m, robot="ur5e"):
    T = np.eye(4)
    T[:3, 3] = [x_m, y_m, TABLE_Z_M + 0.05]
    return build_pick_scene([PlacedObject(box, T)], table_size_xy_m=TABLE_XY_M, table_top_z_m=TABLE_Z_M, robot=robot)


def _top_down(x_m, y_m):
    """Straight down across the box's 50 mm side, TCP 2 cm below its top."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [x_m, y_m, TABLE_Z_M + 0.08]
    return T


def test_a_reachable_grasp_lifts_the_box_and_repeats_exactly(box):
    results = []
    for _ in range(2):
        scene = _scene(box, 0.1, 0.05)
        assert scene.robot == "ur5e"
        path = []
        result = execute_in_scene(scene, _top_down(0.1, 0.05), 75.0, scene.object_bodies[0],
                                  on_step=lambda _t, s=scene, p=path: p.append(s.gripper.wrist_pose(s.data)[:3, 3].copy()))
        results.append((result, np.array(path)))
    (a, path_a), (b, path_b) = results
    assert a.success, a.reason
    assert a.left_contact and a.right_contact and a.lift_height_m >= 0.10
    assert not a.support_contact and not a.clutter_contacts
    assert list(a.phases_s) == ["transit", "approach", "settle", "close", "lift", "hold"]
    # the wrist travelled from home (~0.49 m above the table) down to the grasp and back up
    assert path_a[0, 2] > TABLE_Z_M + 0.4 and path_a[:, 2].min() < TABLE_Z_M + 0.25
    assert (a.success, a.reason, a.lift_height_m, a.sim_time_s) == (b.success, b.reason, b.lift_height_m, b.sim_time_s)
    np.testing.assert_array_equal(path_a, path_b)


def test_an_out_of_reach_grasp_fails_as_unreachable(box):
    scene = _scene(box, 0.0, 0.42)  # the table's far edge: ~1 m from the base
    assert not grasp_reachable(scene, _top_down(0.0, 0.42), 75.0)
    adr = scene.model.jnt_qposadr[scene.model.body_jntadr[scene.object_bodies[0]]]
    before = scene.data.qpos[adr : adr + 7].copy()
    result = execute_in_scene(scene, _top_down(0.0, 0.42), 75.0, scene.object_bodies[0])
    assert not result.success
    assert result.reason.startswith("unreachable:"), result.reason
    assert "pre-grasp" in result.reason
    assert result.sim_time_s == 0.0  # decided by inverse kinematics, before any motion
    np.testing.assert_array_equal(scene.data.qpos[adr : adr + 7], before)  # the box did not move


def test_the_floating_gripper_reaches_it(box):
    scene = _scene(box, 0.0, 0.42, robot="floating")
    assert scene.robot == "floating" and scene.arm is None
    assert grasp_reachable(scene, _top_down(0.0, 0.42), 75.0)


def test_a_pre_grasp_inside_the_table_is_a_collision(box):
    scene = _scene(box, 0.1, 0.05)
    T = np.eye(4)  # pointing up from under the table top: the pre-grasp is 10 cm below it
    T[:3, 3] = [0.1, 0.05, TABLE_Z_M + 0.02]
    result = execute_in_scene(scene, T, 75.0, scene.object_bodies[0])
    assert not result.success
    assert result.reason.startswith(("pregrasp_collision", "unreachable")), result.reason


def test_the_robot_option_is_checked():
    from tasks.envs.declutter_env import DeclutterEnv
    from tasks.envs.pick_env import OccludedPickEnv
    from tasks.grasping.declutter import DeclutterConfig
    from tasks.sweep.config import SweepConfig

    with pytest.raises(EnvOptionError, match=r"robot='ur10'.*\['floating', 'ur5e'\]"):
        OccludedPickEnv(robot="ur10")
    with pytest.raises(EnvOptionError, match=r"robot='ur10'.*\['floating', 'ur5e'\]"):
        DeclutterEnv(robot="ur10")
    with pytest.raises(TasksError, match=r"ur10.*\['floating', 'ur5e'\]"):
        SweepConfig(methods=("fpfh-icp",), robot="ur10")
    with pytest.raises(TasksError, match=r"ur10.*\['floating', 'ur5e'\]"):
        DeclutterConfig(robot="ur10")
    with pytest.raises(PickSceneError, match=r"robot='ur10'.*\['floating', 'ur5e'\]"):
        build_pick_scene([], robot="ur10")
    # the robot changes what records hold; the default keeps the settings earlier declutter runs saved
    assert SweepConfig(methods=("fpfh-icp",), robot="ur5e").outcome_fields()["robot"] == "ur5e"
    assert "robot" not in DeclutterConfig().outcome_settings()
    assert DeclutterConfig(robot="ur5e").outcome_settings()["robot"] == "ur5e"


def test_the_first_reachable_of_ranked_grasps_is_chosen(box):
    from tasks.envs.pick_env import first_reachable_action
    from tasks.errors import ActionError

    scene = _scene(box, 0.1, 0.05)

    def world_grasp(action):
        if action is None:
            raise ActionError("malformed")
        return action

    far, near = (_top_down(0.0, 0.42), 75.0), (_top_down(0.1, 0.05), 75.0)
    assert first_reachable_action(scene, [None, far, near, far], world_grasp) == 2
    assert first_reachable_action(scene, [far, None], world_grasp) is None
    floating = _scene(box, 0.1, 0.05, robot="floating")  # a floating gripper reaches any grasp
    assert first_reachable_action(floating, [far, near], world_grasp) == 0
