"""``split``: a sweep's targets from the test objects (default, records as before) or the validation objects."""

import json

import pytest

from sim_scenes.objects import ObjectLibrary
from tasks.cli import main
from tasks.errors import TasksError
from tasks.sweep import SweepConfig, run_sweep
from tasks.sweep.compare import compare_methods, protocol_lines
from tasks.sweep.plan import default_pool, plan_instances, sweep_library

USER_ESTIMATOR = "examples.my_estimator:CentroidEstimator"
TINY = {"methods": (USER_ESTIMATOR,), "deciles": (9,), "per_decile": 1, "width": 160, "height": 120, "distractors": 1,
        "workers": 1, "pick": False, "rerun": False}


def _records(out):
    return [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines()]


def test_split_parses_and_is_validated(tmp_path):
    assert SweepConfig().split == "test"
    assert SweepConfig.from_dict({"split": "val"}).split == "val"
    for bad in ("validation", "train", "", 3, None):
        with pytest.raises(TasksError, match=r"split=.*choose one of \['test', 'val'\]"):
            SweepConfig.from_dict({"split": bad})
    # a config saved before the option reads as a test sweep: resuming its folder agrees on the outcome fields
    old = {k: v for k, v in SweepConfig().to_dict().items() if k != "split"}
    assert SweepConfig.from_dict(old).outcome_fields() == SweepConfig().outcome_fields()
    assert SweepConfig(split="val").outcome_fields() != SweepConfig().outcome_fields()
    yaml_path = tmp_path / "c.yaml"
    yaml_path.write_text("split: validation\nmethods: [fpfh-icp]\n")
    assert main(["sweep", "--config", str(yaml_path), "--out", str(tmp_path / "x")]) != 0
    assert not (tmp_path / "x").exists()  # refused before the folder is claimed


def test_pools_and_libraries_follow_the_split():
    val, test = SweepConfig(split="val"), SweepConfig()
    val_library = sweep_library(val)
    assert sorted(default_pool(val)) == sorted(ObjectLibrary.default(validation=True).names(split="val"))
    assert {val_library.get(n).split for n in default_pool(val)} == {"val"}
    assert all(301 <= val_library.get(n).obj_id <= 309 for n in default_pool(val))
    # the test sweep's library and plan are the 40-object ones of earlier versions
    assert sweep_library(test).names() == ObjectLibrary.default().names()
    assert default_pool(test) == ObjectLibrary.default().names(split="test")
    with pytest.raises(TasksError, match="val-split object fits the gripper"):
        default_pool(SweepConfig(split="val", pick=True))


def test_val_sweep_targets_validation_objects_and_says_so(tmp_path):
    out = tmp_path / "val"
    assert main(["sweep", "--split", "val", "--methods", USER_ESTIMATOR, "--deciles", "9", "--per-decile", "2",
                 "--distractors", "1", "--width", "160", "--height", "120", "--workers", "1", "--no-pick", "--no-rerun",
                 "--no-progress", "--out", str(out)]) == 0
    records = _records(out)
    library = ObjectLibrary.default(validation=True)
    assert len(records) == 2
    for r in records:
        assert library.get(r["target"]).split == "val" and 301 <= r["obj_id"] <= 309
        assert "split" not in r and "split" not in r["key"]
    assert json.loads((out / "sweep_config.json").read_text())["split"] == "val"
    assert json.loads((out / "summary.json").read_text())["config"]["split"] == "val"
    lines = protocol_lines(compare_methods([out], [USER_ESTIMATOR], reference=USER_ESTIMATOR))
    assert any(line.startswith("- Split: val") and "selection input" in line for line in lines)
    assert any("validation-split pool" in line for line in lines)
    with pytest.raises(TasksError, match="different settings"):  # the folder's split is part of its outcome
        run_sweep(SweepConfig(**TINY), out, progress=False)


def test_default_sweep_records_are_unchanged(tmp_path):
    config = SweepConfig(**TINY, seed=4)
    plan = plan_instances(config, default_pool(config))
    assert plan == plan_instances(config, ObjectLibrary.default().names(split="test"))
    run_sweep(config, tmp_path, progress=False)
    (record,) = _records(tmp_path)
    assert record["key"] == f"d9-i000/x1/{USER_ESTIMATOR}" and "split" not in record
    assert record["target"] == plan[0].target and ObjectLibrary.default().get(record["target"]).split == "test"
    lines = protocol_lines(compare_methods([tmp_path], [USER_ESTIMATOR], reference=USER_ESTIMATOR))
    assert "- Split: test." in lines and any("the default unseen test-split pool" in line for line in lines)
