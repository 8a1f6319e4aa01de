"""``waldo-bench score`` on bad results files, bad datasets and mismatched runs (issue 33)."""

import json
import logging
import shutil
import sys
import types
import warnings
from pathlib import Path

import numpy as np
import pytest
from pose_fixtures import box_info, cylinder_info, render_frame
from scipy.spatial.transform import Rotation

from sim_scenes.bop import BopDataset, ModelEntry, write_bop_dataset
from tasks.cli import main
from tasks.scoring.detection import dataset_fingerprint
from tasks.scoring.recall import ScoredPose
from tasks.scoring.results_io import RESULTS_HEADER, write_results_csv
from waldo.types import PoseEstimate

R1 = Rotation.from_euler("xyz", [20, -30, 10], degrees=True).as_matrix()
R2 = Rotation.from_euler("xyz", [70, 0, 20], degrees=True).as_matrix()
#: per image: (obj_id, R, t) placements; the requested bands give two images to each of two deciles
PLACEMENTS = [
    [(1, R1, [-40.0, 0.0, 600.0]), (2, R2, [10.0, 5.0, 560.0])],
    [(1, np.eye(3), [0.0, 0.0, 500.0])],
    [(1, R1, [20.0, 0.0, 550.0])],
    [(2, R2, [0.0, 0.0, 520.0])],
]
BANDS = [(0.9, 1.0), (0.9, 1.0), (0.5, 0.6), (0.5, 0.6)]


@pytest.fixture(scope="module")
def bop_root(tmp_path_factory, pose_renderer, pose_models):
    root = tmp_path_factory.mktemp("bop")
    frames = [render_frame(pose_renderer, pose_models, p) for p in PLACEMENTS]
    entries = [
        ModelEntry(1, pose_models[1].mesh_mm, box_info(1, (80.0, 50.0, 30.0))),
        ModelEntry(2, pose_models[2].mesh_mm, cylinder_info(2, 25.0, 70.0)),
    ]
    write_bop_dataset(root, frames, entries, requested_visibility=BANDS)
    return root


@pytest.fixture()
def copy_root(bop_root, tmp_path):
    """A private copy of the dataset, to spoil."""
    return shutil.copytree(bop_root, tmp_path / "copy")


def _gt_rows(root, images=None):
    dataset = BopDataset(root)
    return [
        ScoredPose(1, im_id, gt.obj_id, 1.0, gt.R_cam_obj, gt.t_cam_obj_mm, 0.5)
        for im_id in dataset.image_ids(1)
        if images is None or im_id in images
        for gt in dataset.gt(1, im_id, masks=False)
    ]


def _gt_csv(root, path, images=None):
    write_results_csv(path, _gt_rows(root, images))
    return path


def _score(root, results, *extra):
    return main(["score", "--dataset", str(root), "--results", str(results), "--no-progress", *extra])


def _edit_json(path, edit):
    content = json.loads(path.read_text())
    edit(content)
    path.write_text(json.dumps(content))


class _Oracle:
    """An estimator plugin returning the ground-truth pose of its instance (read from ``root``)."""

    name = "oracle"
    root = None

    def estimate(self, observation, model):
        gts = BopDataset(self.root).gt(observation.scene_id, observation.im_id, masks=False)
        gt = next(g for g in gts if g.obj_id == observation.obj_id)
        return [PoseEstimate(R_cam_obj=gt.R_cam_obj, t_cam_obj_mm=gt.t_cam_obj_mm, score=1.0, obj_id=gt.obj_id)]


@pytest.fixture()
def oracle(monkeypatch):
    module = types.ModuleType("issue33_plugins")
    module.Oracle = _Oracle
    monkeypatch.setitem(sys.modules, "issue33_plugins", module)
    return module


def _estimate(root, out, *extra):
    _Oracle.root = root
    return main(
        ["estimate", "--dataset", str(root), "--method", "issue33_plugins:Oracle", "--out", str(out), "--no-progress", *extra]
    )


