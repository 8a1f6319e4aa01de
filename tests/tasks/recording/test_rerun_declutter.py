"""``waldo-bench declutter --rerun``: one recording per run, one ``grasp`` step per step of the episodes."""

import json

import pytest
import rerun as rr

from tasks.grasping.declutter import DeclutterConfig, run_declutter
from tasks.recording.blueprint import CLOUD, GRASP, GRASP_PATH, LABEL, METRICS, OBJECTS, PLANNER, RGB, TABLE
from tasks.recording.sweep import read_recording
from tests.tasks.envs.env_library import make_library

SMALL = {"width": 96, "height": 72, "objects": ("block", "tin", "brick"), "objects_per_scene": 2, "planner": "oracle"}


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    return make_library(tmp_path_factory.mktemp("rerun_declutter_meshes"))


def _records(out):
    return [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines()]


def _untimed(value):
    """A record without its wall-clock seconds (``reset_s``, ``step_s``, ``plan_s``)."""
    if isinstance(value, dict):
        return {k: _untimed(v) for k, v in value.items() if not k.endswith("_s")}
    return [_untimed(v) for v in value] if isinstance(value, list) else value


def _outcomes(out):
    return [_untimed(r) for r in _records(out)]


def test_a_recorded_run_has_one_step_per_grasp_and_the_same_records(tmp_path, library):
    rr.set_strict_mode(True)  # a malformed archetype raises instead of being dropped with a warning
    out = tmp_path / "rec"
    run_declutter(DeclutterConfig(episodes=1, rerun=True, **SMALL), out, progress=False, library=library)
    (record,) = _records(out)
    assert record["end"] == "clear" and record["attempts"] == 2
    assert not (out / "declutter.rrd.partial").exists()
    contents = read_recording(out / "declutter.rrd")
    assert sorted(set(contents.times[RGB]["grasp"])) == [0, 1]  # one step per grasp
    assert set(contents.times[RGB]["episode"]) == {0}
    for entity in (CLOUD, TABLE, LABEL, f"{PLANNER}/{GRASP}", f"{PLANNER}/{GRASP_PATH}", f"{METRICS}/grasp_success"):
        assert sorted(set(contents.times[entity]["grasp"])) == [0, 1], entity
    for name in record["placed"]:
        assert "Mesh3D" in contents.archetypes[f"{OBJECTS}/{name}"] and f"{OBJECTS}/{name}" in contents.static
        assert contents.times[f"{METRICS}/visibility/{name}"]["grasp"]
    # the object grasped first is gone at the second step: its curve is cleared there
    first = record["steps"][0]["grasped"]
    assert "Clear" in contents.archetypes[f"{METRICS}/visibility/{first}"]
    assert {"3D", "2D", "TextDocument", "TimeSeries"} <= {view[0] for view in contents.views}

    plain = tmp_path / "plain"
    run_declutter(DeclutterConfig(episodes=1, **SMALL), plain, progress=False, library=library)
    assert not (plain / "declutter.rrd").exists()
    assert _outcomes(plain) == _outcomes(out)  # recording changes no record

    # a resumed run records the new episode, numbered on after the first one's steps
    run_declutter(DeclutterConfig(episodes=2, rerun=True, **SMALL), out, progress=False, library=library)
    second = _records(out)[1]
    contents = read_recording(out / "declutter.rrd")
    assert sorted(set(contents.times[RGB]["grasp"])) == [2 + k for k in range(len(second["steps"]))]
    assert set(contents.times[RGB]["episode"]) == {1}
    assert len(list(out.glob("declutter.*.rrd"))) == 1  # the first run's recording, kept beside it

