import numpy as np
import pytest
import trimesh

from waldo.descriptors import descriptor_dim, fitted_normals, fpfh_descriptors, model_descriptors
from waldo.errors import ObservationError
from waldo.geometry import random_rotation


def _surface(n=1500, seed=0):
    mesh = trimesh.creation.capsule(height=1.0, radius=0.4)
    pts, faces = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return pts.astype(np.float64), mesh.face_normals[faces].astype(np.float64)


def test_shape_and_range():
    pts, nrm = _surface()
    d = fpfh_descriptors(pts, nrm, (0.2, 0.4))
    assert d.shape == (len(pts), descriptor_dim((0.2, 0.4))) == (len(pts), 66)
    assert d.dtype == np.float32 and np.isfinite(d).all() and d.min() >= 0 and d.max() <= np.sqrt(2) + 1e-6
    assert fpfh_descriptors(pts, nrm, ()).shape == (len(pts), 0)


def test_invariant_to_rigid_motion():
    pts, nrm = _surface()
    R = random_rotation(np.random.default_rng(3))
    t = np.array([0.3, -1.2, 2.0])
    # no voxel grid: the grid itself is axis-aligned, so only the histograms are exactly invariant
    a = fpfh_descriptors(pts, nrm, (0.3,), voxel=0.0)
    b = fpfh_descriptors(pts @ R.T + t, nrm @ R.T, (0.3,), voxel=0.0)
    np.testing.assert_allclose(a, b, atol=1e-4)
    # on the voxel grid, each point's descriptor stays close to the rigidly moved one
    a = fpfh_descriptors(pts, nrm, (0.3,))
    b = fpfh_descriptors(pts @ R.T + t, nrm @ R.T, (0.3,))
    same = np.linalg.norm(a - b, axis=1)
    other = np.linalg.norm(a - b[np.random.default_rng(0).permutation(len(b))], axis=1)
    assert np.median(same) < 0.6 * np.median(other)


def test_descriptors_tell_surface_kinds_apart():
    pts, nrm = _surface(3000)
    d = fpfh_descriptors(pts, nrm, (0.2,))
    on_cap = np.abs(pts[:, 2]) > 0.75  # spherical caps vs the cylinder's side
    side = np.abs(pts[:, 2]) < 0.3
    gap = np.linalg.norm(d[on_cap].mean(0) - d[side].mean(0))
    spread = np.linalg.norm(d[side] - d[side].mean(0), axis=1).mean()
    assert gap > 0.5 * spread


def test_bad_input_names_the_problem():
    pts, nrm = _surface(50)
    with pytest.raises(ObservationError, match="shape"):
        fpfh_descriptors(pts[:, :2], nrm, (0.2,))
    pts[3] = np.nan
    with pytest.raises(ObservationError, match="non-finite"):
        fpfh_descriptors(pts, nrm, (0.2,))


def test_model_descriptors_are_cached_per_object(box_scene):
    model = box_scene.model
    a = model_descriptors(model, (0.2, 0.4))
    assert a.shape == (len(model.points_mm), 66)
    assert model_descriptors(model, (0.2, 0.4)) is a
    assert model_descriptors(model, (0.3,)).shape[1] == 33


def test_fitted_normals_smooth_a_noisy_plane_and_face_the_camera():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, size=(2000, 2))
    pts = np.column_stack([xy, 3.0 + rng.normal(0, 0.01, 2000)])  # a plane 3 units in front of the camera
    n = fitted_normals(pts, np.zeros(3), radius=0.15)
    assert n.shape == (2000, 3) and n.dtype == np.float32
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    assert np.median(n[:, 2]) < -0.99  # towards the camera at the origin, within ~8 degrees
    behind = fitted_normals(pts, np.array([0.0, 0.0, 6.0]), radius=0.15)
    assert np.median(behind[:, 2]) > 0.99  # the same plane seen from the other side
    with pytest.raises(ObservationError, match="finite"):
        fitted_normals(np.full((5, 3), np.nan), np.zeros(3), radius=0.15)