def test_a_zero_or_negative_depth_scale_is_named(copy_root, tmp_path, capsys):
    results = _gt_csv(copy_root, tmp_path / "r.csv")
    _edit_json(copy_root / "test/000001/scene_camera.json", lambda c: c["2"].update(depth_scale=-0.1))
    assert _score(copy_root, results) == 2
    err = capsys.readouterr().err
    assert "scene_camera.json: image 2 depth_scale is -0.1; expected a positive number" in err
    assert not (tmp_path / "r.csv.scores.json").exists()


def test_a_zero_cam_k_is_named_by_score_and_estimate(copy_root, tmp_path, capsys, oracle):
    results = _gt_csv(copy_root, tmp_path / "r.csv")
    _edit_json(copy_root / "test/000001/scene_camera.json", lambda c: c["1"].update(cam_K=[0.0] * 9))
    assert _score(copy_root, results) == 2
    err = capsys.readouterr().err
    assert "scene_camera.json: image 1 cam_K is [0.0," in err and "with fx, fy > 0" in err
    assert "observation points" not in err and not (tmp_path / "r.csv.scores.json").exists()
    assert _estimate(copy_root, tmp_path / "e.csv") == 2  # the shared reader refuses it for estimate too
    assert "image 1 cam_K is" in capsys.readouterr().err and not (tmp_path / "e.csv").exists()
    _edit_json(copy_root / "test/000001/scene_camera.json", lambda c: c["1"].update(cam_K=[300.0, 0, 160, 0]))
    assert _score(copy_root, results) == 2
    assert "image 1 cam_K has 4 numbers; expected 9" in capsys.readouterr().err


def test_an_object_missing_from_models_info_is_blamed_on_models_info(copy_root, tmp_path, capsys):
    results = _gt_csv(copy_root, tmp_path / "r.csv")
    _edit_json(copy_root / "models/models_info.json", lambda c: c.pop("2"))
    assert _score(copy_root, results) == 2
    err = capsys.readouterr().err
    assert "models_info.json: obj_id 2 has no entry, but" in err and "scene_gt.json (image 0)" in err
    assert "r.csv:" not in err


def test_score_uses_the_per_decile_the_estimate_recorded(bop_root, tmp_path, capsys, caplog, oracle):
    caplog.set_level(logging.INFO, logger="tasks.cli.score")
    results = tmp_path / "r.csv"
    assert _estimate(bop_root, results, "--per-decile", "1") == 0
    assert json.loads((tmp_path / "r.csv.config.json").read_text())["per_decile"] == 1
    assert _score(bop_root, results) == 0
    scores = json.loads((tmp_path / "r.csv.scores.json").read_text())
    assert scores["ar"] == pytest.approx(1.0) and scores["n_targets"] == 3  # images 0 and 2 only
    assert scores["run"]["per_decile"] == 1 and "warnings" not in scores
    assert "--per-decile 1, as recorded in" in caplog.text and "r.csv.config.json" in caplog.text
    out = tmp_path / "all.json"
    assert _score(bop_root, results, "--per-decile", "2", "--out", str(out)) == 0
    scores = json.loads(out.read_text())
    assert scores["n_targets"] == 5 and scores["ar"] < 0.7  # images 1 and 3 were never estimated
    assert any("--per-decile 2 differs from --per-decile 1 recorded in" in w for w in scores["warnings"])
    assert "--per-decile 2 differs" in caplog.text


def test_score_uses_the_preset_of_the_recorded_targets(bop_root, tmp_path, caplog):
    results = _gt_csv(bop_root, tmp_path / "r.csv")
    (tmp_path / "r.csv.config.json").write_text(json.dumps({"targets": "bop19", "split": "test", "per_decile": None}))
    assert _score(bop_root, results) == 0
    assert json.loads((tmp_path / "r.csv.bop19.scores.json").read_text())["preset"] == "bop19"
    assert not (tmp_path / "r.csv.scores.json").exists()
    assert _score(bop_root, results, "--preset", "uar") == 0
    warned = json.loads((tmp_path / "r.csv.scores.json").read_text())["warnings"]
    assert any("--preset uar differs from --preset bop19 recorded in" in w for w in warned)


