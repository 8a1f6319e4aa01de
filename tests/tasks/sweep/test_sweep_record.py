"""``tasks.sweep.records.SweepRecord``: one line of a sweep's ``records.jsonl``, typed and versioned."""

import dataclasses
import json

import pytest

from tasks.errors import TasksError
from tasks.sweep.records import (
    SWEEP_RECORD_SCHEMA,
    RecordStore,
    SweepRecord,
    SweepRecordSchemaError,
    sweep_records,
)
from tasks.sweep.summary import achieved_decile

_PLAN = {
    "decile": 0,
    "factors": {"depth_noise": 0.0, "distractors": 3, "mask_noise": 0.0, "masks": "gt"},
    "index": 1,
    "instance_id": "d0-i001",
    "key": "d0-i001/waldo",
    "method": "waldo",
    "requested_visibility": [0.0, 0.1],
    "scene_seed": 1826701614,
    "target": "005_tomato_soup_can",
}
_SCENE = {
    "achieved_decile": 0,
    "diameter_mm": 120.54337692705994,
    "obj_id": 4,
    "obj_name": "005_tomato_soup_can",
    "scene_s": 3.8434406239999817,
    "visib_fract": 0.046357615894039736,
    "width": 640,
}
_PICK = {"clutter_contacts": [], "left_contact": True, "lift_height_m": 0.146, "reason": "", "right_contact": True,
         "sim_time_s": 2.75, "success": True, "support_contact": False, "wall_s": 0.35}

#: the three shapes the worker writes, as `waldo-bench sweep` writes them (values from a real run)
LINES = {
    "no_scene": {**_PLAN, "status": "no_scene",
                 "reason": "scene could not be generated: no placement met the visibility band [0.0, 0.1)"},
    "miss": {**_PLAN, **_SCENE, "status": "not_detected", "reason": "the detector found no instance of the target's object",
             "timings_s": {"detect": 0.41}, "detection": {"detections": 0, "iou": None, "score": None},
             "R": None, "t_mm": None, "score": None, "correctness": 0.0, "pick": {"reason": "no pose estimate", "success": False}},
    "scored": {
        **_PLAN, **_SCENE, "status": "ok", "reason": "", "timings_s": {"total": 1.93, "backbone": 0.52},
        "R": [0.85065080835204, 0.5257311121191336, -0.0, 0.0, 0.0, 1.0, 0.5257311121191336, -0.85065080835204, -0.0],
        "t_mm": [-49.563608969423825, 0.01995947271381468, 683.7550684236559], "score": 0.87, "correctness": 0.25,
        "symmetries_digest": "01aa2856377d", "vsd_errors": [0.94, 0.93, 0.92, 0.92, 0.92, 0.92, 0.92, 0.92, 0.92, 0.92],
        "mssd_mm": 133.5651237784758, "mspd_px": 28.225078246902704, "ar_vsd": 0.0, "ar_mssd": 0.3, "ar_mspd": 0.45,
        "pick": _PICK,
    },
}


@pytest.mark.parametrize("shape", sorted(LINES))
def test_a_record_round_trips_in_each_shape(shape):
    line = json.loads(json.dumps(LINES[shape]))  # as read back from the file
    rec = SweepRecord.from_dict(line)
    assert rec.to_dict() == line
    assert SweepRecord.from_dict(rec.to_dict()) == rec
    # and through the file: the store writes the same line
    assert json.loads(json.dumps(rec.to_dict(), sort_keys=True)) == line
    assert rec.schema == SWEEP_RECORD_SCHEMA and "schema" not in rec.to_dict()  # version 1 lines carry no version


def test_fields_are_typed_and_unit_named():
    rec = SweepRecord.from_dict(LINES["scored"])
    assert rec.width_px == 640 and "width_px" not in rec.to_dict()  # the JSON key stays "width"
    assert rec.R is not None and len(rec.R) == 9 and isinstance(rec.R, tuple) and isinstance(rec.t_mm, tuple)
    assert rec.requested_visibility == (0.0, 0.1) and rec.pick["success"] is True and achieved_decile(rec) == 0
    with pytest.raises(dataclasses.FrozenInstanceError):
        rec.status = "changed"  # type: ignore[misc]
    # a miss has the scene's fields but no errors; a scene that was never generated has only the plan's
    miss, none = SweepRecord.from_dict(LINES["miss"]), SweepRecord.from_dict(LINES["no_scene"])
    assert miss.has_scene and miss.R is None and "vsd_errors" not in miss.to_dict() and miss.to_dict()["R"] is None
    assert not none.has_scene and set(none.to_dict()) == set(LINES["no_scene"])


def test_a_record_built_by_hand_writes_the_worker_shape():
    plan = {k: v for k, v in _PLAN.items() if k != "requested_visibility"}
    rec = SweepRecord(**plan, requested_visibility=(0.0, 0.1), status="no_scene", reason=LINES["no_scene"]["reason"])
    assert rec.to_dict() == LINES["no_scene"]
    scene = {("width_px" if k == "width" else k): v for k, v in _SCENE.items()}
    miss = SweepRecord(**plan, requested_visibility=(0.0, 0.1), status="timeout", reason="stopped", timings_s={"total": 30.0},
                       correctness=0.0, **scene)
    assert miss.to_dict() == {**_PLAN, **_SCENE, "status": "timeout", "reason": "stopped", "timings_s": {"total": 30.0},
                              "R": None, "t_mm": None, "score": None, "correctness": 0.0}


def test_keys_of_another_version_are_kept():
    line = {**LINES["scored"], "grasp_rank": 2}
    rec = SweepRecord.from_dict(line)
    assert rec.extra == {"grasp_rank": 2} and rec.to_dict() == line


def test_an_unknown_schema_version_is_refused(tmp_path):
    with pytest.raises(SweepRecordSchemaError, match=r"schema version 2.*reads version 1"):
        SweepRecord.from_dict({**LINES["scored"], "schema": 2})
    path = tmp_path / "records.jsonl"
    store = RecordStore(path)
    store.add(LINES["miss"])
    store.add({**LINES["no_scene"], "key": "d0-i002/waldo", "schema": 99})
    with pytest.raises(SweepRecordSchemaError, match=rf"{path}: record 'd0-i002/waldo' has schema version 99"):
        sweep_records(RecordStore(path))


def test_a_line_that_is_no_sweep_record_is_named():
    with pytest.raises(TasksError, match=r"lacks \['instance_id', 'method'\]"):
        SweepRecord.from_dict({"key": "e0007", "steps": []})  # a declutter episode
