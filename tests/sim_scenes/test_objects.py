from pathlib import Path

import numpy as np
import pytest
import trimesh

from sim_scenes.errors import MeshError, UnknownObjectError, UnknownSplitError
from sim_scenes.objects import SPLITS, TEST_OBJECTS, VALIDATION_OBJECTS, ObjectLibrary, parse_mesh_arg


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


# The default library as every published dataset was drawn from it (obj_id, name, split).
_DEFAULT_40 = [
    (1, "002_master_chef_can", "train"), (2, "003_cracker_box", "train"), (3, "004_sugar_box", "train"),
    (4, "005_tomato_soup_can", "test"), (5, "006_mustard_bottle", "test"), (6, "007_tuna_fish_can", "train"),
    (7, "008_pudding_box", "train"), (8, "009_gelatin_box", "train"), (9, "010_potted_meat_can", "train"),
    (10, "011_banana", "train"), (11, "019_pitcher_base", "train"), (12, "021_bleach_cleanser", "train"),
    (13, "024_bowl", "train"), (14, "025_mug", "test"), (15, "035_power_drill", "test"),
    (16, "036_wood_block", "test"), (17, "037_scissors", "train"), (18, "040_large_marker", "train"),
    (19, "051_large_clamp", "test"), (20, "052_extra_large_clamp", "train"), (21, "061_foam_brick", "train"),
    (101, "alphabet_soup", "test"), (102, "bbq_sauce", "train"), (103, "butter", "train"),
    (104, "chocolate_pudding", "train"), (105, "cookies", "test"), (106, "cream_cheese", "train"),
    (107, "ketchup", "test"), (108, "macaroni_and_cheese", "train"), (109, "milk", "train"),
    (110, "orange_juice", "test"), (111, "popcorn", "train"), (112, "salad_dressing", "train"),
    (113, "tomato_sauce", "train"), (201, "akita_black_bowl", "train"), (202, "basket", "test"),
    (203, "chefmate_8_frypan", "train"), (204, "glazed_rim_porcelain_ramekin", "train"), (205, "plate", "train"),
    (206, "white_bowl", "test"),
]


def test_the_default_library_is_unchanged(tmp_path):
    # scenes draw clutter from every library object: one more, or another order, changes every seeded scene
    assert [(a.obj_id, a.name, a.split) for a in ObjectLibrary.default(cache_dir=tmp_path)] == _DEFAULT_40


def test_three_disjoint_splits_with_validation_objects_only_on_request(tmp_path):
    lib = ObjectLibrary.default(cache_dir=tmp_path, validation=True)
    assert [(a.obj_id, a.name, a.split) for a in lib][:40] == _DEFAULT_40  # the validation objects come after
    splits = {split: set(lib.names(split=split)) for split in SPLITS}
    assert splits["test"] == set(TEST_OBJECTS) and splits["val"] == set(VALIDATION_OBJECTS)
    assert sum(len(names) for names in splits.values()) == len(lib) == len(set().union(*splits.values()))
    val = [lib.get(n) for n in lib.names(split="val")]
    assert len(val) >= 8 and all(a.obj_id > 206 for a in val)
    assert sum(a.textured for a in val) >= 3 and sum(not a.textured for a in val) >= 3
    shared = ObjectLibrary.default(validation=True)  # the shared cache: decimating nine scans costs ~9 s
    assert all(60 < shared.get(a.name).diameter_mm < 240 for a in val)  # household sizes, random-target sized
    default = ObjectLibrary.default(cache_dir=tmp_path)
    with pytest.raises(UnknownObjectError, match="validation-split object, in ObjectLibrary.default"):
        default.get("077_rubiks_cube")
    with pytest.raises(UnknownObjectError, match="validation-split object"):
        default.get(301)
    with pytest.raises(UnknownSplitError, match="split='unseen': pick one of 'train', 'val', 'test'"):
        lib.names(split="unseen")


def test_libero_mug_is_upright_textured_with_its_package_parts(tmp_path):
    # an OBJ mesh (Y up) turned Z up by its geom's quat: the loader applies the mesh geom's pose
    mug = ObjectLibrary.default(cache_dir=tmp_path, validation=True).get("libero_mug")
    assert mug.split == "val" and mug.textured and mug.source == "libero"
    np.testing.assert_allclose(mug.size_xyz_mm, [123, 89, 72], atol=1.0)  # handle along x, 72 mm tall
    assert mug.render_mesh.texture_rgb is not None
    parts = mug.collision_parts
    assert len(parts) == 34  # 20 wall boxes, the base, 13 handle boxes
    lo = np.min([p.vertices_m.min(axis=0) for p in parts], axis=0) * 1000
    np.testing.assert_allclose(lo[2], mug.min_xyz_mm[2], atol=1.0)  # the base rests where the mesh ends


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
    _box_stl(tmp_path / "box.stl")
    with pytest.raises(MeshError, match="split='unseen'; pass 'train', 'val' or 'test'"):
        library.add_mesh(tmp_path / "box.stl", split="unseen")
    assert library.add_mesh(tmp_path / "box.stl", split="val").split == "val"
    assert library.names(split="val") == ["box"]


def test_a_one_triangle_mesh_is_named_for_what_it_is(library, tmp_path):
    trimesh.Trimesh(vertices=[[0, 0, 0], [50, 0, 0], [0, 50, 0]], faces=[[0, 1, 2]]).export(tmp_path / "one.ply")
    with pytest.raises(MeshError, match="only 1 triangle") as info:
        library.add_mesh(tmp_path / "one.ply", unit="mm")
    assert "no triangles" not in str(info.value)


