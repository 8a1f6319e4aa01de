import json
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from bop_fixtures import H, W, box_model, model_for, synthetic_frame

import sim_scenes.bop as bop
from sim_scenes.bop import BopDataset, BopWriter, Target, write_bop_dataset
from sim_scenes.errors import BopFormatError

BANDS = [(0.3, 0.6), (0.0, 0.1), (0.6, 0.9)]


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("bop")
    frames = [synthetic_frame(seed, band) for seed, band in enumerate(BANDS)]
    write_bop_dataset(root, frames, [model_for(i) for i in (1, 2, 3)], requested_visibility=BANDS)
    return root


# ---------------------------------------------------------------------------------------------
# An independent check of the BOP format rules (bop_toolkit's docs/bop_datasets_format.md and
# the types its inout.load_ply parses), reading the raw files, not through BopDataset.

PLY_TYPES = {"float": ("f", 4), "double": ("d", 8), "int": ("i", 4), "uchar": ("B", 1)}


def _read_ply_like_bop_toolkit(path: Path) -> dict:
    with open(path, "rb") as fh:
        header = []
        while True:
            line = fh.readline().decode("ascii").rstrip("\n")
            header.append(line)
            if line == "end_header":
                break
        assert header[0] == "ply" and header[1] == "format binary_little_endian 1.0"
        n_vert = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
        n_face = int(next(h for h in header if h.startswith("element face")).split()[-1])
        face_i = header.index(next(h for h in header if h.startswith("element face")))
        props = [(h.split()[2], h.split()[1]) for h in header[:face_i] if h.startswith("property")]
        assert all(t in PLY_TYPES for _, t in props), props
        assert header[face_i + 1] == "property list uchar int vertex_indices"
        fmt = "<" + "".join(PLY_TYPES[t][0] for _, t in props)
        size = struct.calcsize(fmt)
        verts = [dict(zip([n for n, _ in props], struct.unpack(fmt, fh.read(size)), strict=True)) for _ in range(n_vert)]
        faces = []
        for _ in range(n_face):
            (n,) = struct.unpack("<B", fh.read(1))
            assert n == 3
            faces.append(struct.unpack("<3i", fh.read(12)))
        assert fh.read() == b""
    texture = next((h.split()[-1] for h in header if h.startswith("comment TextureFile")), None)
    return {"verts": verts, "faces": np.array(faces), "props": [n for n, _ in props], "texture": texture}


