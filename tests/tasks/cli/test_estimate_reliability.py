"""``waldo-bench estimate`` and ``score`` on bad estimates, bad paths and bad datasets (issue 13)."""

import csv
import json
import sys
import types

import numpy as np
import pytest

from examples.my_estimator import CentroidEstimator
from sim_scenes.bop import BopDataset
from sim_scenes.errors import BopFormatError
from tasks.cli import main
from tests.tasks.bop_box import R_GT, T_GT, write_box_dataset
from waldo.types import PoseEstimate


def _write(root, depth_scale_mm=0.1, images=2):
    return write_box_dataset(root, images=images, depth_scale_mm=depth_scale_mm)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return _write(tmp_path_factory.mktemp("bop"))


class _Plugin:
    """Ground-truth pose, spoilt as the class says; ``fail_first`` raises on the first instance."""

    name = "plugin"
    scale = 1.0
    nan = False
    fail_first = False

    def __init__(self):
        self.calls = 0

    def estimate(self, observation, model):
        self.calls += 1
        if self.fail_first and self.calls == 1:
            raise RuntimeError("bug on one instance")
        t = T_GT * self.scale
        if self.nan:
            t = np.array([np.nan, 0.0, 400.0])
        return [PoseEstimate(R_cam_obj=R_GT.copy(), t_cam_obj_mm=t, score=1.0, obj_id=observation.obj_id)]


@pytest.fixture()
def plugins(monkeypatch):
    module = types.ModuleType("issue13_plugins")
    module.Good = type("Good", (_Plugin,), {})
    module.Nan = type("Nan", (_Plugin,), {"nan": True})
    module.Flaky = type("Flaky", (_Plugin,), {"fail_first": True})
    module.Metres = type("Metres", (_Plugin,), {"scale": 0.001})
    module.Centroid = CentroidEstimator
    module.Bare = type("Bare", (_Plugin,), {"estimate": lambda self, obs, model: _Plugin.estimate(self, obs, model)[0]})
    module.Dicts = type("Dicts", (_Plugin,), {
        "name": "", "__module__": "issue13_plugins",  # named by its spec, as a user's plug-in without a name
        "estimate": lambda self, obs, model: [{"R_cam_obj": R_GT, "t_cam_obj_mm": T_GT, "score": 1.0}],
    })
    monkeypatch.setitem(sys.modules, "issue13_plugins", module)
    return module


def _estimate(dataset, out, method, *extra):
    return main(["estimate", "--dataset", str(dataset), "--method", method, "--out", str(out), "--no-progress", *extra])


def test_an_estimator_raising_on_one_instance_costs_that_instance(dataset, tmp_path, plugins):
    out = tmp_path / "r.csv"
    assert _estimate(dataset, out, "issue13_plugins:Flaky") == 0
    assert len(list(csv.DictReader(out.open()))) == 1  # the second image still estimated
    resolved = json.loads((tmp_path / "r.csv.config.json").read_text())
    assert resolved["no_estimate"] == {"estimator_error: RuntimeError: bug on one instance": 1}


def test_a_nan_pose_is_a_miss_with_its_reason_and_the_csv_scores(dataset, tmp_path, plugins, capsys):
    out = tmp_path / "r.csv"
    assert _estimate(dataset, out, "issue13_plugins:Nan") == 0
    assert list(csv.DictReader(out.open())) == []  # no nan rows
    reasons = json.loads((tmp_path / "r.csv.config.json").read_text())["no_estimate"]
    assert list(reasons) == ["invalid_estimate: the pose contains NaN or inf"] and sum(reasons.values()) == 2
    assert main(["score", "--dataset", str(dataset), "--results", str(out), "--no-progress"]) == 0


def test_a_bare_estimate_instead_of_a_list_is_a_miss(dataset, tmp_path, plugins):
    out = tmp_path / "r.csv"
    assert _estimate(dataset, out, "issue13_plugins:Bare") == 0
    reasons = json.loads((tmp_path / "r.csv.config.json").read_text())["no_estimate"]
    assert [r.split(":")[0] for r in reasons] == ["invalid_estimate"] and "PoseEstimate" in next(iter(reasons))


def test_a_plugin_returning_dicts_is_a_miss_naming_the_plugin_and_the_type(dataset, tmp_path, plugins):
    out = tmp_path / "r.csv"
    assert _estimate(dataset, out, "issue13_plugins:Dicts") == 0
    assert list(csv.DictReader(out.open())) == []
    reasons = json.loads((tmp_path / "r.csv.config.json").read_text())["no_estimate"]
    assert reasons == {
        "invalid_estimate: estimator 'issue13_plugins:Dicts' (issue13_plugins.Dicts) returned dict, not PoseEstimate "
        "(item 0 of its list): estimate() must return a list of waldo.types.PoseEstimate (best first) or a "
        "waldo.types.NoEstimate": 2
    }


def test_a_plugin_in_metres_is_named(dataset, tmp_path, plugins, caplog):
    out = tmp_path / "r.csv"
    assert _estimate(dataset, out, "issue13_plugins:Metres") == 0
    warnings = json.loads((tmp_path / "r.csv.config.json").read_text())["scale_warnings"]
    assert warnings["count"] == 2 and "metres" in warnings["first"]
    assert "looks like metres" in caplog.text


