"""COCO AP / AR and mAPD / mARD on tiny in-memory scenes of rectangular masks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sim_scenes.types import InstanceGT
from tasks.errors import ResultsFormatError
from tasks.scoring.detection import (
    Detection,
    encode_mask_rle,
    read_detections,
    score_detections_from_gt,
    write_detections,
)

H, W = 48, 64


def _rect_mask(x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    mask = np.zeros((H, W), dtype=bool)
    mask[y0:y1, x0:x1] = True
    return mask


def _gt(obj_id: int, rect: tuple[int, int, int, int], visib: float) -> InstanceGT:
    x0, y0, x1, y1 = rect
    mask = _rect_mask(*rect)
    box = (x0, y0, x1 - x0, y1 - y0)
    n = int(mask.sum())
    return InstanceGT(
        obj_id=obj_id,
        R_cam_obj=np.eye(3),
        t_cam_obj_mm=np.array([0.0, 0.0, 500.0]),
        mask_full=mask,
        mask_visib=mask,
        px_count_all=max(1, round(n / max(visib, 1e-3))),
        px_count_valid=n,
        px_count_visib=n,
        visib_fract=visib,
        bbox_obj=box,
        bbox_visib=box,
    )


def _perfect(key: tuple[int, int], gt: InstanceGT, score: float) -> Detection:
    return Detection(key[0], key[1], gt.obj_id, score, tuple(float(v) for v in gt.bbox_visib), encode_mask_rle(gt.mask_visib))


@pytest.fixture()
def scene() -> dict[tuple[int, int], list[InstanceGT]]:
    """Three images, objects in deciles 0, 5 and 9, two object ids."""
    return {
        (1, 0): [_gt(1, (2, 2, 20, 20), 0.05), _gt(2, (30, 5, 60, 40), 0.95)],
        (1, 1): [_gt(1, (10, 10, 40, 30), 0.55), _gt(2, (42, 20, 60, 46), 1.0)],
        (2, 0): [_gt(2, (5, 25, 25, 45), 0.08)],
    }


def _all_perfect(scene: dict, scores: dict | None = None) -> list[Detection]:
    dets = []
    for key, gts in scene.items():
        for i, gt in enumerate(gts):
            dets.append(_perfect(key, gt, (scores or {}).get((key, i), 0.9)))
    return dets


def test_perfect_detections_score_one_in_every_nonempty_decile(scene):
    res = score_detections_from_gt(scene, _all_perfect(scene), progress=False)
    assert res["primary"] == "segm"
    assert res["gt_count_per_decile"] == [2, 0, 0, 0, 0, 1, 0, 0, 0, 2]
    for iou_type in ("bbox", "segm"):
        block = res[iou_type]
        assert block["ap"] == pytest.approx(1.0) and block["ar"] == pytest.approx(1.0)
        assert block["mapd"] == pytest.approx(1.0) and block["mard"] == pytest.approx(1.0)
        for d in range(10):
            if d in (0, 5, 9):
                assert block["apd"][d] == pytest.approx(1.0)
                assert block["ard"][d] == pytest.approx(1.0)
            else:
                assert block["apd"][d] is None and block["ard"][d] is None
    assert res["ap"] == res["segm"]["ap"] and res["apd"] == res["segm"]["apd"]


def test_detections_of_out_of_decile_objects_are_not_false_positives(scene):
    # Detections of the well visible objects score higher than the decile-0 ones: had the
    # out-of-decile ground truths been dropped instead of ignored, those detections would be
    # false positives within decile 0 and its AP would fall below 1.
    scores = {((1, 0), 0): 0.1, ((2, 0), 0): 0.2}
    res = score_detections_from_gt(scene, _all_perfect(scene, scores), progress=False)
    assert res["segm"]["apd"][0] == pytest.approx(1.0)
    assert res["bbox"]["apd"][0] == pytest.approx(1.0)


def test_missed_low_visibility_object_lowers_only_its_decile(scene):
    dets = [d for d in _all_perfect(scene) if not (d.scene_id == 2 and d.im_id == 0)]
    res = score_detections_from_gt(scene, dets, progress=False)
    for iou_type in ("bbox", "segm"):
        block = res[iou_type]
        # Decile 0 holds obj 1 (found) and obj 2 (missed): per-object mean of recalls 1 and 0.
        assert block["ard"][0] == pytest.approx(0.5)
        assert block["apd"][0] == pytest.approx(0.5)
        assert block["ard"][5] == pytest.approx(1.0) and block["ard"][9] == pytest.approx(1.0)
        assert block["apd"][5] == pytest.approx(1.0) and block["apd"][9] == pytest.approx(1.0)
        assert block["mard"] == pytest.approx((0.5 + 1 + 1) / 3)
        assert block["ar"] < 1.0


def test_min_visib_fract_drops_low_visibility_ground_truth_from_overall_only(scene):
    dets = [d for d in _all_perfect(scene) if not (d.scene_id == 2 and d.im_id == 0)]
    res = score_detections_from_gt(scene, dets, min_visib_fract=0.1, progress=False)
    assert res["ar"] == pytest.approx(1.0) and res["ap"] == pytest.approx(1.0)
    assert res["ard"][0] == pytest.approx(0.5)  # the deciles keep their own range


def test_badly_localised_detection_is_a_false_positive_in_its_objects_decile_only(scene):
    dets = _all_perfect(scene, {((1, 0), 1): 0.5})
    # A high-scoring box on image (1, 0)'s decile-9 object (obj 2) with IoU ~0.3: unmatched at
    # every threshold, best overlap is that object.
    dets.append(Detection(1, 0, 2, 0.99, (30.0, 5.0, 10.0, 35.0), encode_mask_rle(_rect_mask(30, 5, 40, 40))))
    res = score_detections_from_gt(scene, dets, progress=False)
    for iou_type in ("bbox", "segm"):
        block = res[iou_type]
        assert block["apd"][9] < 1.0
        assert block["apd"][0] == pytest.approx(1.0)
        assert block["apd"][5] == pytest.approx(1.0)
        assert block["ard"][9] == pytest.approx(1.0)


def test_duplicate_detection_is_charged_to_the_duplicated_objects_decile(scene):
    dets = _all_perfect(scene, {((1, 0), 0): 0.5, ((1, 1), 0): 0.3})
    dets.append(_perfect((1, 0), scene[(1, 0)][0], 0.99))  # duplicate of the decile-0 obj 1
    res = score_detections_from_gt(scene, dets, progress=False)
    assert res["segm"]["apd"][0] < 1.0
    # obj 1 also lives in decile 5 (detected with a lower score): the duplicate is not charged there.
    assert res["segm"]["apd"][5] == pytest.approx(1.0)


def test_background_hallucination_is_a_false_positive_in_every_decile(scene):
    dets = _all_perfect(scene, {((1, 0), 0): 0.5, ((2, 0), 0): 0.5})
    # obj 1 and obj 2 hallucinated where nothing overlaps, with top scores.
    dets.append(Detection(1, 1, 1, 0.99, (0.0, 40.0, 6.0, 6.0), encode_mask_rle(_rect_mask(0, 40, 6, 46))))
    dets.append(Detection(2, 0, 2, 0.99, (50.0, 0.0, 8.0, 8.0), encode_mask_rle(_rect_mask(50, 0, 58, 8))))
    res = score_detections_from_gt(scene, dets, progress=False)
    for d in (0, 5, 9):
        assert res["segm"]["apd"][d] < 1.0
        assert res["segm"]["ard"][d] == pytest.approx(1.0)


def test_box_only_detections_score_bbox_only(scene):
    dets = [Detection(d.scene_id, d.im_id, d.obj_id, d.score, d.bbox_xywh) for d in _all_perfect(scene)]
    res = score_detections_from_gt(scene, dets, progress=False)
    assert res["segm"] is None
    assert res["primary"] == "bbox"
    assert res["ap"] == pytest.approx(1.0) and res["mapd"] == pytest.approx(1.0)


def test_invisible_ground_truth_is_left_out(scene):
    hidden = InstanceGT(
        obj_id=1, R_cam_obj=np.eye(3), t_cam_obj_mm=np.zeros(3), mask_full=_rect_mask(0, 0, 5, 5),
        mask_visib=np.zeros((H, W), bool), px_count_all=25, px_count_valid=0, px_count_visib=0,
        visib_fract=0.0, bbox_obj=(0, 0, 5, 5), bbox_visib=(-1, -1, -1, -1),
    )
    scene[(2, 0)].append(hidden)
    res = score_detections_from_gt(scene, _all_perfect({k: [g for g in v if g.px_count_visib] for k, v in scene.items()}),
                                   progress=False)
    assert res["num_gt"] == 5
    assert res["ard"][0] == pytest.approx(1.0)


def test_json_round_trip_scores_the_same(scene, tmp_path):
    dets = _all_perfect(scene)[:-1]
    path = tmp_path / "dets.json"
    write_detections(path, dets)
    assert read_detections(path) == dets
    from_file = score_detections_from_gt(scene, path, progress=False)
    from_dicts = score_detections_from_gt(scene, json.loads(path.read_text()), progress=False)
    in_memory = score_detections_from_gt(scene, dets, progress=False)
    assert from_file["segm"] == in_memory["segm"] == from_dicts["segm"]
    assert from_file["bbox"] == in_memory["bbox"]


def _write(tmp_path, payload) -> str:
    path = tmp_path / "bad.json"
    path.write_text(payload if isinstance(payload, str) else json.dumps(payload))
    return str(path)


GOOD = {"scene_id": 1, "image_id": 0, "category_id": 1, "score": 0.5, "bbox": [2, 2, 18, 18], "time": 0.1}


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        ("{not json", "not valid JSON"),
        ({"scene_id": 1}, "JSON list"),
        ([GOOD, {k: v for k, v in GOOD.items() if k != "score"}], r"entry 1 .*missing key\(s\) \['score'\]"),
        ([{**GOOD, "score": "high"}], "'score' must be a finite number"),
        ([{**GOOD, "bbox": [1, 2, 3]}], r"'bbox' must be \[x, y, w, h\]"),
        ([{**GOOD, "bbox": [1, 2, -3, 4]}], "width and height must be >= 0"),
        ([{**GOOD, "image_id": 1.5}], "'image_id' must be an integer"),
        ([{**GOOD, "segmentation": [[0, 0, 1, 1, 2, 2]]}], "polygons are not accepted"),
        ([{**GOOD, "segmentation": {"size": [H, W], "counts": [5, 3]}}], "not a valid RLE"),
        ([{**GOOD, "segmentation": {"size": [H], "counts": "abc"}}], "RLE 'size'"),
    ],
)
def test_malformed_detection_files_name_file_and_entry(tmp_path, payload, match):
    path = _write(tmp_path, payload)
    with pytest.raises(ResultsFormatError, match=match) as info:
        read_detections(path)
    assert path in str(info.value)


def test_detections_that_do_not_fit_the_dataset_are_rejected(scene, tmp_path):
    good_rle = encode_mask_rle(_rect_mask(2, 2, 20, 20))
    cases = [
        ([{**GOOD, "scene_id": 7}], "not an image of the dataset"),
        ([{**GOOD, "category_id": 9}], r"category_id=9, not an object id"),
        ([{**GOOD, "segmentation": {"size": [10, 10], "counts": encode_mask_rle(np.ones((10, 10)))["counts"]}}],
         "differs from the image size"),
        ([{**GOOD, "segmentation": good_rle}, GOOD], "entry 1 has no 'segmentation'"),
    ]
    for payload, match in cases:
        path = _write(tmp_path, payload)
        with pytest.raises(ResultsFormatError, match=match):
            score_detections_from_gt(scene, path, progress=False)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_detections(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="iou_types"):
        score_detections_from_gt(scene, [], iou_types=("keypoints",), progress=False)


def test_no_detections_scores_zero(scene):
    res = score_detections_from_gt(scene, [], progress=False)
    assert res["bbox"]["ap"] == 0.0 and res["bbox"]["ar"] == 0.0
    assert res["bbox"]["apd"][0] == 0.0 and res["bbox"]["apd"][1] is None
    assert res["segm"] is None


def test_scores_a_bop_dataset_on_disk(scene, tmp_path):
    import trimesh

    from sim_scenes.bop import BopDataset, ModelEntry, write_bop_dataset
    from sim_scenes.types import Frame, ModelInfo
    from tasks.scoring.detection import score_detections

    frames = [
        Frame(
            rgb=np.zeros((H, W, 3), np.uint8), depth_m=np.full((H, W), 0.5, np.float32),
            segmentation=np.full((H, W), -1, np.int32), K=np.array([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]]),
            T_world_cam=np.eye(4), instances=tuple(scene[key]),
        )
        for key in sorted(scene)
        if key[0] == 1
    ]
    models = [
        ModelEntry(i, trimesh.creation.box((10.0, 10.0, 10.0)),
                   ModelInfo(i, float(np.sqrt(300.0)), np.full(3, -5.0), np.full(3, 10.0)))
        for i in (1, 2)
    ]
    write_bop_dataset(tmp_path / "bop", frames, models)
    dataset = BopDataset(tmp_path / "bop")
    dets = []
    for im_id in dataset.image_ids(1):
        for gt in dataset.gt(1, im_id):
            rle = encode_mask_rle(gt.mask_visib)
            dets.append(Detection(1, im_id, gt.obj_id, 0.9, tuple(float(v) for v in gt.bbox_visib), rle))
    res = score_detections(dataset, dets[1:], progress=False)  # the decile-0 obj 1 of image 0 is missed
    assert res["gt_count_per_decile"] == [1, 0, 0, 0, 0, 1, 0, 0, 0, 2]
    assert res["ard"][0] == pytest.approx(0.0) and res["ard"][5] == pytest.approx(1.0)
    assert res["ard"][9] == pytest.approx(1.0) and res["mard"] == pytest.approx(2 / 3)
    with pytest.raises(ResultsFormatError, match="not an image of the dataset"):
        score_detections(dataset, [Detection(1, 5, 1, 0.5, (0.0, 0.0, 4.0, 4.0))], progress=False)
