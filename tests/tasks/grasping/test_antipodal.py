"""``antipodal``: model-free grasps from a rendered depth image of procedural objects on a table."""

import math

import numpy as np
import pytest

from sim_scenes.conventions import look_at_T_world_cam
from sim_scenes.scene import SceneConfig, SceneGenerator
from tasks.grasping.antipodal import AntipodalPlanner, depth_normals
from tasks.grasping.candidates import _gripper_boxes_grasp_frame_mm
from tasks.grasping.planners import GraspRequest, run_planner
from tests.tasks.envs.env_library import make_library

TABLE_M = 0.75


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    return make_library(tmp_path_factory.mktemp("antipodal_meshes"))


def _standing(x_m, y_m, half_height_m):
    T = np.eye(4)
    T[:3, 3] = [x_m, y_m, TABLE_M + half_height_m]
    return T


def _view(library, poses, width=160, height=120):
    """A frame of ``poses`` seen from 0.6 m at 55 degrees elevation, and the request of it."""
    generator = SceneGenerator(library)
    el, az = math.radians(55.0), math.radians(30.0)
    centre = np.array([0.0, 0.0, TABLE_M + 0.04])
    eye = centre + 0.6 * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    frame = generator.render_poses(poses, look_at_T_world_cam(eye, centre), SceneConfig(width=width, height=height))
    generator.close()
    return frame


def _request(frame, mask=None, seed=0):
    return GraspRequest(rgb=frame.rgb, depth_m=frame.depth_m, K=frame.K, T_world_cam_mm=frame.T_world_cam,
                        table_z_mm=TABLE_M * 1000.0, target_mask=mask, seed=seed)


def _world(frame, grasp):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = grasp.R_cam_grasp, grasp.t_cam_grasp_mm
    return frame.T_world_cam @ T


def test_finds_a_grasp_across_a_box_from_above_that_clears_the_table(library):
    # block: 45 x 55 x 90 mm, standing on the table
    frame = _view(library, {"block": _standing(0.0, 0.0, 0.045)})
    grasps = AntipodalPlanner().plan(_request(frame))
    assert grasps, "a lone standing box is graspable"
    scores = [g.score for g in grasps]
    assert scores == sorted(scores, reverse=True)
    best = _world(frame, grasps[0])
    assert -best[2, 2] > math.cos(math.radians(50))  # approaches from above
    closing = best[:3, 0]
    # closes across one of the box's horizontal sides, with the width it has there
    assert abs(closing[2]) < 0.3
    assert min(abs(grasps[0].width_mm - 45.0), abs(grasps[0].width_mm - 55.0)) < 10.0
    assert abs(best[0, 3]) < 30 and abs(best[1, 3]) < 30  # on the box
    for g in grasps:
        W = _world(frame, g)
        boxes = _gripper_boxes_grasp_frame_mm(g.opening_mm, 0.0)
        corners = np.concatenate([boxes[:, 0], boxes[:, 1]])
        lowest = (W[:3, :3] @ corners.T + W[:3, 3:4])[2].min()
        assert lowest >= TABLE_M * 1000.0 + 3.9, "every gripper box stays above the table"
        assert 0.0 < g.opening_mm <= 85.0 and g.width_mm <= 79.0


def test_the_grasp_executes_and_lifts_the_box(library):
    from sim_scenes.pick_scene import PlacedObject, build_pick_scene
    from tasks.grasping.pick import execute_grasp

    T_obj = _standing(0.0, 0.0, 0.045)
    frame = _view(library, {"block": T_obj})
    grasp = AntipodalPlanner().plan(_request(frame))[0]
    scene = build_pick_scene([PlacedObject(library.get("block"), T_obj)], table_top_z_m=TABLE_M)
    T = _world(frame, grasp)
    T[:3, 3] /= 1000.0
    result = execute_grasp(scene.model, scene.data, scene.gripper, T, grasp.opening_mm, scene.object_bodies[0],
                           scene.support_geoms)
    assert result.success, result.reason


def test_a_mask_confines_the_grasps_to_its_object(library):
    frame = _view(library, {"block": _standing(-0.06, 0.0, 0.045), "tin": _standing(0.07, 0.0, 0.04)})
    tin = next(i for i in frame.instances if i.name == "tin")
    grasps = AntipodalPlanner().plan(_request(frame, tin.mask_visib))
    assert grasps
    for g in grasps:
        assert _world(frame, g)[0, 3] > 20.0  # at the tin (x = 70 mm), never at the block (x = -60 mm)
        assert g.width_mm < 62.0  # the tin is 56 mm across


def test_seeded_and_a_mask_without_depth_says_why(library):
    frame = _view(library, {"brick": _standing(0.0, 0.0, 0.025)})
    a = AntipodalPlanner().plan(_request(frame, seed=3))
    b = AntipodalPlanner().plan(_request(frame, seed=3))
    assert [g.t_cam_grasp_mm.tolist() for g in a] == [g.t_cam_grasp_mm.tolist() for g in b]
    empty = np.zeros(frame.depth_m.shape, dtype=bool)
    outcome = run_planner(AntipodalPlanner(), _request(frame, empty))
    assert outcome.status == "no_grasp" and "mask" in outcome.reason


def test_a_bare_table_has_nothing_to_grasp(library):
    frame = _view(library, {"brick": _standing(5.0, 5.0, 0.025)})  # far outside the view
    outcome = run_planner(AntipodalPlanner(), _request(frame))
    assert outcome.status == "no_grasp" and "above the table" in outcome.reason


def test_depth_normals_of_a_tilted_plane_face_the_camera():
    h, w = 20, 30
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    P = np.stack([u * 2.0, v * 2.0, 500.0 + u * 1.0], axis=2)  # plane z = 500 + x / 2
    n, ok = depth_normals(P, np.ones((h, w), dtype=bool))
    expected = np.array([0.5, 0.0, -1.0]) / math.sqrt(1.25)
    assert ok[1:-1, 1:-1].all() and not ok[0].any()
    np.testing.assert_allclose(n[5, 5], expected, atol=1e-9)
