import numpy as np
import pytest
import trimesh

from sim_scenes.errors import MeshError, UnknownObjectError
from sim_scenes.objects import TEST_OBJECTS, ObjectLibrary


def _box_stl(path, extents_mm=(50.0, 60.0, 70.0), offset_mm=(100.0, -20.0, 35.0)):
    box = trimesh.creation.box(extents=extents_mm)
    box.apply_translation(offset_mm)
    box.export(path)
    return path


@pytest.fixture
def library(tmp_path):
    return ObjectLibrary(cache_dir=tmp_path / "cache")


def test_default_library_ids_names_and_splits(tmp_path):
    lib = ObjectLibrary.default(cache_dir=tmp_path)
    ids = lib.ids()
    assert len(ids) == len(set(ids)) == 40
    assert ids[:21] == list(range(1, 22))  # YCB-V keeps BOP's YCB-V ids
    assert lib.get(5).name == "006_mustard_bottle"
    assert lib.get("alphabet_soup").obj_id == 101
    assert lib.get("white_bowl").source == "gso"
    assert not any(n.startswith(("green_", "red_", "yellow_", "bigger_")) for n in lib.names())
    test = [lib.get(n) for n in lib.names(split="test")]
    train = [lib.get(n) for n in lib.names(split="train")]
    assert {a.name for a in test} == set(TEST_OBJECTS)
    for subset in (test, train):  # both splits hold textured and untextured objects
        assert {a.textured for a in subset} == {True, False}
    assert not set(lib.names(split="test")) & set(lib.names(split="train"))


def test_unknown_object_gives_did_you_mean(tmp_path):
    lib = ObjectLibrary.default(cache_dir=tmp_path)
    with pytest.raises(UnknownObjectError, match="did you mean '006_mustard_bottle'"):
        lib.get("mustard")
    with pytest.raises(UnknownObjectError, match="obj_id=77"):
        lib.get(77)


def test_builtin_plate_is_in_bop_model_frame(tmp_path):
    plate = ObjectLibrary.default(cache_dir=tmp_path).get("plate")
    mesh = plate.mesh_mm
    np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0.0, atol=1e-6)  # origin at bbox centre
    info = plate.model_info
    assert 120 < info.diameter_mm < 160  # a ~14 cm plate, in mm
    np.testing.assert_allclose(info.min_xyz_mm, mesh.bounds[0], atol=1e-6)
    assert len(info.symmetries_continuous) == 1  # plain glaze: symmetric about its axis
    np.testing.assert_allclose(info.symmetries_continuous[0][0], [0, 0, 1])
    assert isinstance(mesh.visual, trimesh.visual.TextureVisuals)
    assert plate.render_mesh.texture_rgb is not None
    # the package's 10 collision boxes, clipped to the mesh's convex hull (they stuck out below it)
    from scipy.spatial import ConvexHull

    parts = plate.collision_parts
    assert len(parts) == 10 and all(p.kind == "mesh" for p in parts)
    hull = ConvexHull(np.asarray(mesh.vertices) / 1000.0)
    for part in parts:
        outside = part.vertices_m @ hull.equations[:, :3].T + hull.equations[:, 3]
        assert outside.max() < 1e-3  # within a millimetre of the surface's hull (the mesh is decimated)
    assert 0.05 < plate.mass_kg < 1.0


def test_ycb_object_recentred_with_derived_symmetry(tmp_path):
    marker = ObjectLibrary.default(cache_dir=tmp_path).get("040_large_marker")
    info = marker.model_info
    assert 110 < info.size_xyz_mm.max() < 130  # the marker is ~12 cm long
    np.testing.assert_allclose(info.min_xyz_mm + info.size_xyz_mm / 2, 0.0, atol=1e-6)
    long_axis = int(np.argmax(info.size_xyz_mm))
    axes = [np.argmax(np.abs(a)) for a, _ in info.symmetries_continuous]
    assert axes == [long_axis]  # a marker is a cylinder about its long axis
    assert len(marker.mesh_mm.faces) <= 5000  # decimated for the CPU rasteriser
    assert marker.collision_parts[0].kind == "mesh"
    assert marker.mass_kg == pytest.approx(0.016)


def test_add_mesh_box_model_info_and_mass(library, tmp_path):
    asset = library.add_mesh(_box_stl(tmp_path / "box.stl"), unit="mm", density_kg_m3=500.0)
    assert asset.obj_id == 1001 and asset.name == "box" and asset.source == "custom"
    assert library.get("box") is asset
    info = asset.model_info
    np.testing.assert_allclose(info.size_xyz_mm, [50, 60, 70], atol=1e-6)
    np.testing.assert_allclose(info.min_xyz_mm, [-25, -30, -35], atol=1e-6)
    assert info.diameter_mm == pytest.approx(np.linalg.norm([50, 60, 70]))
    # a box with three different sides: the three half turns, nothing continuous
    assert len(info.symmetries_discrete) == 3 and info.symmetries_continuous == ()
    for T in info.symmetries_discrete:
        np.testing.assert_allclose(np.abs(np.diag(T[:3, :3])).sum(), 3.0)
    assert asset.mass_kg == pytest.approx(500.0 * 0.05 * 0.06 * 0.07, rel=1e-6)
    second = library.add_mesh(_box_stl(tmp_path / "box.stl"), unit="mm")
    assert second.name == "box_2" and second.obj_id == 1002