def test_output_path_is_checked_before_any_work(dataset, tmp_path, plugins, capsys):
    folder = tmp_path / "folder"
    folder.mkdir()
    assert _estimate(dataset, folder, "issue13_plugins:Good") == 2
    assert "is a directory" in capsys.readouterr().err
    assert list(tmp_path.rglob("*.tmp")) == [] and list(folder.iterdir()) == []
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert _estimate(dataset, blocker / "r.csv", "issue13_plugins:Good") == 2
    assert "is a file, not a folder" in capsys.readouterr().err


def test_an_existing_csv_needs_overwrite(dataset, tmp_path, plugins, capsys):
    out = tmp_path / "r.csv"
    out.write_text("precious\n")
    assert _estimate(dataset, out, "issue13_plugins:Good") == 2
    assert "--overwrite" in capsys.readouterr().err and out.read_text() == "precious\n"
    assert _estimate(dataset, out, "issue13_plugins:Good", "--overwrite") == 0
    assert len(list(csv.DictReader(out.open()))) == 2


def test_limit_zero_and_a_lone_noise_level_are_refused(dataset, tmp_path, plugins, capsys):
    assert _estimate(dataset, tmp_path / "r.csv", "issue13_plugins:Good", "--limit", "0") == 2
    err = capsys.readouterr().err
    assert "--limit 0" in err and "generate scenes" not in err
    assert _estimate(dataset, tmp_path / "r.csv", "issue13_plugins:Good", "--noise-level", "0.3") == 2
    assert "--masks noisy" in capsys.readouterr().err


def test_rescoring_with_another_preset_keeps_the_first_scores(dataset, tmp_path, plugins, capsys):
    out = tmp_path / "r.csv"
    assert _estimate(dataset, out, "issue13_plugins:Good") == 0
    assert main(["score", "--dataset", str(dataset), "--results", str(out), "--no-progress"]) == 0
    assert main(["score", "--dataset", str(dataset), "--results", str(out), "--preset", "bop19", "--no-progress"]) == 0
    uar = json.loads((tmp_path / "r.csv.scores.json").read_text())
    bop19 = json.loads((tmp_path / "r.csv.bop19.scores.json").read_text())
    assert uar["preset"] == "uar" and bop19["preset"] == "bop19"
    capsys.readouterr()
    assert main(["score", "--dataset", str(dataset), "--results", str(out), "--no-progress"]) == 2  # same name again
    assert "--overwrite" in capsys.readouterr().err
    assert main(["score", "--dataset", str(dataset), "--results", str(out), "--overwrite", "--no-progress"]) == 0


def test_score_names_a_csv_in_centimetres(dataset, tmp_path, capsys, caplog):
    out = tmp_path / "cm.csv"
    t_cm = " ".join(f"{v / 10:g}" for v in T_GT)
    R = " ".join(f"{v:g}" for v in R_GT.ravel())
    out.write_text("scene_id,im_id,obj_id,score,R,t,time\n" + "".join(f"1,{i},1,1,{R},{t_cm},0.1\n" for i in range(2)))
    assert main(["score", "--dataset", str(dataset), "--results", str(out), "--no-progress"]) == 0
    scores = json.loads((tmp_path / "cm.csv.scores.json").read_text())
    assert "centimetres" in " ".join(scores["warnings"])
    assert "centimetres" in caplog.text


def test_a_dataset_with_a_depth_scale_10x_off_is_named(tmp_path, plugins, capsys):
    root = _write(tmp_path / "bad", images=1)
    camera = root / "test" / "000001" / "scene_camera.json"
    entries = json.loads(camera.read_text())
    for entry in entries.values():
        entry["depth_scale"] = 1.0  # the PNG holds 0.1 mm ticks
    camera.write_text(json.dumps(entries))
    with pytest.raises(BopFormatError, match="depth_scale should probably be 0.1"):
        BopDataset(root).check_depth_scale(1, 0)
    assert _estimate(root, tmp_path / "r.csv", "issue13_plugins:Centroid") == 2
    assert "depth_scale" in capsys.readouterr().err
    assert not (tmp_path / "r.csv").exists()


def test_a_negative_depth_scale_is_named_with_its_file_and_image(tmp_path, plugins, capsys):
    root = _write(tmp_path / "bad", images=1)
    camera = root / "test" / "000001" / "scene_camera.json"
    entries = json.loads(camera.read_text())
    entries["0"]["depth_scale"] = -0.1  # read as "no valid depth inside the mask" before
    camera.write_text(json.dumps(entries))
    assert _estimate(root, tmp_path / "r.csv", "issue13_plugins:Centroid") == 2
    err = capsys.readouterr().err
    assert f"{camera}: image 0 depth_scale is -0.1; expected a positive number" in err and "Traceback" not in err
    assert not (tmp_path / "r.csv").exists()


def test_an_object_missing_from_models_info_is_named_before_any_work(tmp_path, plugins, capsys):
    root = _write(tmp_path / "bad", images=1)
    info = root / "models" / "models_info.json"
    info.write_text(json.dumps({"7": json.loads(info.read_text())["1"]}))  # obj 1 renamed away
    assert _estimate(root, tmp_path / "r.csv", "issue13_plugins:Good", "--template-cache", str(tmp_path / "cache")) == 2
    err = capsys.readouterr().err
    assert f"{info}: obj_id 1 has no entry" in err and "Traceback" not in err and "KeyError" not in err
    assert not (tmp_path / "r.csv").exists() and not (tmp_path / "cache").exists()  # no template rendered
