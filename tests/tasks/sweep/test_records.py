import json

import pytest

from tasks.errors import TasksError
from tasks.sweep.records import DuplicateRecordError, RecordStore, write_json_atomic


def test_round_trip_and_resume(tmp_path):
    path = tmp_path / "records.jsonl"
    store = RecordStore(path)
    store.add({"key": "a", "value": 1})
    store.add({"key": "b", "value": 2})
    reopened = RecordStore(path)
    assert len(reopened) == 2 and "a" in reopened and reopened.get("b")["value"] == 2


def test_duplicate_key_refused(tmp_path):
    store = RecordStore(tmp_path / "r.jsonl")
    store.add({"key": "a"})
    with pytest.raises(DuplicateRecordError):
        store.add({"key": "a"})
    assert len(RecordStore(tmp_path / "r.jsonl")) == 1


def test_torn_last_line_is_dropped_not_counted(tmp_path):
    path = tmp_path / "r.jsonl"
    store = RecordStore(path)
    store.add({"key": "a"})
    with open(path, "a") as fh:  # a crash in the middle of a write
        fh.write('{"key": "b", "val')
    reopened = RecordStore(path)
    assert len(reopened) == 1
    reopened.add({"key": "b"})
    lines = path.read_text().splitlines()
    assert [json.loads(line)["key"] for line in lines] == ["a", "b"]
    assert (tmp_path / "r.jsonl.torn").exists()


def test_corruption_in_the_middle_raises(tmp_path):
    path = tmp_path / "r.jsonl"
    path.write_text('{"key": "a"}\nnot json\n{"key": "c"}\n')
    with pytest.raises(TasksError, match="line 2"):
        RecordStore(path)


def test_nan_is_rejected(tmp_path):
    store = RecordStore(tmp_path / "r.jsonl")
    with pytest.raises(ValueError):
        store.add({"key": "a", "x": float("nan")})
    assert len(RecordStore(tmp_path / "r.jsonl")) == 0


def test_write_json_atomic(tmp_path):
    write_json_atomic(tmp_path / "s.json", {"x": 1})
    assert json.loads((tmp_path / "s.json").read_text()) == {"x": 1}
    assert not list(tmp_path.glob(".*tmp*"))


def test_a_repeated_key_keeps_its_first_line_and_warns(tmp_path, caplog):
    path = tmp_path / "r.jsonl"
    text = '{"key": "a", "v": 1}\n{"key": "b", "v": 2}\n{"key": "a", "v": 3}\n{"key": "b", "v": 2}\n'
    path.write_text(text)
    with caplog.at_level("INFO", logger="tasks.sweep.records"):
        store = RecordStore(path)
    assert len(store) == 2 and store.get("a")["v"] == 1
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1  # "b" is repeated identically: no warning, counted once
    assert "'a' holds different records on lines 1, 3; the first (line 1) is kept" in warnings[0]
    assert path.read_text() == text  # nothing rewritten or dropped

    # setting a key aside takes its ignored repeat with it; the other key's repeat stays in the file
    store.set_aside({"a"}, tmp_path / "aside.jsonl")
    assert [json.loads(line)["v"] for line in (tmp_path / "aside.jsonl").read_text().splitlines()] == [1, 3]
    assert [json.loads(line)["key"] for line in path.read_text().splitlines()] == ["b", "b"]
    assert "a" not in RecordStore(path)
