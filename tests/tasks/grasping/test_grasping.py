"""Antipodal grasp candidates, grasp_from_pose, and oracle picks on simple procedural objects."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from sim_scenes.conventions import look_at_T_world_cam
from sim_scenes.objects import ObjectLibrary
from sim_scenes.pick_scene import PlacedObject, build_pick_scene
from tasks.errors import ActionError
from tasks.grasping.candidates import (
    GraspParams,
    antipodal_candidates,
    grasp_from_pose,
    grasp_shape_mm,
    rank_grasps,
)
from tasks.grasping.pick import PickParams, execute_grasp

TABLE_Z_M = 0.75
T_WORLD_CAM_MM = look_at_T_world_cam(np.array([500.0, 150.0, 1250.0]), np.array([0.0, 0.0, 750.0]))


@pytest.fixture(scope="module")
def box_mesh():
    return trimesh.creation.box(extents=[50.0, 60.0, 100.0])  # mm, centred: the BOP model frame


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    folder = tmp_path_factory.mktemp("meshes")
    lib = ObjectLibrary(cache_dir=folder / "cache")
    trimesh.creation.box(extents=[50.0, 60.0, 100.0]).export(folder / "box.stl")
    trimesh.creation.cylinder(radius=30.0, height=90.0, sections=48).export(folder / "can.stl")
    trimesh.creation.box(extents=[120.0, 120.0, 120.0]).export(folder / "crate.stl")
    for name in ("box", "can", "crate"):
        lib.add_mesh(folder / f"{name}.stl", unit="mm", density_kg_m3=300.0)
    return lib


def _pose_on_table(asset, R_world_obj):
    """Ground-truth-like pose of an object resting on the table with orientation R (world)."""
    verts = np.asarray(asset.mesh_mm.vertices) @ R_world_obj.T
    T = np.eye(4)
    T[:3, :3] = R_world_obj
    T[:3, 3] = [0.0, 0.0, TABLE_Z_M * 1000.0 - verts[:, 2].min()]
    T_cam_obj = np.linalg.inv(T_WORLD_CAM_MM) @ T
    return T, SimpleNamespace(R_cam_obj=T_cam_obj[:3, :3], t_cam_obj_mm=T_cam_obj[:3, 3])


def test_candidates_are_antipodal_and_fit_the_gripper(box_mesh):
    params = GraspParams()
    cands = antipodal_candidates(box_mesh, params)
    assert len(cands) > 50
    x = cands.T_obj_grasp[:, :3, 0]
    z = cands.T_obj_grasp[:, :3, 2]
    c1, c2 = cands.contacts_mm[:, 0], cands.contacts_mm[:, 1]
    # Contacts are on the box surface (on a face: one coordinate at +-half extent) and the
    # closing axis runs through them.
    half = np.array([25.0, 30.0, 50.0])
    for c in (c1, c2):
        assert np.all(np.abs(c) <= half + 1e-9)
        assert np.all(np.isclose(np.abs(c), half, atol=1e-6).any(axis=1))
    np.testing.assert_allclose(np.linalg.norm(c2 - c1, axis=1), cands.width_mm, atol=1e-9)
    np.testing.assert_allclose(np.einsum("ij,ij->i", (c2 - c1) / cands.width_mm[:, None], x), 1.0, atol=1e-9)
    # Orthonormal frames, approach perpendicular to closing.
    R = cands.T_obj_grasp[:, :3, :3]
    np.testing.assert_allclose(
        np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-9
    )
    assert np.abs(np.einsum("ij,ij->i", x, z)).max() < 1e-9
    # Widths within the gripper; on a box the closing axis is within the friction cone of a face normal.
    assert cands.width_mm.max() <= params.max_width_mm
    cone = math.cos(math.atan(params.friction_coef))
    assert np.abs(x).max(axis=1).min() >= cone - 1e-9
    # Across the 50 or 60 mm sides (up to 1/cos(cone) longer when slanted); 100 mm is too wide.
    across = half[np.argmax(np.abs(x), axis=1)] * 2.0
    assert set(across) <= {50.0, 60.0}
    assert np.all(cands.width_mm >= across - 1e-6) and np.all(cands.width_mm <= across / cone + 1e-6)
    # The TCP sits on the approach axis behind the contact midpoint by one of the offsets.
    mid = 0.5 * (c1 + c2)
    back = np.einsum("ij,ij->i", mid - cands.T_obj_grasp[:, :3, 3], z)
    assert set(np.round(back, 6)) <= set(params.tcp_offsets_mm)


def test_candidates_on_collision_parts_touch_only_the_outer_surface():
    # Two overlapping 40 x 40 x 60 mm boxes: a 60 mm long bar along x (too wide across x there).
    a = trimesh.creation.box(extents=[40.0, 40.0, 60.0]).vertices
    parts = (a - [10.0, 0.0, 0.0], a + [10.0, 0.0, 0.0])
    cands = antipodal_candidates(parts)
    assert len(cands) > 20
    contacts = cands.contacts_mm.reshape(-1, 3)
    # Each contact lies on the union's outer surface: on its bounding box |x| <= 30, |y|, |z| limits,
    # with at least one coordinate at the boundary (no contact on the hidden inner faces at x = +-10).
    bound = np.array([30.0, 20.0, 30.0])
    assert np.all(np.abs(contacts) <= bound + 1e-6)
    assert np.all(np.isclose(np.abs(contacts), bound, atol=1e-6).any(axis=1))
    np.testing.assert_allclose(cands.centre_mm, 0.0, atol=1e-6)


def test_assets_are_planned_on_their_collision_parts(library):
    shape = grasp_shape_mm(library.get("can"))
    assert isinstance(shape, tuple) and all(v.shape[1] == 3 for v in shape)
    assert np.abs(np.concatenate(shape)).max() == pytest.approx(45.0, abs=1.0)  # mm, not metres


def test_candidates_are_cached_and_seeded(box_mesh):
    a = antipodal_candidates(box_mesh)
    assert antipodal_candidates(box_mesh.copy()) is a  # same content, same cache entry
    b = antipodal_candidates(box_mesh, GraspParams(seed=1))
    assert b is not a and len(b) > 50
    assert (
        antipodal_candidates(box_mesh, GraspParams(seed=1)).T_obj_grasp.tobytes() == b.T_obj_grasp.tobytes()
    )


def test_grasp_from_pose_approaches_from_above_and_clears_the_table(library):
    asset = library.get("box")
    T_world_obj, pose = _pose_on_table(asset, np.eye(3))  # standing on its 50x60 face
    grasp = grasp_from_pose(pose, asset, T_WORLD_CAM_MM, table_z_mm=TABLE_Z_M * 1000.0)
    assert grasp is not None
    R_world = T_WORLD_CAM_MM[:3, :3] @ grasp.R_cam_grasp
    assert R_world[2, 2] < -0.9  # approach axis points down
    assert abs(R_world[2, 0]) < 0.3  # closing axis horizontal
    assert 50.0 - 1e-6 <= grasp.width_mm < 65.0
    assert grasp.width_mm < grasp.opening_mm <= 85.0
    # Every ranked candidate keeps its gripper boxes above the table.
    idx, scores = rank_grasps(antipodal_candidates(asset.mesh_mm), T_world_obj, TABLE_Z_M * 1000.0)
    assert len(idx) > 0 and np.all(np.diff(scores) <= 1e-12)


def test_too_wide_objects_get_no_grasp(library):
    asset = library.get("crate")
    _, pose = _pose_on_table(asset, np.eye(3))
    assert grasp_from_pose(pose, asset, T_WORLD_CAM_MM, table_z_mm=TABLE_Z_M * 1000.0) is None


def test_bad_pose_is_rejected(library):
    asset = library.get("box")
    bad = SimpleNamespace(R_cam_obj=np.full((3, 3), np.nan), t_cam_obj_mm=np.zeros(3))
    with pytest.raises(ActionError, match="NaN"):
        grasp_from_pose(bad, asset, T_WORLD_CAM_MM)
    skew = SimpleNamespace(R_cam_obj=np.diag([1.0, 2.0, 1.0]), t_cam_obj_mm=np.zeros(3))
    with pytest.raises(ActionError, match="not a rotation"):
        grasp_from_pose(skew, asset, T_WORLD_CAM_MM)


@pytest.mark.parametrize(
    ("name", "R_world_obj"),
    [("box", np.eye(3)), ("can", np.eye(3)), ("can", np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]))],
    ids=["box-upright", "can-upright", "can-lying"],
)
def test_oracle_grasp_lifts_simple_objects(library, name, R_world_obj):
    asset = library.get(name)
    T_world_obj_mm, pose = _pose_on_table(asset, R_world_obj)
    T_world_obj = T_world_obj_mm.copy()
    T_world_obj[:3, 3] /= 1000.0
    scene = build_pick_scene([PlacedObject(asset, T_world_obj)], table_top_z_m=TABLE_Z_M)
    grasp = grasp_from_pose(pose, asset, T_WORLD_CAM_MM, table_z_mm=TABLE_Z_M * 1000.0)
    assert grasp is not None
    T_cam_grasp = np.eye(4)
    T_cam_grasp[:3, :3] = grasp.R_cam_grasp
    T_cam_grasp[:3, 3] = grasp.t_cam_grasp_mm
    T_world_grasp = T_WORLD_CAM_MM @ T_cam_grasp
    T_world_grasp[:3, 3] /= 1000.0
    result = execute_grasp(
        scene.model,
        scene.data,
        scene.gripper,
        T_world_grasp,
        grasp.opening_mm,
        scene.object_bodies[0],
        scene.support_geoms,
    )
    assert result.success, result.reason
    assert result.left_contact and result.right_contact
    assert result.lift_height_m >= 0.10
    assert result.sim_time_s <= PickParams().total_s + 1e-6
    assert not result.support_contact


def test_grasp_into_the_object_fails_cleanly(library):
    asset = library.get("box")
    T_world_obj_mm, _ = _pose_on_table(asset, np.eye(3))
    T_world_obj = T_world_obj_mm.copy()
    T_world_obj[:3, 3] /= 1000.0
    scene = build_pick_scene([PlacedObject(asset, T_world_obj)], table_top_z_m=TABLE_Z_M)
    # Pre-grasp from below the table top, pointing up: starts inside table and box.
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, TABLE_Z_M + 0.05]
    result = execute_grasp(
        scene.model, scene.data, scene.gripper, T, 80.0, scene.object_bodies[0], scene.support_geoms
    )
    assert not result.success
    assert result.reason.startswith("pregrasp_collision")
    assert result.support_contact


def test_touching_a_neighbour_is_reported_as_clutter(library):
    asset = library.get("box")
    placed = []
    for x_m in (0.0, 0.048):  # two 50 mm wide boxes 2 mm apart
        T = np.eye(4)
        T[:3, 3] = [x_m, 0.0, TABLE_Z_M + 0.05]
        placed.append(PlacedObject(asset, T))
    scene = build_pick_scene(placed, table_top_z_m=TABLE_Z_M)
    # Top-down across x: the +x finger has to come down where the neighbour stands.
    T_grasp = np.eye(4)
    T_grasp[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T_grasp[:3, 3] = [0.0, 0.0, TABLE_Z_M + 0.08]
    result = execute_grasp(
        scene.model, scene.data, scene.gripper, T_grasp, 75.0, scene.object_bodies[0], scene.support_geoms
    )
    neighbour = scene.model.body(scene.object_bodies[1]).name
    assert neighbour in result.clutter_contacts


def test_obstacles_rule_out_grasps_that_would_hit_them(library):
    asset = library.get("box")  # 50 (x) by 60 (y) mm footprint, standing
    T_world_obj, pose = _pose_on_table(asset, np.eye(3))
    # Walls of points 6 mm beside both x faces, as high as the box: no finger fits there.
    ys, zs = np.meshgrid(np.linspace(-30, 30, 13), np.linspace(0, 100, 21))
    walls = []
    for x in (31.0, -31.0):
        walls.append(np.stack([np.full(ys.size, x), ys.ravel(), zs.ravel() - 50.0], axis=1))
    local = np.concatenate(walls)
    obstacles_world = local + T_world_obj[:3, 3]
    T_cam_world = np.linalg.inv(T_WORLD_CAM_MM)
    obstacles_cam = obstacles_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    grasp = grasp_from_pose(pose, asset, T_WORLD_CAM_MM, TABLE_Z_M * 1000.0, obstacles_cam_mm=obstacles_cam)
    assert grasp is not None
    closing_world = T_WORLD_CAM_MM[:3, :3] @ grasp.R_cam_grasp[:, 0]
    assert abs(closing_world[0]) < 0.5  # no longer closing across x, into the walls
    assert grasp.width_mm > 55.0  # across the 60 mm side instead
