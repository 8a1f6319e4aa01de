"""Sweeps that check estimates at the source and recover from a bad start (issue 13)."""

import json

import numpy as np
import pytest

from tasks.cli import main
from tasks.sweep import SweepConfig, run_sweep
from waldo.types import PoseEstimate

SMALL = {"width": 160, "height": 120, "distractors": 1, "objects": ("005_tomato_soup_can",), "workers": 1}
USER_ESTIMATOR = "examples.my_estimator:CentroidEstimator"


class _Spoilt:
    """The centroid estimate, spoilt as the subclass says."""

    name = "spoilt"
    mode = "nan"

    def estimate(self, observation, model):
        from examples.my_estimator import CentroidEstimator

        best = CentroidEstimator().estimate(observation, model)[0]
        if self.mode == "dicts":  # a common slip: the pose as a dict instead of a PoseEstimate
            return [{"R_cam_obj": best.R_cam_obj, "t_cam_obj_mm": best.t_cam_obj_mm, "score": 1.0}]
        t = best.t_cam_obj_mm * 0.001 if self.mode == "metres" else np.array([np.nan, 0.0, 500.0])
        return [PoseEstimate(R_cam_obj=best.R_cam_obj, t_cam_obj_mm=t, score=1.0, obj_id=best.obj_id)]


@pytest.fixture()
def spoilt(monkeypatch):
    import sys
    import types

    module = types.ModuleType("spoilt_plugin")
    module.Nan = type("Nan", (_Spoilt,), {"mode": "nan"})
    module.Metres = type("Metres", (_Spoilt,), {"mode": "metres"})
    module.Dicts = type("Dicts", (_Spoilt,), {"mode": "dicts", "name": "", "__module__": "spoilt_plugin"})
    monkeypatch.setitem(sys.modules, "spoilt_plugin", module)


def test_a_nan_pose_or_dicts_are_misses_and_metres_are_named(tmp_path, spoilt):
    methods = ("spoilt_plugin:Nan", "spoilt_plugin:Metres", "spoilt_plugin:Dicts")
    config = SweepConfig(methods=methods, deciles=(9,), per_decile=1, **SMALL)
    summary = run_sweep(config, tmp_path, progress=False)
    records = {r["method"]: r for r in map(json.loads, (tmp_path / "records.jsonl").read_text().splitlines())}
    nan = records["spoilt_plugin:Nan"]
    assert nan["status"] == "invalid_estimate" and "NaN" in nan["reason"] and nan["correctness"] == 0.0
    assert summary["methods"]["spoilt_plugin:Nan"]["n_no_estimate"] == 1
    metres = records["spoilt_plugin:Metres"]
    assert metres["status"] == "ok" and "metres" in metres["reason"]
    dicts = records["spoilt_plugin:Dicts"]  # named as such, not "R has shape ()"
    assert dicts["status"] == "invalid_estimate" and dicts["reason"] == (
        "estimator 'spoilt_plugin:Dicts' (spoilt_plugin.Dicts) returned dict, not PoseEstimate (item 0 of its list): "
        "estimate() must return a list of waldo.types.PoseEstimate (best first) or a waldo.types.NoEstimate"
    )


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"objects": ("nosuch",)}, "nosuch"),
        ({"methods": ("nosuch_module:Estimator",)}, "cannot import"),
        ({"grasp_planner": "nosuch_module:plan"}, "cannot import"),
    ],
)
def test_a_failed_start_does_not_claim_the_folder(tmp_path, bad, match):
    out = tmp_path / "run"
    settings = {"methods": (USER_ESTIMATOR,), "deciles": (9,), "per_decile": 1, **SMALL}
    with pytest.raises(Exception, match=match):
        run_sweep(SweepConfig(**{**settings, **bad}), out, progress=False)
    assert not (out / "sweep_config.json").exists()


def test_bad_weights_do_not_claim_the_folder(tmp_path, capsys):
    out = tmp_path / "run"
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    code = main(["sweep", "--methods", "sam6d", "--weights", f"sam6d={tmp_path / 'junk.pt'}", "--deciles", "9",
                 "--per-decile", "1", "--objects", "005_tomato_soup_can", "--workers", "1", "--no-progress", "--out", str(out)])
    assert code == 2
    err = capsys.readouterr().err
    assert "weights_only=False" not in err and "not a checkpoint" in err
    assert not (out / "sweep_config.json").exists()


