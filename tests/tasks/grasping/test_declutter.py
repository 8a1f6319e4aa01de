"""``waldo-bench declutter`` / ``tasks.grasping.declutter``: records, resume, metrics, planners that fail."""

import json
import sys
import types

import numpy as np
import pytest

from tasks.errors import TasksError
from tasks.grasping.declutter import DeclutterConfig, run_declutter, summarize_declutter
from tests.tasks.envs.env_library import make_library

SMALL = {"width": 96, "height": 72, "objects": ("block", "tin", "brick"), "objects_per_scene": 2}


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    return make_library(tmp_path_factory.mktemp("declutter_meshes"))


def _records(out):
    return [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines()]


def test_oracle_run_writes_records_metrics_and_table_and_resumes(tmp_path, library):
    out = tmp_path / "run"
    summary = run_declutter(DeclutterConfig(planner="oracle", episodes=1, **SMALL), out, progress=False, library=library)
    (first,) = _records(out)
    assert first["key"] == "e0000" and first["n_objects"] == 2 and first["end"] == "clear"
    assert first["removed"] == 2 and first["attempts"] == 2
    for step in first["steps"]:
        assert step["success"] and step["grasped"] == step["aimed"]
        assert set(step["visib_fract"]) >= {step["grasped"]}  # every remaining object's visibility, before the grasp
        assert step["step_s"] > 0 and step["plan"]["status"] == "ok"
    assert summary["grasp_success_rate"] == 1.0 and summary["declutter_rate"] == 1.0
    assert summary["success_per_decile"][9]["count"] >= 1
    assert json.loads((out / "declutter.json").read_text())["episodes"] == 1
    table = (out / "declutter.md").read_text()
    assert "only the protocol is comparable" in table and "GIGA (published" in table
    text = (out / "records.jsonl").read_text()

    # rerunning with more episodes continues: the first record is kept byte for byte
    more = DeclutterConfig(planner="oracle", episodes=2, **SMALL)
    summary = run_declutter(more, out, progress=False, library=library)
    assert (out / "records.jsonl").read_text().startswith(text) and len(_records(out)) == 2
    assert summary["episodes"] == 2
    run_declutter(more, out, progress=False, library=library)  # nothing left: nothing counted twice
    assert len(_records(out)) == 2
    with pytest.raises(TasksError, match="different settings"):
        run_declutter(DeclutterConfig(planner="oracle", episodes=2, **{**SMALL, "seed": 1}), out, progress=False,
                      library=library)


def test_a_seeded_episode_is_reproduced(tmp_path, library):
    config = DeclutterConfig(planner="antipodal", episodes=1, seed=3, **SMALL)
    run_declutter(config, tmp_path / "a", progress=False, library=library)
    run_declutter(config, tmp_path / "b", progress=False, library=library)

    def outcome(out):
        (r,) = _records(out)
        return r["placed"], r["end"], [(s.get("success"), s.get("grasped"), s["visib_fract"], s.get("grasp"))
                                       for s in r["steps"]]

    assert outcome(tmp_path / "a") == outcome(tmp_path / "b")


def test_a_planner_returning_garbage_ends_the_episode_with_its_reason(tmp_path, library, monkeypatch):
    module = types.ModuleType("garbage_planner")
    module.in_metres = lambda request: [types.SimpleNamespace(
        R_cam_grasp=np.eye(3), t_cam_grasp_mm=np.array([0.0, 0.0, 0.6]), opening_mm=0.06)]
    monkeypatch.setitem(sys.modules, "garbage_planner", module)
    run_declutter(DeclutterConfig(planner="garbage_planner:in_metres", episodes=1, **SMALL), tmp_path, progress=False,
                  library=library)
    (record,) = _records(tmp_path)
    assert record["end"] == "no_grasp" and record["attempts"] == 0
    assert record["steps"][0]["plan"]["status"] == "invalid_grasp"
    assert "looks like metres" in record["steps"][0]["plan"]["reason"]


def test_metrics_pool_over_episodes_with_bootstrap_intervals():
    def record(i, removed, attempts, n=5):
        steps = [{"success": k < removed, "aimed_visib_fract": 0.35, "step_s": 0.5, "plan": {"plan_s": 0.1}}
                 for k in range(attempts)]
        return {"episode": i, "removed": removed, "attempts": attempts, "n_objects": n, "steps": steps,
                "end": "two_failures", "left_scene": []}

    recs = [record(0, 5, 6), record(1, 1, 3), record(2, 3, 5)]
    summary = summarize_declutter(recs, DeclutterConfig(layout="pile"))
    assert summary["grasp_success_rate"] == pytest.approx(9 / 14)
    assert summary["declutter_rate"] == pytest.approx(9 / 15)
    lo, hi = summary["declutter_ci95"]
    assert lo < 9 / 15 < hi and 0.0 <= lo and hi <= 1.0
    assert summary["success_per_decile"][3] == {"count": 14, "success_rate": pytest.approx(9 / 14)}
    assert summary["published"]["GIGA"] == (69.8, 51.1)


def test_bad_settings_are_refused():
    with pytest.raises(TasksError, match="layout"):
        DeclutterConfig(layout="heap")
    with pytest.raises(TasksError, match="episodes"):
        DeclutterConfig(episodes=0)


def test_cli_names_a_bad_planner(tmp_path, capsys):
    from tasks.cli import main

    assert main(["declutter", "--planner", "no_such_module:Planner", "--out", str(tmp_path)]) == 2
    assert "cannot import module 'no_such_module'" in capsys.readouterr().err
