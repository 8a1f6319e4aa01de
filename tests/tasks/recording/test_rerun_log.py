"""Sweep recordings: a layout rerun's viewer can draw, read back with rerun's own reader.

The browser check (``scripts/check_viewer.sh``) looks at a recording in the real viewer; these
tests hold the structure that made the difference: no 3D content under a ``Pinhole``, meshes
with normals logged once, blueprint views on entities that exist, scenes in plan order.
"""

import numpy as np
import pytest
import rerun as rr
import trimesh

from tasks.recording.blueprint import (
    CAMERA,
    CLOUD,
    GRASP,
    GROUND_TRUTH,
    IMAGE,
    OBJECTS,
    RGB,
    TABLE,
    method_path,
)
from tasks.recording.scene import GraspPose, SceneObject, TableBox, rgbd_cloud_world_m
from tasks.recording.sweep import InstanceLog, SweepRecorder, optimize_recording, prepare_mesh, read_recording

_OCCLUDERS = {"mug": trimesh.creation.icosphere(subdivisions=4, radius=30.0),  # 5,120 faces: decimated
              "brick": trimesh.creation.box(extents=(80, 30, 20))}

_3D_ARCHETYPES = {
    "Points3D", "Mesh3D", "LineStrips3D", "Boxes3D", "Arrows3D", "Asset3D", "Ellipsoids3D",
    "Capsules3D", "Cylinders3D", "InstancePoses3D", "Transform3D",
}


def _item(step, method, mesh, name, estimate=True):
    seg = -np.ones((48, 64), np.int32)
    seg[10:30, 20:40] = 0
    T_world_cam = np.eye(4)
    T_world_cam[:3, 3] = [0, -400.0, 500.0]
    return InstanceLog(
        instance_index=step,
        method=method,
        rgb=np.zeros((48, 64, 3), np.uint8),
        depth_m=np.where(np.arange(64) < 60, 0.6, 20.0)[None, :].repeat(48, 0).astype(np.float32),  # far plane at the edge
        segmentation=seg,
        K=np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]]),
        T_world_cam_mm=T_world_cam,
        model_vertices_mm=np.asarray(mesh.vertices),
        model_faces=np.asarray(mesh.faces),
        R_gt=np.eye(3),
        t_gt_mm=np.array([0, 0, 600.0]),
        R_est=np.eye(3) if estimate else None,
        t_est_mm=np.array([5, 0, 600.0]) if estimate else None,
        instance_names=["target", "clutter"],
        obs_points_cam_mm=np.random.default_rng(step).normal(size=(50, 3)) + [0, 0, 600],
        obs_prob_bg=np.linspace(0.39, 0.52, 50),
        hypotheses=[(np.eye(3), np.array([0, 0, 610.0])), (np.eye(3), np.array([0, 10, 600.0]))],
        gripper_path_world_m=np.array([[0, 0, 0.3], [0, 0, 0.1], [0, 0, 0.25]]),
        instance_id=f"d{step}-i000",
        model_name=name,
        visib_fract=0.1 * step,
        status="ok" if estimate else "no_estimate",
        reason="" if estimate else "too few points",
        metrics={"correctness": 0.5, "mssd_mm": 3.0, "mspd_px": 2.0, "vsd": 0.2} if estimate else {"correctness": 0.0},
        pick={"success": step % 2 == 0, "reason": "lifted"},
        # two mugs at step 7 (one mesh, two poses), none at step 5
        scene_objects=[SceneObject("mug", np.eye(3), np.array([80.0, 0, 650]))] * (2 if step == 7 else 1 if step == 3 else 0)
        + [SceneObject("brick", np.eye(3), np.array([-60.0, 0, 620]))],
        table=TableBox((1.2, 0.8), 0.75, 0.04),
        grasp=GraspPose(np.eye(3), np.array([0, 0, 590.0]), 60.0) if estimate else None,
    )


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    rr.set_strict_mode(True)  # a malformed archetype raises instead of being dropped with a warning
    path = tmp_path_factory.mktemp("rec") / "run.rrd"
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=40.0)  # 20,480 faces: decimated
    box = trimesh.creation.box(extents=(60, 40, 30))
    with SweepRecorder(path, object_mesh=lambda name: (_OCCLUDERS[name].vertices, _OCCLUDERS[name].faces)) as recorder:
        recorder.expect([3, 5, 7])
        # workers finish out of order: scene 5 first, then 7, then 3
        recorder.submit(5, [_item(5, "waldo", box, "box"), _item(5, "sam6d", box, "box")])
        recorder.submit(7, [_item(7, "waldo", sphere, "sphere"), _item(7, "sam6d", sphere, "sphere", estimate=False)])
        recorder.submit(3, [_item(3, "waldo", sphere, "sphere"), _item(3, "sam6d", sphere, "sphere")])
        recorder.log_decile_scalars("waldo", [0.1, None, 0.5] + [None] * 7, "ar")
        recorder.log_decile_scalars("sam6d", [0.2, None, 0.3] + [None] * 7, "ar")
        recorder.log_decile_scalars("waldo", [1.0, None, 0.0] + [None] * 7, "pick")
    return path, read_recording(path)