def _gt_detections(root, path, settings=None, images=(0, 1, 2, 3)):
    """Ground-truth boxes as a detections JSON, with the sidecar `waldo-bench detect` writes."""
    dataset = BopDataset(root)
    dets = [
        {"scene_id": 1, "image_id": im_id, "category_id": gt.obj_id, "score": 1.0, "bbox": list(gt.bbox_visib)}
        for im_id in images
        for gt in dataset.gt(1, im_id, masks=False)
    ]
    path.write_text(json.dumps(dets))
    sidecar = {"dataset": str(root), "split": "test", "dataset_fingerprint": dataset_fingerprint(dataset),
               "targets": "all", "settings": settings or {"limit": None, "per_decile": None}}
    Path(str(path) + ".config.json").write_text(json.dumps(sidecar))
    return path


def test_detections_for_another_dataset_are_refused(bop_root, copy_root, tmp_path, capsys):
    path = _gt_detections(bop_root, tmp_path / "dets.json")
    _edit_json(copy_root / "test/000001/scene_gt.json", lambda c: c["1"][0].update(cam_t_m2c=[0.0, 30.0, 500.0]))
    assert _score(copy_root, path) == 2
    err = capsys.readouterr().err
    assert f"--results {path} was written for the dataset {str(bop_root)!r}, not {str(copy_root)!r}" in err
    assert not (tmp_path / "dets.json.scores.json").exists()
    assert _score(bop_root, path) == 0  # its own dataset


def test_detections_are_scored_on_the_images_detect_recorded(bop_root, tmp_path, capsys):
    path = _gt_detections(bop_root, tmp_path / "dets.json", {"limit": 2, "per_decile": 1}, images=(0, 2))
    assert _score(bop_root, path) == 0
    scores = json.loads((tmp_path / "dets.json.scores.json").read_text())
    assert scores["run"]["per_decile"] == 1 and sum(scores["gt_count_per_decile"]) == 3  # images 0 and 2
    assert scores["ap"] > 0.9
    assert any("--limit 2" in w and "count as misses" in w for w in scores["warnings"])
    Path(str(path) + ".config.json").write_text("{not json")
    assert _score(bop_root, path, "--overwrite") == 2
    assert "dets.json.config.json: not valid JSON" in capsys.readouterr().err


def test_a_half_written_dataset_is_named(copy_root, tmp_path, caplog):
    results = _gt_csv(copy_root, tmp_path / "r.csv")
    (copy_root / "generation_config.json").write_text(json.dumps({"format": 1, "image_count": 6}))
    assert _score(copy_root, results) == 0
    message = "2 of the 6 images planned in generation_config.json are missing"
    assert message in caplog.text and "rerunning the same `waldo-bench scenes` command" in caplog.text
    assert any(message in w for w in json.loads((tmp_path / "r.csv.scores.json").read_text())["warnings"])


def test_a_header_only_csv_warns_and_scores_every_target_as_a_miss(bop_root, tmp_path, caplog):
    results = tmp_path / "empty.csv"
    results.write_text(",".join(RESULTS_HEADER) + "\n")
    assert _score(bop_root, results) == 0
    scores = json.loads((tmp_path / "empty.csv.scores.json").read_text())
    assert scores["ar"] == 0.0 and scores["n_targets"] == 5
    assert f"0 estimates in {results}" in caplog.text and any("0 estimates in" in w for w in scores["warnings"])