# ---------------------------------------------------------------------------------------------
# Bad inputs of issue 33: dense and inside-out meshes, an unusable or corrupt cache


def test_a_dense_mesh_gets_its_collision_hull_from_the_decimated_mesh(tmp_path, monkeypatch):
    import sim_scenes.objects as objects

    # the limits scaled down, so a 20k-triangle sphere stands for a 5M-triangle scan (which took
    # 300 s and 10 GB in the hull of its 2.6M raw vertices before)
    monkeypatch.setattr(objects, "MAX_SOURCE_COLLISION_VERTICES", 2_000)
    monkeypatch.setattr(objects, "MAX_QUADRIC_INPUT_FACES", 10_000)
    monkeypatch.setattr(objects, "CLUSTERED_FACES", 8_000)
    monkeypatch.setattr(objects, "MAX_CHECKED_VERTICES", 1_000)
    seen = []
    real_hull = objects._hull_vertices
    monkeypatch.setattr(objects, "_hull_vertices", lambda points: seen.append(len(points)) or real_hull(points))
    path = tmp_path / "sphere.ply"
    trimesh.creation.icosphere(subdivisions=5, radius=40.0).export(path)  # 20480 faces, 10242 vertices
    asset = ObjectLibrary(cache_dir=tmp_path / "cache").add_mesh(path, unit="mm")
    hull = asset.collision_parts[0].vertices_m
    assert len(asset.mesh_mm.faces) <= 5000
    assert seen and max(seen) <= len(asset.mesh_mm.vertices) < 10242  # never the raw vertices
    assert len(hull) <= 128 and np.linalg.norm(hull, axis=1).max() == pytest.approx(0.040, abs=1e-3)
    assert asset.mass_kg == pytest.approx(500.0 * 4 / 3 * np.pi * 0.04**3, rel=0.15)  # a 128-vertex inner hull


def test_an_inside_out_mesh_is_turned_outward_with_a_warning(library, tmp_path, caplog):
    box = trimesh.creation.box(extents=(50.0, 60.0, 70.0))
    box.invert()  # faces wound inwards: normals into the box, signed volume negative
    assert box.volume < 0
    box.export(tmp_path / "inside_out.stl")
    asset = library.add_mesh(tmp_path / "inside_out.stl", unit="mm")
    assert "inside_out.stl: the mesh is inside out" in caplog.text and "faces were reversed" in caplog.text
    mesh = asset.mesh_mm
    assert mesh.volume == pytest.approx(50.0 * 60.0 * 70.0)
    assert (np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles_center) > 0).all()  # outward
    caplog.clear()
    _box_stl(tmp_path / "fine.stl")
    library.add_mesh(tmp_path / "fine.stl", unit="mm")
    assert "inside out" not in caplog.text


def test_a_cache_folder_that_is_a_file_is_named(tmp_path, monkeypatch):
    from sim_scenes.errors import SimScenesError

    blocker = tmp_path / "cache_file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("WALDO_BENCH_CACHE", str(blocker))
    with pytest.raises(SimScenesError, match=f"WALDO_BENCH_CACHE={blocker} is a file, not a folder; point"):
        ObjectLibrary()
    with pytest.raises(SimScenesError, match=r"cache_dir .*lies under .*cache_file, which is a file"):
        ObjectLibrary(cache_dir=blocker / "sub")
    assert blocker.read_text() == "not a folder"


def test_truncated_cache_entries_are_rebuilt_with_a_warning(tmp_path, caplog):
    path = tmp_path / "brick.ply"
    box = trimesh.creation.box(extents=(50.0, 60.0, 70.0))
    for _ in range(5):
        box = box.subdivide()
    box.export(path)  # 12288 faces: decimated, and both the decimation and the symmetries cached
    cache = tmp_path / "cache"
    first = ObjectLibrary(cache_dir=cache).add_mesh(path, unit="mm")
    info = first.model_info
    entries = sorted(cache.glob("*.npz"))
    assert {p.name.split("-")[0] for p in entries} == {"sim", "sym"}
    for entry in entries:
        entry.write_bytes(entry.read_bytes()[: entry.stat().st_size // 2])
    again = ObjectLibrary(cache_dir=cache).add_mesh(path, unit="mm")
    np.testing.assert_array_equal(again.mesh_mm.vertices, first.mesh_mm.vertices)
    np.testing.assert_allclose(again.model_info.symmetries_discrete, info.symmetries_discrete)
    for entry in entries:
        assert f"cache entry {entry} is unreadable" in caplog.text and "rebuilding it" in caplog.text
        np.load(entry)  # rewritten whole


def test_mesh_argument_units():
    assert parse_mesh_arg("mug.obj:cm") == (parse_mesh_arg("mug.obj")[0], "cm")
    assert parse_mesh_arg("/data/mug.obj")[1] == "mm"
    assert parse_mesh_arg("C:/x/mug.stl:m")[1] == "m"
    assert parse_mesh_arg("C:/x/mug.stl") == (Path("C:/x/mug.stl"), "mm")  # a drive letter is no unit
    with pytest.raises(MeshError, match=r"'mug.obj:inch': unit 'inch' is not one of \['mm', 'cm', 'm'\]"):
        parse_mesh_arg("mug.obj:inch")
