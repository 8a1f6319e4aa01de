"""The sweep end to end on tiny settings, through the CLI and the library."""

import json

import pytest

from tasks.cli import main
from tasks.errors import TasksError
from tasks.recording.blueprint import method_path
from tasks.recording.sweep import recorded_entity_paths
from tasks.sweep import SweepConfig, plan_instances, run_sweep

SMALL = {"width": 160, "height": 120, "distractors": 1, "objects": ("005_tomato_soup_can",), "workers": 1}
USER_ESTIMATOR = "examples.my_estimator:CentroidEstimator"


def _keys(out):
    return [json.loads(line)["key"] for line in (out / "records.jsonl").read_text().splitlines()]


def test_plan_is_deterministic_and_per_decile():
    config = SweepConfig(methods=("fpfh-icp",), deciles=(0, 9), per_decile=2, seed=3)
    a, b = plan_instances(config, ["x", "y"]), plan_instances(config, ["x", "y"])
    assert a == b
    assert [t.instance_id for t in a] == ["d0-i000", "d0-i001", "d9-i000", "d9-i001"]
    assert a[0].band == (0.0, 0.1) and a[-1].band == (0.9, 1.0)


def test_config_rejects_bad_values():
    with pytest.raises(TasksError, match="unknown method"):
        SweepConfig(methods=("nope",))
    with pytest.raises(TasksError, match="decile"):
        SweepConfig(methods=("fpfh-icp",), deciles=(10,))
    with pytest.raises(TasksError, match="unknown keys"):
        SweepConfig.from_dict({"methods": "fpfh-icp", "per_decle": 3})


def test_user_estimator_sweep_writes_everything_and_resumes(tmp_path):
    out = tmp_path / "run"
    config = SweepConfig(methods=(USER_ESTIMATOR,), deciles=(9,), per_decile=1, rerun=True, **SMALL)
    summary = run_sweep(config, out, progress=False)
    method = summary["methods"][USER_ESTIMATOR]
    assert method["n_instances"] == 1 and 0.0 <= method["uar"] <= 1.0
    for name in ("records.jsonl", "summary.json", "results.md", "recall_per_decile.png", "ar_vs_uar.png", "sweep.rrd"):
        assert (out / name).is_file(), name
    assert any(p.startswith(f"{method_path(USER_ESTIMATOR)}/estimate/") for p in recorded_entity_paths(out / "sweep.rrd"))
    first = (out / "records.jsonl").read_text()

    # resume with one more decile: the first record stays byte-identical, one record is added
    more = SweepConfig(methods=(USER_ESTIMATOR,), deciles=(8, 9), per_decile=1, **SMALL)
    run_sweep(more, out, progress=False)
    assert (out / "records.jsonl").read_text().startswith(first)
    # SMALL has 1 distractor, not the default 3: the level is part of the key
    assert sorted(_keys(out)) == [f"d8-i000/x1/{USER_ESTIMATOR}", f"d9-i000/x1/{USER_ESTIMATOR}"]
    run_sweep(more, out, progress=False)  # nothing left to do: nothing counted twice
    assert len(_keys(out)) == 2

    with pytest.raises(TasksError, match="different settings"):
        run_sweep(SweepConfig(methods=(USER_ESTIMATOR,), deciles=(9,), per_decile=1, **{**SMALL, "seed": 1}), out, progress=False)


def test_cli_sweep_with_pick_and_user_planner(tmp_path, capsys):
    out = tmp_path / "pick"
    code = main([
        "sweep", "--methods", USER_ESTIMATOR, "--deciles", "9", "--per-decile", "1", "--pick",
        "--grasp-planner", "examples.my_planner:TopDownAntipodal", "--objects", "005_tomato_soup_can",
        "--width", "160", "--height", "120", "--distractors", "1", "--workers", "1", "--no-progress", "--out", str(out),
    ])
    assert code == 0
    records = [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines()]
    assert {r["method"] for r in records} == {USER_ESTIMATOR, "oracle"}
    assert all("success" in r["pick"] for r in records)
    for r in records:  # the method's pick went through the plug-in; the oracle's is the built-in on the true pose
        planned = r["method"] != "oracle"
        assert (r["pick"].get("planner") == "examples.my_planner:TopDownAntipodal") == planned
        assert ("plan" in r["pick"]) == planned
    summary = json.loads((out / "summary.json").read_text())
    assert summary["oracle_pick"]["count"] == 1
    assert (out / "pick_per_decile.png").is_file()
    assert "oracle pick" in capsys.readouterr().out


def test_cli_reports_bad_weights_flag(tmp_path, capsys):
    code = main(["sweep", "--methods", "fpfh-icp", "--weights", "oops", "--out", str(tmp_path / "x")])
    assert code == 2
    assert "METHOD=PATH" in capsys.readouterr().err


class _Broken:
    name = "broken"

    def estimate(self, observation, model):
        raise RuntimeError("bug in a user's estimator")


def test_a_failing_estimator_is_recorded_as_a_miss_not_a_crash(tmp_path, monkeypatch):
    import sys
    import types

    module = types.ModuleType("broken_plugin")
    module.Broken = _Broken
    monkeypatch.setitem(sys.modules, "broken_plugin", module)
    summary = run_sweep(SweepConfig(methods=("broken_plugin:Broken",), deciles=(9,), per_decile=1, **SMALL), tmp_path, progress=False)
    record = json.loads((tmp_path / "records.jsonl").read_text().splitlines()[0])
    assert record["status"] == "estimator_error" and "bug in a user's estimator" in record["reason"]
    assert summary["methods"]["broken_plugin:Broken"]["ar"] == 0.0


def test_resume_rescores_records_scored_against_other_symmetries(tmp_path, caplog):
    out = tmp_path / "run"
    config = SweepConfig(methods=(USER_ESTIMATOR,), deciles=(9,), per_decile=1, **SMALL)
    run_sweep(config, out, progress=False)
    (first,) = [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines()]
    assert len(first["symmetries_digest"]) == 12

    # as if scored by an older derivation of the can's symmetries: set aside, run again, scored anew
    (out / "records.jsonl").write_text(json.dumps({**first, "symmetries_digest": "0" * 12, "correctness": -1.0}) + "\n")
    with caplog.at_level("WARNING"):
        run_sweep(config, out, progress=False)
    assert "scored against other symmetries" in caplog.text
    (again,) = [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines()]
    assert again["symmetries_digest"] == first["symmetries_digest"] and again["correctness"] == first["correctness"]
    assert again["R"] == first["R"] and again["t_mm"] == first["t_mm"]  # the same scene, the same estimate
    (kept,) = [json.loads(line) for line in (out / "records.rescored.jsonl").read_text().splitlines()]
    assert kept["correctness"] == -1.0  # nothing is deleted

    # a record from before the digest existed is kept as it is, with a warning
    legacy = {k: v for k, v in again.items() if k != "symmetries_digest"}
    (out / "records.jsonl").write_text(json.dumps(legacy) + "\n")
    caplog.clear()
    with caplog.at_level("WARNING"):
        run_sweep(config, out, progress=False)
    assert "predate the symmetry digest" in caplog.text
    assert [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines()] == [legacy]