def _pinhole_roots(contents):
    return [e for e, arch in contents.archetypes.items() if "Pinhole" in arch]


def test_no_3d_content_under_a_pinhole(recording):
    _, contents = recording
    roots = _pinhole_roots(contents)
    assert roots == [IMAGE]
    for entity, archetypes in contents.archetypes.items():
        for root in roots:
            if entity.startswith(root + "/"):
                assert not archetypes & _3D_ARCHETYPES, (entity, archetypes)
    assert "Transform3D" in contents.archetypes[CAMERA] and "Pinhole" not in contents.archetypes[CAMERA]


def test_methods_in_the_path_and_scene_data_once_per_scene(recording):
    _, contents = recording
    paths = set(contents.times)
    for method in ("waldo", "sam6d"):
        root = method_path(method)
        for leaf in ("observation", "hypotheses", "gripper_path", "estimate/sphere", "estimate/box"):
            assert f"{root}/{leaf}" in paths, (root, leaf, sorted(paths))
    # three scenes, two methods each: the frame and the camera are logged three times, not six
    assert sorted(contents.times[RGB]["instance"]) == [3, 5, 7]
    assert sorted(contents.times[CAMERA]["instance"]) == [3, 5, 7]


def test_scenes_are_logged_in_plan_order(recording):
    _, contents = recording
    # the row order of the label is the logging order: plan order although 5 and 7 came first
    assert contents.times["/label"]["instance"] == [3, 5, 7]


def test_meshes_once_static_with_normals_and_moved_per_step(recording):
    _, contents = recording
    meshes = [e for e, arch in contents.archetypes.items() if "Mesh3D" in arch]
    assert set(meshes) == {f"{GROUND_TRUTH}/sphere", f"{GROUND_TRUTH}/box", f"{OBJECTS}/mug", f"{OBJECTS}/brick"} | {
        f"{method_path(m)}/estimate/{o}" for m in ("waldo", "sam6d") for o in ("sphere", "box")
    }
    for entity in meshes:
        assert entity in contents.static, entity
        assert "Mesh3D:vertex_normals" in contents.components[entity], entity
        # a pose (or a hiding zero-scale pose) at every scene; the box, first seen at step 5, is
        # hidden at step 3 too, since static data shows at every time
        assert sorted(contents.times[entity]["instance"]) == [3, 5, 7], entity


def test_per_decile_charts_are_static_and_instance_scalars_are_not(recording):
    _, contents = recording
    for entity in ("/deciles/ar/waldo", "/deciles/ar/sam6d", "/deciles/pick/waldo"):
        assert "BarChart" in contents.archetypes[entity] and entity in contents.static
        assert not contents.times[entity], entity
    for entity in ("/metrics/visibility", "/metrics/correctness/waldo", "/metrics/pick/sam6d"):
        assert contents.times[entity]["instance"] == [3, 5, 7], entity


def test_blueprint_views_point_at_entities_that_exist(recording):
    _, contents = recording
    paths = set(contents.times)
    kinds = {view[0] for view in contents.views}
    assert {"3D", "2D", "TextDocument", "TimeSeries", "BarChart"} <= kinds

    def exists(prefix):
        return any(p == prefix or p.startswith(prefix.rstrip("/") + "/") for p in paths)

    for kind, origin, queries in contents.views:
        assert exists(origin), (kind, origin)
        for query in queries:
            target = query.lstrip("+- ").replace("$origin", origin).removesuffix("/**")
            assert exists(target), (kind, origin, query)
    three_d = [q for kind, _, q in contents.views if kind == "3D"]
    assert three_d and all(any(q.startswith("-") and q.endswith("/depth") for q in qs) for qs in three_d)