def _png(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image is not None, path
    return image


def test_written_files_follow_bop_format(dataset_root):
    root = dataset_root
    # Models: PLY the toolkit can parse, in mm, with colours or texture; models_info keys.
    info = json.loads((root / "models" / "models_info.json").read_text())
    assert sorted(info) == ["1", "2", "3"]
    for key, entry in info.items():
        assert {"diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"} <= set(entry)
        ply = _read_ply_like_bop_toolkit(root / "models" / f"obj_{int(key):06d}.ply")
        pts = np.array([[v["x"], v["y"], v["z"]] for v in ply["verts"]])
        np.testing.assert_allclose(pts.min(0), [entry["min_x"], entry["min_y"], entry["min_z"]], atol=1e-3)
        np.testing.assert_allclose(np.ptp(pts, 0), [entry["size_x"], entry["size_y"], entry["size_z"]], atol=1e-3)
        assert {"nx", "ny", "nz"} <= set(ply["props"])
        if key == "2":
            assert ply["texture"] == "obj_000002.png" and {"texture_u", "texture_v"} <= set(ply["props"])
            assert _png(root / "models" / "obj_000002.png").dtype == np.uint8
        else:
            assert ply["texture"] is None and {"red", "green", "blue"} <= set(ply["props"])
        for sym in entry.get("symmetries_discrete", []):
            assert len(sym) == 16 and sym[12:] == [0.0, 0.0, 0.0, 1.0]  # flattened row-major 4x4
        for sym in entry.get("symmetries_continuous", []):
            assert len(sym["axis"]) == 3 and len(sym["offset"]) == 3
    assert "symmetries_continuous" in info["3"] and "symmetries_continuous" not in info["1"]
    # The toolkit's evaluation reads models_eval/: same info, colour-only PLYs with the same vertices.
    assert json.loads((root / "models_eval" / "models_info.json").read_text()) == info
    for key in info:
        ply = _read_ply_like_bop_toolkit(root / "models_eval" / f"obj_{int(key):06d}.ply")
        full = _read_ply_like_bop_toolkit(root / "models" / f"obj_{int(key):06d}.ply")
        assert ply["texture"] is None and {"red", "green", "blue"} <= set(ply["props"])
        assert [(v["x"], v["y"], v["z"]) for v in ply["verts"]] == [(v["x"], v["y"], v["z"]) for v in full["verts"]]
    camera_json = json.loads((root / "camera.json").read_text())
    assert camera_json == {"cx": W / 2, "cy": H / 2, "depth_scale": 0.1, "fx": 40.0, "fy": 40.0, "height": H, "width": W}

    scene = root / "test" / "000001"
    camera = json.loads((scene / "scene_camera.json").read_text())
    scene_gt = json.loads((scene / "scene_gt.json").read_text())
    gt_info = json.loads((scene / "scene_gt_info.json").read_text())
    assert sorted(camera, key=int) == sorted(scene_gt, key=int) == sorted(gt_info, key=int) == ["0", "1", "2"]
    for im_key in camera:
        im = int(im_key)
        cam = camera[im_key]
        assert len(cam["cam_K"]) == 9 and len(cam["cam_R_w2c"]) == 9 and len(cam["cam_t_w2c"]) == 3
        assert cam["cam_K"][2] == W / 2 and cam["cam_K"][5] == H / 2 and cam["cam_K"][8] == 1.0  # row-major
        R_w2c = np.array(cam["cam_R_w2c"]).reshape(3, 3)
        np.testing.assert_allclose(R_w2c @ R_w2c.T, np.eye(3), atol=1e-9)
        rgb = _png(scene / "rgb" / f"{im:06d}.png")
        depth = _png(scene / "depth" / f"{im:06d}.png")
        assert rgb.dtype == np.uint8 and rgb.shape == (H, W, 3)
        assert depth.dtype == np.uint16 and depth.shape == (H, W)
        # Background wall at 1.5 m reads 15000 with depth_scale 0.1 (PNG x scale = mm).
        assert cam["depth_scale"] == pytest.approx(0.1) and depth[H - 1, 0] * cam["depth_scale"] == pytest.approx(1500.0)
        assert len(scene_gt[im_key]) == len(gt_info[im_key]) == 3
        for gt_id, (gt, gi) in enumerate(zip(scene_gt[im_key], gt_info[im_key], strict=True)):
            assert isinstance(gt["obj_id"], int) and len(gt["cam_R_m2c"]) == 9 and len(gt["cam_t_m2c"]) == 3
            R = np.array(gt["cam_R_m2c"]).reshape(3, 3)
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
            mask = _png(scene / "mask" / f"{im:06d}_{gt_id:06d}.png")
            visib = _png(scene / "mask_visib" / f"{im:06d}_{gt_id:06d}.png")
            assert mask.dtype == visib.dtype == np.uint8 and mask.shape == visib.shape == (H, W)
            assert set(np.unique(mask)) <= {0, 255} and set(np.unique(visib)) <= {0, 255}
            mask, visib = mask > 0, visib > 0
            assert not (visib & ~mask).any(), "mask_visib must lie inside mask"
            assert gi["px_count_visib"] == visib.sum()
            assert gi["px_count_valid"] == (mask & (depth > 0)).sum()
            assert gi["px_count_all"] >= mask.sum()
            assert gi["visib_fract"] == pytest.approx(gi["px_count_visib"] / gi["px_count_all"])
            rows, cols = np.nonzero(visib)
            if len(rows):
                assert gi["bbox_visib"] == [cols.min(), rows.min(), np.ptp(cols) + 1, np.ptp(rows) + 1]
            assert all(isinstance(v, int) for v in gi["bbox_obj"] + gi["bbox_visib"])
    # The border-crossing instance has silhouette pixels outside the image.
    assert gt_info["0"][2]["px_count_all"] > (_png(scene / "mask" / "000000_000002.png") > 0).sum()

    # Targets: BOP19 keeps visib_fract >= 0.1; the "all" file keeps the 0-10 % decile too.
    for name in ("test_targets_bop19.json", "test_targets_all.json", "test_targets_occlusion.json"):
        for t in json.loads((root / name).read_text()):
            assert set(t) == {"scene_id", "im_id", "obj_id", "inst_count"} and t["inst_count"] >= 1
    bop19 = {(t["im_id"], t["obj_id"]) for t in json.loads((root / "test_targets_bop19.json").read_text())}
    all_t = {(t["im_id"], t["obj_id"]) for t in json.loads((root / "test_targets_all.json").read_text())}
    for im_key, infos in gt_info.items():
        for gt, gi in zip(scene_gt[im_key], infos, strict=True):
            key = (int(im_key), gt["obj_id"])
            assert (key in bop19) == (gi["visib_fract"] >= 0.1)
            assert (key in all_t) == (gi["px_count_visib"] > 0)
    assert (1, 1) in all_t and (1, 1) not in bop19  # image 1's target was asked for 0-10 %
    occ = json.loads((scene / "scene_occlusion.json").read_text())
    assert occ["1"]["requested_visibility"] == [0.0, 0.1] and occ["1"]["target_gt_id"] == 0
    assert occ["1"]["achieved_visib_fract"] == gt_info["1"][0]["visib_fract"]


def test_reader_round_trips_frames(dataset_root):
    ds = BopDataset(dataset_root)
    assert ds.scene_ids() == [1] and ds.image_ids(1) == [0, 1, 2]
    for im_id, band in enumerate(BANDS):
        expected = synthetic_frame(im_id, band)
        frame = ds.load_frame(1, im_id)
        np.testing.assert_array_equal(frame.rgb, expected.rgb)
        np.testing.assert_allclose(frame.depth_m, expected.depth_m, atol=5e-5)  # 0.1 mm quantisation
        np.testing.assert_array_equal(frame.segmentation, expected.segmentation)
        np.testing.assert_allclose(frame.K, expected.K)
        np.testing.assert_allclose(frame.T_world_cam, expected.T_world_cam, atol=1e-9)
        assert frame.target_index == 0
        for got, want in zip(frame.instances, expected.instances, strict=True):
            assert got.obj_id == want.obj_id and got.name == f"box{want.obj_id}"
            np.testing.assert_allclose(got.R_cam_obj, want.R_cam_obj)
            np.testing.assert_allclose(got.t_cam_obj_mm, want.t_cam_obj_mm)
            np.testing.assert_array_equal(got.mask_full, want.mask_full)
            np.testing.assert_array_equal(got.mask_visib, want.mask_visib)
            assert (got.px_count_all, got.px_count_valid, got.px_count_visib) == (
                want.px_count_all,
                want.px_count_valid,
                want.px_count_visib,
            )
            assert got.visib_fract == want.visib_fract and got.bbox_visib == want.bbox_visib
        meta = ds.image_meta(1, im_id)
        assert meta["requested_visibility"] == list(band) and meta["target_obj_id"] == 1
        assert meta["achieved_visib_fract"] == expected.instances[0].visib_fract
    K, depth_scale = ds.camera(1, 0)
    assert K.shape == (3, 3) and depth_scale == pytest.approx(0.1)
    light = ds.gt(1, 0, masks=False)
    assert light[0].mask_full.shape == (0, 0) and light[0].px_count_all == synthetic_frame(0, BANDS[0]).instances[0].px_count_all
    assert Target(1, 1, 1, 1) in ds.targets("all") and Target(1, 1, 1, 1) not in ds.targets("bop19")
    assert [t.im_id for t in ds.targets("occlusion")] == [0, 1, 2]


def test_models_round_trip(dataset_root):
    ds = BopDataset(dataset_root)
    infos = ds.models_info
    assert sorted(infos) == [1, 2, 3] and infos[2].name == "box2"
    want = box_model(3, (50.0, 50.0, 80.0)).info
    assert infos[3].diameter_mm == pytest.approx(want.diameter_mm)
    np.testing.assert_allclose(infos[3].symmetries_discrete, want.symmetries_discrete)
    np.testing.assert_allclose(infos[3].symmetries_continuous[0][0], [0, 0, 1])
    mesh = ds.model_mesh(1)
    src = box_model(1).mesh_mm
    np.testing.assert_allclose(mesh.vertices, src.vertices, atol=1e-4)
    np.testing.assert_array_equal(mesh.faces, src.faces)
    np.testing.assert_array_equal(mesh.visual.vertex_colors[:, :3], src.visual.vertex_colors[:, :3])
    textured = ds.model_mesh(2)
    assert textured.visual.kind == "texture"
    np.testing.assert_allclose(textured.visual.uv, box_model(2, textured=True).mesh_mm.visual.uv, atol=1e-6)
    assert np.asarray(textured.visual.material.image).shape[:2] == (8, 8)


def test_same_input_writes_identical_files(tmp_path):
    def write(root):
        write_bop_dataset(root, [synthetic_frame(7, (0.2, 0.5))], [model_for(1), model_for(2), model_for(3)])
        return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    a, b = write(tmp_path / "a"), write(tmp_path / "b")
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    assert not any(k.name.endswith(".tmp") for k in a)


def test_crash_mid_image_is_not_listed(tmp_path, monkeypatch):
    real = bop._write_bytes_atomic
    calls = {"n": 0}

    def crash_on_fifth_png_of_second_image(path, data):
        if path.suffix == ".png" and "test" in path.parts:  # an image's PNGs, not the models' textures
            calls["n"] += 1
            if calls["n"] == 8 + 5:  # image 0 writes 2 + 2 * 3 = 8 PNGs
                raise OSError("simulated crash")
        real(path, data)

    monkeypatch.setattr(bop, "_write_bytes_atomic", crash_on_fifth_png_of_second_image)
    with pytest.raises(OSError, match="simulated"):
        write_bop_dataset(tmp_path, [synthetic_frame(0), synthetic_frame(1)], [model_for(1), model_for(2), model_for(3)])
    # Image 1's rgb/depth/first mask exist on disk, but no index lists it.
    assert (tmp_path / "test" / "000001" / "rgb" / "000001.png").exists()
    ds = BopDataset(tmp_path)
    assert ds.image_ids(1) == [0]
    assert {t.im_id for t in ds.targets("all")} == {0}
    np.testing.assert_array_equal(ds.load_frame(1, 0).rgb, synthetic_frame(0).rgb)


def test_writer_rejects_inconsistent_frames(tmp_path):
    frame = synthetic_frame(0)
    inst = frame.instances[0]
    bad_visib = inst.mask_visib.copy()
    bad_visib[0, 0] = True  # outside the full mask
    from dataclasses import replace

    bad = replace(frame, instances=(replace(inst, mask_visib=bad_visib, px_count_visib=int(bad_visib.sum())),))
    with BopWriter(tmp_path) as writer, pytest.raises(BopFormatError, match="mask_visib has pixels outside"):
        writer.write_frame(1, 0, bad)
    bad = replace(frame, instances=(replace(inst, px_count_visib=inst.px_count_visib + 1),))
    with BopWriter(tmp_path) as writer, pytest.raises(BopFormatError, match="px_count_visib"):
        writer.write_frame(1, 0, bad)
    bad = replace(frame, rgb=frame.rgb.astype(np.float32))
    with BopWriter(tmp_path) as writer, pytest.raises(BopFormatError, match=r"\(H, W, 3\) uint8"):
        writer.write_frame(1, 0, bad)
    assert not (tmp_path / "test").exists()  # rejected before anything was written


def _copy(root: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(root, dst)
    return dst


def test_malformed_datasets_raise_naming_the_file(dataset_root, tmp_path):
    with pytest.raises(BopFormatError, match="does not exist"):
        BopDataset(tmp_path / "nowhere")

    root = _copy(dataset_root, tmp_path / "a")
    (root / "models" / "models_info.json").write_text("{not json")
    with pytest.raises(BopFormatError, match=r"models_info\.json: not valid JSON"):
        _ = BopDataset(root).models_info

    root = _copy(dataset_root, tmp_path / "b")
    (root / "test" / "000001" / "mask_visib" / "000001_000002.png").unlink()
    with pytest.raises(BopFormatError, match=r"000001_000002\.png: image file is missing"):
        BopDataset(root).gt(1, 1)

    root = _copy(dataset_root, tmp_path / "c")
    path = root / "test" / "000001" / "scene_gt.json"
    content = json.loads(path.read_text())
    del content["2"]
    path.write_text(json.dumps(content))
    with pytest.raises(BopFormatError, match=r"scene_gt\.json: image 2 is in scene_camera\.json but missing"):
        BopDataset(root).image_ids(1)

    root = _copy(dataset_root, tmp_path / "d")
    path = root / "test" / "000001" / "scene_camera.json"
    content = json.loads(path.read_text())
    content["0"]["cam_K"] = [1.0, 2.0]
    path.write_text(json.dumps(content))
    with pytest.raises(BopFormatError, match=r"scene_camera\.json: image 0 cam_K has 2 numbers; expected 9"):
        BopDataset(root).camera(1, 0)

    root = _copy(dataset_root, tmp_path / "e")
    depth_path = root / "test" / "000001" / "depth" / "000000.png"
    cv2.imwrite(str(depth_path), np.zeros((H, W), dtype=np.uint8))
    with pytest.raises(BopFormatError, match=r"000000\.png: uint8 with 1 channel\(s\); expected uint16"):
        BopDataset(root).depth_m(1, 0)

    ds = BopDataset(dataset_root)
    with pytest.raises(BopFormatError, match="preset 'bop20' is unknown"):
        ds.targets("bop20")
    with pytest.raises(BopFormatError, match="no image 9"):
        ds.load_frame(1, 9)
    with pytest.raises(BopFormatError, match="model file is missing"):
        ds.model_mesh(42)


def test_invalid_and_out_of_range_depth_reads_zero(tmp_path):
    from dataclasses import replace

    frame = synthetic_frame(0)
    depth = frame.depth_m.copy()
    depth[0, 0], depth[0, 1], depth[0, 2], depth[0, 3] = np.nan, np.inf, -0.5, 7.0  # 7 m > 6.5535 m
    write_bop_dataset(tmp_path, [replace(frame, depth_m=depth)], [model_for(i) for i in (1, 2, 3)])
    read = BopDataset(tmp_path).depth_m(1, 0)
    assert (read[0, :4] == 0).all()
    np.testing.assert_allclose(read[1:], depth[1:], atol=5e-5)


def test_leftover_temp_files_are_removed_on_reopen(tmp_path):
    rgb_dir = tmp_path / "test" / "000001" / "rgb"
    rgb_dir.mkdir(parents=True)
    (rgb_dir / ".000000.png.tmp").write_bytes(b"half")  # a write killed before its rename
    BopWriter(tmp_path).close()
    assert not (rgb_dir / ".000000.png.tmp").exists()