def test_a_folder_without_records_takes_new_settings_and_no_progress_means_no_bars(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "sweep_config.json").write_text(json.dumps(SweepConfig(methods=(USER_ESTIMATOR,), seed=5).to_dict()))
    # the saved seed differs, but nothing was recorded under it
    code = main(["sweep", "--methods", USER_ESTIMATOR, "--deciles", "9", "--per-decile", "1", "--objects", "005_tomato_soup_can",
                 "--width", "160", "--height", "120", "--distractors", "1", "--workers", "1", "--no-progress", "--out", str(out)])
    assert code == 0
    assert json.loads((out / "sweep_config.json").read_text())["seed"] == 0
    err = capsys.readouterr().err
    assert "render model" not in err and "rendering templates" not in err and "sweep:" not in err


# ----------------------------------------------------------------------------- bad inputs of issue 33

CLI_SMALL = ["--deciles", "9", "--per-decile", "1", "--objects", "005_tomato_soup_can", "--width", "160", "--height", "120",
             "--distractors", "1", "--workers", "1", "--no-progress"]


def _sweep(out, *extra, methods=USER_ESTIMATOR):
    return main(["sweep", "--methods", methods, *CLI_SMALL, *extra, "--out", str(out)])


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished one-record sweep; tests work on copies of it."""
    out = tmp_path_factory.mktemp("finished") / "run"
    assert _sweep(out) == 0
    return out


@pytest.fixture()
def done(finished, tmp_path):
    import shutil

    out = tmp_path / "run"
    shutil.copytree(finished, out)
    return out, {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}


def _error(capsys):
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def test_more_distractors_than_the_library_holds_are_refused_up_front(tmp_path, capsys, monkeypatch):
    from tasks.sweep import worker

    # refused before any worker is built, let alone a scene generated
    monkeypatch.setattr(worker.InstanceRunner, "__init__", lambda *a: pytest.fail("a worker was built"))
    out = tmp_path / "run"
    assert main(["sweep", "--methods", USER_ESTIMATOR, *CLI_SMALL, "--distractors", "0,1000", "--out", str(out)]) == 2
    err = _error(capsys)
    assert "distractors 1000: a scene needs 1003 objects besides the target (distractors 1000 + occluders 3)" in err
    assert "lower --distractors to at most" in err and not out.exists()


@pytest.mark.parametrize(
    "yaml_text, message",
    [
        ('pick: "no"', "pick='no': expected a boolean; write pick: true or pick: false (unquoted)"),
        ('rerun: "yes"', "rerun='yes': expected a boolean"),
        ("natural: 1", "natural=1: expected a boolean"),
        ('per_decile: "one"', "per_decile='one': expected a whole number >= 1, e.g. per_decile: 3"),
        ("deciles: [4.5]", "deciles=[4.5]: expected 'all', 'natural', or decile indices 0..9"),
        ("deciles: {a: 1}", "deciles={'a': 1}: expected 'all', 'natural', or decile indices 0..9"),
        ("workers: 0", "workers=0: expected a whole number >= 1"),
        ("estimate_timeout: -1", "estimate_timeout=-1: expected a number of seconds > 0"),
    ],
)
def test_yaml_values_of_the_wrong_form_name_the_key(done, capsys, yaml_text, message):
    out, before = done
    config = out.parent / "sweep.yaml"
    config.write_text(f"methods: {USER_ESTIMATOR}\n{yaml_text}\n")
    assert main(["sweep", "--config", str(config), "--no-progress", "--out", str(out)]) == 2
    assert message in _error(capsys)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def test_a_single_decile_in_yaml_reads_as_the_flag_does(tmp_path):
    from tasks.sweep import load_sweep_config

    config = tmp_path / "sweep.yaml"
    config.write_text("methods: fpfh-icp\ndeciles: 4\npick: false\n")
    assert SweepConfig.from_dict(load_sweep_config(config)) == SweepConfig.from_dict({"methods": "fpfh-icp", "deciles": "4"})


def test_weights_for_a_method_that_takes_none_are_refused(tmp_path, capsys):
    out = tmp_path / "run"
    assert _sweep(out, "--weights", "fpfh-icp=r.csv", methods="fpfh-icp") == 2
    err = _error(capsys)
    assert "weights given for fpfh-icp, which loads no weights" in err
    from tasks.methods import LEARNED_METHODS

    assert f"only the learned methods {', '.join(LEARNED_METHODS)} take a checkpoint" in err
    assert "waldo, sam6d" in err
    assert not out.exists()


@pytest.mark.parametrize("blocker", ["records.jsonl", "summary.json"])
def test_an_output_that_cannot_be_written_is_found_before_any_work(done, capsys, monkeypatch, blocker):
    from tasks.sweep import worker

    out, before = done
    monkeypatch.setattr(worker.InstanceRunner, "__init__", lambda *a: pytest.fail("a worker was built"))
    (out / blocker).unlink()
    (out / blocker).mkdir()  # root-proof: a folder cannot be opened for writing even by root
    assert _sweep(out, "--deciles", "8,9") == 2
    err = _error(capsys)
    assert f"{out / blocker} cannot be written" in err and "choose another --out" in err
    assert all((out / name).read_bytes() == data for name, data in before.items() if name != blocker)


def test_an_out_folder_under_a_file_is_refused_before_any_work(tmp_path, capsys):
    (tmp_path / "taken").write_text("x")
    assert _sweep(tmp_path / "taken" / "run") == 2
    assert f"lies under {tmp_path / 'taken'}, which is a file" in _error(capsys)
    assert (tmp_path / "taken").read_text() == "x"


def test_a_second_sweep_into_a_busy_folder_stops_and_a_stale_lock_does_not(done, capsys, monkeypatch):
    import os

    from tasks.sweep.records import RecordStore

    out, before = done
    real_add = RecordStore.add
    second = []

    def add_while_another_starts(store, record):
        if not second:  # the same sweep started again while this one is writing
            second.append(_sweep(out, "--deciles", "8,9"))
        real_add(store, record)

    monkeypatch.setattr(RecordStore, "add", add_while_another_starts)
    assert _sweep(out, "--deciles", "8,9") == 0
    assert second == [2]
    assert f"another sweep is writing {out} (pid {os.getpid()})" in _error(capsys)
    lines = (out / "records.jsonl").read_bytes()
    assert lines.startswith(before["records.jsonl"])
    keys = [json.loads(line)["key"] for line in lines.splitlines()]
    assert len(keys) == len(set(keys)) == 2  # every record once

    # the lock of a killed run (its pid still in the file) does not block
    (out / "sweep.lock").write_text("999999999\n")
    assert _sweep(out, "--deciles", "8,9") == 0
    assert (out / "records.jsonl").read_bytes() == lines


def test_repeated_keys_in_the_records_are_named_and_the_first_is_kept(done, caplog):
    out, before = done
    (first,) = [json.loads(line) for line in before["records.jsonl"].splitlines()]
    changed = {**first, "correctness": 1.0 - first["correctness"], "status": "edited"}
    (out / "records.jsonl").write_bytes(before["records.jsonl"] + (json.dumps(changed) + "\n").encode())
    assert _sweep(out) == 0
    warning = next(r.getMessage() for r in caplog.records if "holds different records" in r.getMessage())
    assert f"key {first['key']!r} holds different records on lines 1, 2; the first (line 1) is kept" in warning
    summary = json.loads((out / "summary.json").read_text())
    assert summary["methods"][USER_ESTIMATOR]["ar"] == pytest.approx(first["correctness"])


def test_a_stuck_estimate_is_a_timeout_miss_and_the_sweep_moves_on(tmp_path, caplog, monkeypatch):
    import signal

    from tasks.sweep import worker
    from tests.tasks import sleepy

    monkeypatch.setattr(worker, "STILL_RUNNING_LOG_S", 0.3)
    monkeypatch.setitem(sleepy._CALLS, "n", 0)
    monkeypatch.setattr("tasks.sweep.executors.available_cpus", lambda: 1)  # the sweep then runs in this process
    handler = signal.getsignal(signal.SIGALRM)
    out = tmp_path / "run"
    methods = f"tests.tasks.sleepy:SleepyEstimator,{USER_ESTIMATOR}"
    # --workers 999: capped to the CPUs with a warning
    assert _sweep(out, "--estimate-timeout", "1.5", "--per-decile", "2", "--workers", "999", methods=methods) == 0
    records = {r["key"]: r for r in map(json.loads, (out / "records.jsonl").read_text().splitlines())}
    stuck = records["d9-i000/x1/tests.tasks.sleepy:SleepyEstimator"]
    assert stuck["status"] == "timeout" and stuck["reason"].startswith("timeout: the estimate took longer than estimate_timeout=1.5 s")
    assert stuck["timings_s"]["total"] < 5  # stopped, not slept out (30 s)
    # the next instance of the same method (a fresh estimator) and the other method are estimated
    assert records["d9-i001/x1/tests.tasks.sleepy:SleepyEstimator"]["status"] == "ok"
    assert records[f"d9-i000/x1/{USER_ESTIMATOR}"]["status"] == "ok"
    messages = [r.getMessage() for r in caplog.records]
    assert any(m.startswith("sweep: still on instance d9-i000/x1/tests.tasks.sleepy:SleepyEstimator (") for m in messages)
    assert "--workers 999 exceeds the 1 CPU(s) available here: using 1, one worker per CPU (about 1.1 GB" in "\n".join(messages)
    assert signal.getsignal(signal.SIGALRM) is handler and signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