def test_each_run_is_its_own_recording(tmp_path):
    ids = []
    for name in ("a", "b"):
        with SweepRecorder(tmp_path / f"{name}.rrd") as recorder:
            recorder.log_instance(_item(0, "waldo", trimesh.creation.box(extents=(10, 10, 10)), "box"))
        ids += read_recording(tmp_path / f"{name}.rrd").recording_ids
    assert len(ids) == 2 and ids[0] != ids[1]


def test_prepare_mesh_decimates_without_holes_and_drops_unused_vertices():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=40.0)
    vertices = np.vstack([sphere.vertices, [[999.0, 0, 0]]])  # one vertex no face uses
    v, f, n = prepare_mesh(vertices, sphere.faces, max_faces=2000)
    assert len(f) <= 2000
    assert len(np.unique(f)) == len(v)  # every vertex is used
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight  # a real simplifier, not every n-th face
    assert abs(mesh.area / sphere.area - 1) < 0.05
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    assert np.mean(np.sum(n * v / np.linalg.norm(v, axis=1, keepdims=True), axis=1)) > 0.95  # outward


def test_optimize_recording_compacts_and_keeps_the_content(recording, tmp_path):
    path, contents = recording
    out = tmp_path / "optimized.rrd"
    assert optimize_recording(path, out)
    optimized = read_recording(out)
    assert set(optimized.times) == set(contents.times)
    assert optimized.n_chunks < contents.n_chunks
    assert optimized.views and optimized.recording_ids == contents.recording_ids


def test_every_builtin_method_has_its_own_colour():
    from tasks.methods import BUILTIN_METHODS
    from tasks.recording.blueprint import _METHOD_RGB, method_rgb

    assert set(BUILTIN_METHODS) <= set(_METHOD_RGB)
    assert len({method_rgb(m) for m in BUILTIN_METHODS}) == len(BUILTIN_METHODS)


def test_the_scene_around_the_target_is_logged(recording):
    _, contents = recording
    # the RGB-D cloud, the other objects (decimated, static, placed per step), the table: every scene
    for entity, archetype in ((CLOUD, "Points3D"), (TABLE, "Boxes3D")):
        assert archetype in contents.archetypes[entity], entity
        assert sorted(contents.times[entity]["instance"]) == [3, 5, 7], entity
    for name in ("mug", "brick"):
        entity = f"{OBJECTS}/{name}"
        assert "Mesh3D" in contents.archetypes[entity] and entity in contents.static
        assert "InstancePoses3D" in contents.archetypes[entity]
        assert sorted(contents.times[entity]["instance"]) == [3, 5, 7], entity
    # the gripper glyph of each executed grasp, under its own transform; sam6d had none at step 7:
    # its glyph of step 5 is cleared there
    for method in ("waldo", "sam6d"):
        entity = f"{method_path(method)}/{GRASP}"
        assert {"Boxes3D", "Transform3D"} <= contents.archetypes[entity]
        assert sorted(set(contents.times[entity]["instance"])) == [3, 5, 7]
    assert "Clear" in contents.archetypes[f"{method_path('sam6d')}/{GRASP}"]
    assert "Clear" not in contents.archetypes[f"{method_path('waldo')}/{GRASP}"]


def test_the_rgbd_cloud_is_bounded_and_lies_where_the_depth_says():
    h, w = 480, 640
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [100.0, 0.0, 0.0]  # mm
    depth = np.full((h, w), 0.8, np.float32)
    depth[:, :40] = 20.0  # far plane: no surface
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = 200
    pts, colours = rgbd_cloud_world_m(rgb, depth, K, T, max_points=5000)
    assert 0 < len(pts) <= 5000 and len(colours) == len(pts)
    np.testing.assert_allclose(pts[:, 2], 0.8, atol=1e-6)  # z in the camera = world here
    assert pts[:, 0].min() > (40 - 320) * 0.8 / 500 + 0.1 - 1e-3  # no far-plane column
    assert (colours[:, 0] == 200).all()
    again, _ = rgbd_cloud_world_m(rgb, depth, K, T, max_points=5000)
    np.testing.assert_array_equal(pts, again)