def test_out_in_a_missing_folder_is_refused_before_scoring(bop_root, tmp_path, capsys):
    results = _gt_csv(bop_root, tmp_path / "r.csv")
    before = results.read_bytes()
    assert _score(bop_root, results, "--out", str(tmp_path / "missing" / "x.json")) == 2
    err = capsys.readouterr().err
    assert f"the folder {tmp_path / 'missing'} does not exist" in err and ".tmp" not in err
    assert "scores written" not in capsys.readouterr().out and results.read_bytes() == before


def test_a_results_directory_is_named(bop_root, tmp_path, capsys):
    assert _score(bop_root, tmp_path) == 2
    assert f"--results {tmp_path} is a directory; expected a results CSV" in capsys.readouterr().err


def test_a_csv_with_a_byte_order_mark_scores(bop_root, tmp_path):
    plain = _gt_csv(bop_root, tmp_path / "plain.csv")
    results = tmp_path / "bom.csv"
    results.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes())
    assert _score(bop_root, results) == 0
    assert json.loads((tmp_path / "bom.csv.scores.json").read_text())["ar"] == pytest.approx(1.0)


def test_a_binary_csv_is_refused(bop_root, tmp_path, capsys):
    results = tmp_path / "binary.csv"
    results.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)))
    assert _score(bop_root, results) == 2
    assert f"{results}: not a UTF-8 text CSV" in capsys.readouterr().err
    results.write_bytes(b"scene_id,im_id\x00,obj_id\n")
    assert _score(bop_root, results) == 2
    assert f"{results}:1: not a text CSV (a NUL byte)" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("field", "value", "expected"),
    [
        ("t", "0 0 1e308", "t has a component of magnitude 1e+308 mm, beyond 1000000 mm"),
        ("R", "1e308 0 0 0 1 0 0 0 1", "R is not a rotation: an entry has magnitude 1e+308"),
    ],
)
def test_an_absurd_pose_value_names_line_and_field(bop_root, tmp_path, capsys, field, value, expected):
    good = _gt_csv(bop_root, tmp_path / "good.csv").read_text().splitlines()
    fields = good[2].split(",")
    fields[RESULTS_HEADER.index(field)] = value
    results = tmp_path / "absurd.csv"
    results.write_text("\n".join([*good[:2], ",".join(fields), *good[3:]]) + "\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no numpy overflow on the way to the message
        assert _score(bop_root, results) == 2
    assert f"{results}:3: {expected}" in capsys.readouterr().err


def test_more_estimates_than_instances_name_the_top_n_rule_not_units(bop_root, tmp_path, caplog):
    right = _gt_rows(bop_root)
    wrong = right[2]  # image 1's box, 100 mm off, with a higher score than the right one
    far = [  # lower-scored hypotheses 10x too far: ignored by the top-N rule, so no unit warning
        ScoredPose(r.scene_id, r.im_id, r.obj_id, 0.1, r.R_cam_obj, r.t_cam_obj_mm * 10, 0.5) for r in right for _ in range(2)
    ]
    rows = [*[ScoredPose(r.scene_id, r.im_id, r.obj_id, 0.5, r.R_cam_obj, r.t_cam_obj_mm, 0.5) for r in right], *far]
    rows.append(ScoredPose(1, wrong.im_id, wrong.obj_id, 0.9, wrong.R_cam_obj, wrong.t_cam_obj_mm + [100.0, 0, 0], 0.5))
    results = tmp_path / "crowded.csv"
    write_results_csv(results, rows)
    assert _score(bop_root, results) == 0
    scores = json.loads((tmp_path / "crowded.csv.scores.json").read_text())
    assert scores["ar"] == pytest.approx(0.8)  # the wrong row replaced the right one on 1 of 5 targets
    (warning,) = scores["warnings"]
    assert warning.startswith("5 (scene, image, object) group(s) have more estimates than target instances")
    assert "scene 1 image 0 obj_id 1: 3 estimates for 1 instance(s)" in warning and "top-N rule" in warning
    assert "11 lower-scored estimate(s) were ignored" in warning
    assert "ground truth's distance" not in caplog.text