def test_add_mesh_cylinder_has_continuous_symmetry(library, tmp_path):
    path = tmp_path / "can.ply"
    trimesh.creation.cylinder(radius=0.03, height=0.1, sections=64).export(path)
    info = library.add_mesh(path, unit="m").model_info
    assert len(info.symmetries_continuous) == 1
    np.testing.assert_allclose(np.abs(info.symmetries_continuous[0][0]), [0, 0, 1])
    assert len(info.symmetries_discrete) >= 1  # and upside down


def test_add_mesh_keeps_texture(library, tmp_path):
    from PIL import Image

    box = trimesh.creation.box(extents=(0.04, 0.05, 0.06))
    uv = np.random.default_rng(0).random((len(box.vertices), 2))
    image = Image.fromarray((np.random.default_rng(1).random((32, 32, 3)) * 255).astype(np.uint8))
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=image)
    box.export(tmp_path / "tex.obj")
    asset = library.add_mesh(tmp_path / "tex.obj", unit="m")
    assert asset.textured
    assert isinstance(asset.mesh_mm.visual, trimesh.visual.TextureVisuals)
    assert asset.render_mesh.texture_rgb.shape == (32, 32, 3)
    assert asset.model_info.symmetries_discrete.shape == (0, 4, 4)  # texture breaks symmetry


@pytest.mark.slow  # coacd takes 10-60 s even on a small mesh; the hull path is tested above
def test_add_mesh_coacd_for_concave_shape_is_cached(library, tmp_path):
    cup = trimesh.creation.annulus(r_min=0.02, r_max=0.03, height=0.05, sections=24)
    base = trimesh.creation.cylinder(radius=0.03, height=0.01, sections=24)
    base.apply_translation([0, 0, -0.03])
    path = tmp_path / "cup.stl"
    trimesh.util.concatenate([cup, base]).export(path)
    asset = library.add_mesh(path, unit="m", collision="coacd")
    parts = asset.collision_parts
    assert len(parts) > 1 and all(p.kind == "mesh" for p in parts)
    cached = list((tmp_path / "cache").glob("coacd-*.npz"))
    assert len(cached) == 1
    again = library.add_mesh(path, unit="m", collision="coacd", name="cup_again").collision_parts
    assert len(again) == len(parts)


def test_add_mesh_bad_inputs(library, tmp_path):
    with pytest.raises(MeshError, match="does not exist"):
        library.add_mesh(tmp_path / "nope.obj")
    (tmp_path / "corrupt.stl").write_bytes(b"\x00\x01garbage" * 3)
    with pytest.raises(MeshError, match="corrupt.stl"):
        library.add_mesh(tmp_path / "corrupt.stl")
    (tmp_path / "empty.obj").write_text("# no geometry\nv 0 0 0\nv 1 0 0\n")
    with pytest.raises(MeshError, match="no triangles"):
        library.add_mesh(tmp_path / "empty.obj")
    flat = trimesh.Trimesh(vertices=[[0, 0, 0], [50, 0, 0], [0, 50, 0], [50, 50, 0]], faces=[[0, 1, 2], [1, 3, 2]])
    flat.export(tmp_path / "flat.ply")
    with pytest.raises(MeshError, match="flat"):
        library.add_mesh(tmp_path / "flat.ply", unit="mm")
    _box_stl(tmp_path / "mug.stl", extents_mm=(20.0, 15.0, 12.0))
    with pytest.raises(MeshError, match=r"20\.00 m across.*unit='cm'"):  # a 20 m mug: the file is not in metres
        library.add_mesh(tmp_path / "mug.stl", unit="m")
    _box_stl(tmp_path / "tiny.stl", extents_mm=(0.05, 0.02, 0.02))
    with pytest.raises(MeshError, match="0.05 mm across"):
        library.add_mesh(tmp_path / "tiny.stl", unit="mm")
    with pytest.raises(MeshError, match="unit='inch'"):
        library.add_mesh(tmp_path / "mug.stl", unit="inch")
    (tmp_path / "model.fbx").write_text("x")
    with pytest.raises(MeshError, match="unsupported mesh format"):
        library.add_mesh(tmp_path / "model.fbx")


def test_a_one_triangle_mesh_is_named_for_what_it_is(library, tmp_path):
    trimesh.Trimesh(vertices=[[0, 0, 0], [50, 0, 0], [0, 50, 0]], faces=[[0, 1, 2]]).export(tmp_path / "one.ply")
    with pytest.raises(MeshError, match="only 1 triangle") as info:
        library.add_mesh(tmp_path / "one.ply", unit="mm")
    assert "no triangles" not in str(info.value)
