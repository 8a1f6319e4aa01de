"""fpfh-icp baseline on rendered partial views of a small asymmetric procedural mesh."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from sim_scenes.conventions import intrinsics_from_fovy
from sim_scenes.mesh_render import MeshRenderer
from waldo.baselines.fpfh_icp import FpfhIcpEstimator, FpfhIcpSettings
from waldo.errors import ModelError, ObservationError
from waldo.templates import TemplateSettings, prepare_object_model
from waldo.types import Estimator, NoEstimate, Observation, PoseEstimate

W, H = 320, 240
K = intrinsics_from_fovy(45.0, W, H)


def _asymmetric_mesh() -> trimesh.Trimesh:
    """An L-shaped block with a post on one arm: no rotational or mirror symmetry (mm)."""
    parts = [
        trimesh.creation.box((90.0, 30.0, 30.0)),
        trimesh.creation.box((30.0, 60.0, 30.0), transform=trimesh.transformations.translation_matrix((-30.0, 45.0, 0.0))),
        trimesh.creation.box((20.0, 20.0, 40.0), transform=trimesh.transformations.translation_matrix((35.0, 0.0, 35.0))),
    ]
    mesh = trimesh.util.concatenate(parts)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))  # BOP model frame: origin at the bbox centre
    return mesh


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    mesh = _asymmetric_mesh()
    with MeshRenderer() as renderer:
        model = prepare_object_model(
            mesh, 7, renderer, settings=TemplateSettings(image_px=96, n_points=2048),
            cache_dir=tmp_path_factory.mktemp("templates"),
        )
        poses = [
            (Rotation.from_euler("xyz", [30, -40, 15], degrees=True).as_matrix(), np.array([20.0, -10.0, 450.0])),
            (Rotation.from_euler("xyz", [-60, 20, 120], degrees=True).as_matrix(), np.array([-15.0, 5.0, 500.0])),
        ]
        views = []
        for R, t in poses:
            rgb, depth, mask = renderer.render(mesh, K, R, t, W, H)
            views.append((rgb, depth, mask, R, t))
    return mesh, model, views


def _observation(view, keep_fraction: float = 1.0, obj_id: int = 7) -> Observation:
    rgb, depth, mask, _, _ = view
    mask = mask.copy()
    if keep_fraction < 1.0:  # an occluder covering the left part of the object
        rows, cols = np.nonzero(mask)
        cut = np.quantile(cols, 1.0 - keep_fraction)
        mask[rows[cols < cut], cols[cols < cut]] = False
    return Observation(rgb=rgb, depth_m=depth, K=K, mask=mask, obj_id=obj_id)


def _pose_errors(est: PoseEstimate, view) -> tuple[float, float]:
    R, t = view[3], view[4]
    angle = np.degrees(np.arccos(np.clip((np.trace(est.R_cam_obj.T @ R) - 1) / 2, -1, 1)))
    return float(angle), float(np.linalg.norm(est.t_cam_obj_mm - t))


def test_is_an_estimator():
    est = FpfhIcpEstimator()
    assert isinstance(est, Estimator) and est.name == "fpfh-icp"


@pytest.mark.parametrize(("view_index", "keep"), [(0, 1.0), (1, 1.0), (0, 0.6)])
def test_recovers_pose_of_full_and_partial_views(scene, view_index, keep):
    _, model, views = scene
    out = FpfhIcpEstimator().estimate(_observation(views[view_index], keep), model)
    assert isinstance(out, list) and len(out) == FpfhIcpSettings().n_hypotheses
    rot_deg, t_mm = _pose_errors(out[0], views[view_index])
    assert rot_deg < 3.0 and t_mm < 4.0, (rot_deg, t_mm)
    scores = [e.score for e in out]
    assert scores == sorted(scores, reverse=True) and 0.0 < scores[0] <= 1.0
    assert np.allclose(out[0].R_cam_obj @ out[0].R_cam_obj.T, np.eye(3), atol=1e-9)
    assert {"preprocess", "features", "ransac", "icp", "total"} <= set(out[0].timings_s)
    assert out[0].obj_id == 7


def test_same_seed_same_output_and_seed_matters(scene):
    _, model, views = scene
    obs = _observation(views[1], 0.6)
    settings = FpfhIcpSettings(n_hypotheses=2, seed=3)
    a = FpfhIcpEstimator(settings).estimate(obs, model)
    b = FpfhIcpEstimator(settings).estimate(obs, model)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.R_cam_obj, y.R_cam_obj) and np.array_equal(x.t_cam_obj_mm, y.t_cam_obj_mm)
        assert x.score == y.score
    other = FpfhIcpEstimator(dataclasses.replace(settings, seed=2**40)).estimate(obs, model)  # > C int: folded
    assert not all(np.array_equal(x.t_cam_obj_mm, y.t_cam_obj_mm) for x, y in zip(a, other, strict=True))


def test_icp_beside_the_next_ransac_gives_the_sequential_hypotheses(scene):
    _, model, views = scene
    obs = _observation(views[0], 0.6)
    settings = FpfhIcpSettings(n_hypotheses=4, seed=5)
    together = FpfhIcpEstimator(settings).estimate(obs, model)
    apart = FpfhIcpEstimator(settings, overlap=False).estimate(obs, model)
    assert isinstance(together, list) and len(together) == len(apart) == 4
    for x, y in zip(together, apart, strict=True):
        assert np.array_equal(x.R_cam_obj, y.R_cam_obj) and np.array_equal(x.t_cam_obj_mm, y.t_cam_obj_mm)
        assert x.score == y.score


def test_empty_or_invalid_input_gives_no_estimate(scene):
    _, model, views = scene
    rgb, depth, mask, _, _ = views[0]
    est = FpfhIcpEstimator()
    empty = est.estimate(Observation(rgb, depth, K, np.zeros_like(mask), 7), model)
    assert isinstance(empty, NoEstimate) and "empty mask" in empty.reason
    no_depth = est.estimate(Observation(rgb, np.zeros_like(depth), K, mask, 7), model)
    assert isinstance(no_depth, NoEstimate) and "depth" in no_depth.reason
    tiny = np.zeros_like(mask)
    rows, cols = np.nonzero(mask)
    tiny[rows[:3], cols[:3]] = True
    few = est.estimate(Observation(rgb, depth, K, tiny, 7), model)
    assert isinstance(few, NoEstimate) and "observation points" in few.reason


def test_bad_input_raises_clear_errors(scene):
    _, model, views = scene
    est = FpfhIcpEstimator()
    with pytest.raises(ObservationError, match="obj_id=8"):
        est.estimate(_observation(views[0], obj_id=8), model)
    rgb, depth, mask, _, _ = views[0]
    with pytest.raises(ObservationError, match="millimetres"):
        est.estimate(Observation(rgb, depth * 1000.0, K, mask, 7), model)
    broken = dataclasses.replace(model, points_mm=np.full_like(model.points_mm, np.nan))
    with pytest.raises(ModelError, match="NaN"):
        est.estimate(_observation(views[0]), broken)
    with pytest.raises(ModelError, match="normals"):
        est.estimate(_observation(views[0]), dataclasses.replace(model, normals=model.normals[:10]))
    with pytest.raises(ValueError, match="voxel_frac"):
        FpfhIcpSettings(voxel_frac=0.0)
    with pytest.raises(ValueError, match="ransac_confidence"):
        FpfhIcpSettings(ransac_confidence=1.0)
    with pytest.raises(ValueError, match="seed"):
        FpfhIcpSettings(seed=-1)
