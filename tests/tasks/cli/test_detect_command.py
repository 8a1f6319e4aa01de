"""``waldo-bench detect`` -> ``score`` -> ``estimate --masks detector`` on a rendered one-image dataset."""

import csv
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parents[2] / "waldo"))  # the shared rendered scene
from detection_scene import table_scene  # noqa: E402

from sim_scenes.bop import write_bop_dataset  # noqa: E402
from tasks.cli import main  # noqa: E402


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    from sim_scenes.mesh_render import MeshRenderer

    roots = []
    with MeshRenderer() as renderer:
        for i, offset in enumerate((95.0, 110.0)):
            scene = table_scene(renderer, box_offset_mm=offset)
            root = tmp_path_factory.mktemp(f"bop{i}")
            write_bop_dataset(root, [scene.frame], scene.models)
            roots.append(root)
    return roots


@pytest.fixture(scope="module")
def detections(datasets, tmp_path_factory):
    out = tmp_path_factory.mktemp("det") / "detections.json"
    cache = tmp_path_factory.mktemp("cache")
    code = main(["detect", "--dataset", str(datasets[0]), "--out", str(out), "--template-cache", str(cache), "--no-progress"])
    assert code == 0
    return out, cache


def test_detect_writes_coco_detections_with_timings(detections):
    out, _ = detections
    entries = json.loads(out.read_text())
    assert {e["category_id"] for e in entries} == {1, 2}
    for e in entries:
        assert e["scene_id"] == 1 and e["image_id"] == 0 and 0 < e["score"] <= 1
        assert e["segmentation"]["size"] == [240, 320] and isinstance(e["segmentation"]["counts"], str)
        assert e["time"] > 0
    config = json.loads(Path(str(out) + ".config.json").read_text())
    assert config["method"] == "rgbd-templates" and config["timing"]["images"] == 1
    assert config["timing"]["proposals_share"] + config["timing"]["identification_share"] == pytest.approx(1.0)


def test_score_gives_ap_and_mapd_of_the_detections(datasets, detections, capsys):
    out, _ = detections
    code = main(["score", "--dataset", str(datasets[0]), "--results", str(out), "--no-progress"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "mAPD" in printed and "mARD" in printed
    scores = json.loads(Path(str(out) + ".scores.json").read_text())
    assert scores["primary"] == "segm"
    assert scores["ap"] > 0.6 and scores["ar"] > 0.6


def test_estimate_with_detector_masks_keeps_the_mask_iou(datasets, detections, tmp_path):
    out, cache = detections
    csv_out = tmp_path / "poses.csv"
    code = main([
        "estimate", "--dataset", str(datasets[0]), "--method", "fpfh-icp", "--masks", "detector", "--detections", str(out),
        "--out", str(csv_out), "--template-cache", str(cache), "--no-progress",
    ])
    assert code == 0
    rows = list(csv.DictReader(csv_out.open()))
    assert {int(r["obj_id"]) for r in rows} == {1, 2}
    masks = json.loads(Path(str(csv_out) + ".masks.json").read_text())
    assert len(masks) == 2 and all(m["detected"] and m["mask_iou"] > 0.85 for m in masks)


def test_bad_input_gets_a_clear_error(datasets, detections, tmp_path, capsys):
    out, cache = detections
    # detections written for another dataset
    code = main(["estimate", "--dataset", str(datasets[1]), "--method", "fpfh-icp", "--masks", "detector",
                 "--detections", str(out), "--out", str(tmp_path / "x.csv"), "--no-progress"])
    assert code == 2 and "was written for the dataset" in capsys.readouterr().err
    code = main(["estimate", "--dataset", str(datasets[0]), "--method", "fpfh-icp", "--detections", str(out),
                 "--out", str(tmp_path / "y.csv"), "--no-progress"])
    assert code == 2 and "only with --masks detector" in capsys.readouterr().err
    code = main(["detect", "--dataset", str(tmp_path / "nowhere"), "--out", str(tmp_path / "d.json"), "--no-progress"])
    assert code == 2 and "does not exist" in capsys.readouterr().err
    code = main(["detect", "--dataset", str(datasets[0]), "--out", str(tmp_path / "d.json"), "--method", "yolo"])
    assert code == 2 and "rgbd-templates" in capsys.readouterr().err
    code = main(["detect", "--dataset", str(datasets[0]), "--out", str(out), "--no-progress"])
    assert code == 2 and "--overwrite" in capsys.readouterr().err
