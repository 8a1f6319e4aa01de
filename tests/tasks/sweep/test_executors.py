"""The executor seam: the same sweep gives the same records on local processes and on Ray actors,
a killed actor's scene is re-run once, and an interrupted driver resumes without loss."""

import json

import pytest

from tasks.errors import TasksError
from tasks.sweep import SweepConfig, run_sweep
from tasks.sweep.executors import LocalExecutor, RayExecutor, make_executor

ray = pytest.importorskip("ray")  # the dev environment and CI install the [ray] extra

USER_ESTIMATOR = "examples.my_estimator:CentroidEstimator"
SMALL = {"width": 160, "height": 120, "objects": ("005_tomato_soup_can",), "distractors": (1,), "deciles": (7, 9),
         "per_decile": 1, "depth_noise": (0, 1)}


@pytest.fixture(scope="module")
def local_ray(tmp_path_factory):
    """One private Ray instance on loopback for the module (each executor joins it, none stops it).
    Yields the crash marker path its workers see (``tests/tasks/crash_once.py``)."""
    import os
    import sys

    marker = tmp_path_factory.mktemp("crash") / "crashed"
    env = {"MUJOCO_GL": "egl", "OMP_WAIT_POLICY": "PASSIVE", "PYTHONPATH": os.pathsep.join(p for p in sys.path if p),
           "WALDO_TEST_CRASH_MARKER": str(marker)}
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False,
             runtime_env={"env_vars": env})
    yield marker
    ray.shutdown()


def _records(out):
    recs = {}
    for line in (out / "records.jsonl").read_text().splitlines():
        r = json.loads(line)
        assert r["key"] not in recs, f"{r['key']} written twice"
        r.pop("timings_s", None)
        r.pop("scene_s", None)
        if r.get("pick"):
            r["pick"].pop("wall_s", None)
        recs[r["key"]] = r
    return recs


class _Square:
    def run(self, item):
        return item * item


def test_executors_yield_every_item_once():
    with LocalExecutor(_Square, workers=1) as ex:
        assert sorted(ex.run([1, 2, 3])) == [(1, 1), (2, 4), (3, 9)]
    with pytest.raises(TasksError, match="needs --executor ray"):
        make_executor("local", _Square, 1, ray_address="auto")
    with pytest.raises(TasksError, match="choose one of"):
        make_executor("dask", _Square, 1)
    with pytest.raises(TasksError, match="127.0.0.1:1"), RayExecutor(_Square, 1, address="127.0.0.1:1"):
        pass


def test_ray_and_local_give_identical_records(tmp_path, local_ray):
    cfg = dict(SMALL, methods=(USER_ESTIMATOR, "fpfh-icp"), pick=True)
    run_sweep(SweepConfig(**cfg, executor="local", workers=1), tmp_path / "local", progress=False)
    run_sweep(SweepConfig(**cfg, executor="ray", workers=2), tmp_path / "ray", progress=False)
    local, remote = _records(tmp_path / "local"), _records(tmp_path / "ray")
    assert len(local) == 2 * 2 * 2 + 2  # 2 scenes x 2 depth levels x 2 methods, and the oracle per scene
    assert local == remote


def test_a_killed_actor_has_its_scene_rerun_once(tmp_path, monkeypatch, local_ray):
    monkeypatch.setenv("WALDO_TEST_CRASH_MARKER", str(local_ray))  # the driver validates the plug-in too
    out = tmp_path / "crash"
    cfg = SweepConfig(**SMALL, methods=("tests.tasks.crash_once:CrashOnceEstimator",), executor="ray", workers=2)
    run_sweep(cfg, out, progress=False)
    assert local_ray.is_file()  # one actor died mid-instance
    recs = _records(out)
    assert len(recs) == 4 and all(r["status"] == "ok" for r in recs.values())


def test_an_interrupted_ray_driver_resumes_without_loss(tmp_path, monkeypatch, local_ray):
    from tasks.sweep.records import RecordStore

    cfg = SweepConfig(**SMALL, methods=(USER_ESTIMATOR,), executor="ray", workers=2)
    out = tmp_path / "stop"
    real_add = RecordStore.add
    calls = {"n": 0}

    def add_then_interrupt(self, rec):
        real_add(self, rec)
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # Ctrl-C after the second record reached the store

    monkeypatch.setattr(RecordStore, "add", add_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(cfg, out, progress=False)
    monkeypatch.setattr(RecordStore, "add", real_add)
    kept = _records(out)
    assert len(kept) == 2
    run_sweep(cfg, out, progress=False)
    resumed = _records(out)
    assert len(resumed) == 4 and all(resumed[k] == v for k, v in kept.items())
    run_sweep(SweepConfig(**SMALL, methods=(USER_ESTIMATOR,), workers=1), tmp_path / "ref", progress=False)
    assert resumed == _records(tmp_path / "ref")
