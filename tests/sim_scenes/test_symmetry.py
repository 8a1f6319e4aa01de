"""Symmetry detection of untextured meshes (sim_scenes.symmetry): BOP ``models_info`` symmetries."""

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

from sim_scenes.symmetry import detect_symmetries


def _star_prism(points=5, outer_mm=45.0, inner_mm=19.0, height_mm=30.0):
    """A star prism recentred on its bbox centre, which is not the star's centre for odd ``points``."""
    angles = np.pi / 2 + np.arange(2 * points) * np.pi / points
    radii = np.where(np.arange(2 * points) % 2 == 0, outer_mm, inner_mm)
    ring = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)
    faces = np.array([[0, 1 + i, 1 + (i + 1) % (2 * points)] for i in range(2 * points)])
    mesh = trimesh.creation.extrude_triangulation(np.vstack([[0.0, 0.0], ring]), faces, height_mm)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh


def _diameter(mesh):
    return float(pdist(np.asarray(mesh.vertices)).max())


def _maps_onto_itself(mesh, T, tol_mm):
    """Every vertex moved by T lies on the surface again (within tol_mm)."""
    dense = trimesh.sample.sample_surface_even(mesh, 20000, seed=0)[0]
    moved = np.asarray(mesh.vertices) @ T[:3, :3].T + T[:3, 3]
    return float(cKDTree(dense).query(moved)[0].max()) < tol_mm


def _rotation_angles_deg(discrete):
    return sorted(round(float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))))) for T in discrete)


def test_star_prism_off_its_bbox_centre_keeps_its_dihedral_group():
    mesh = _star_prism()
    discrete, continuous = detect_symmetries(mesh, _diameter(mesh))
    assert continuous == ()
    # D5: four turns about the star's axis and five flips over, the identity excluded
    assert _rotation_angles_deg(discrete) == [72, 72, 144, 144, 180, 180, 180, 180, 180]
    for T in discrete:
        assert _maps_onto_itself(mesh, T, 1.5)
    # the turns' axis passes through the star's centre, ~4 mm off the model origin
    centre = np.asarray(mesh.vertices)[0] * [1.0, 1.0, 0.0]  # the fan's centre vertex, at mid-height
    for T in discrete:
        np.testing.assert_allclose(T[:3, :3] @ centre + T[:3, 3], centre, atol=0.5)
    assert abs(centre[1]) > 3.0


def test_eight_pointed_star_is_eight_fold_not_continuous():
    prism = _star_prism(points=8, outer_mm=45.0, inner_mm=28.0)
    discrete, continuous = detect_symmetries(prism, _diameter(prism))
    assert continuous == ()
    assert len(discrete) == 15  # D8 without the identity: 7 turns about the axis, 8 flips over


def test_square_prism_turned_in_its_frame_keeps_flips_off_the_frame_axes():
    prism = trimesh.creation.box(extents=(50.0, 50.0, 20.0))
    prism.apply_transform(trimesh.transformations.rotation_matrix(np.radians(30.0), [0, 0, 1]))
    discrete, continuous = detect_symmetries(prism, _diameter(prism))
    assert continuous == () and len(discrete) == 7  # D4
    for T in discrete:
        assert _maps_onto_itself(prism, T, 1.0)


def test_unequal_l_profile_has_no_symmetry():
    legs = trimesh.util.concatenate([
        trimesh.creation.box(extents=(80, 20, 60), transform=trimesh.transformations.translation_matrix((0, -20, 10))),
        trimesh.creation.box(extents=(80, 60, 20), transform=trimesh.transformations.translation_matrix((0, 0, -30))),
    ])
    legs.apply_translation(-legs.bounds.mean(axis=0))
    discrete, continuous = detect_symmetries(legs, _diameter(legs))
    assert len(discrete) == 0 and continuous == ()


def test_cylinder_is_continuous_with_one_flip_over():
    can = trimesh.creation.cylinder(radius=30.0, height=100.0, sections=64)
    discrete, continuous = detect_symmetries(can, _diameter(can))
    assert len(continuous) == 1
    np.testing.assert_allclose(np.abs(continuous[0][0]), [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(continuous[0][1], 0.0)
    # and upside down: BOP combines each discrete symmetry with every sampled turn about the axis
    assert any(float(continuous[0][0] @ T[:3, :3] @ continuous[0][0]) < -0.99 for T in discrete)
    for T in discrete:
        assert _maps_onto_itself(can, T, 2.5)  # 1 mm sampling gaps on the caps


def test_shape_symmetric_about_its_bbox_centre_keeps_exact_zero_translations():
    box = trimesh.creation.box(extents=(50.0, 60.0, 70.0))
    discrete, _ = detect_symmetries(box, _diameter(box))
    assert len(discrete) == 3
    assert np.all(discrete[:, :3, 3] == 0.0)
    for T in discrete:
        np.testing.assert_array_equal(np.abs(T[:3, :3]), np.abs(np.diag(np.diag(T[:3, :3]))))
