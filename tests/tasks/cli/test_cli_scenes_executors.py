"""`waldo-bench scenes --executor local|ray --workers N`: worker processes and Ray actors render and
encode the images, the driver alone writes them, so every file equals the single-process run's."""

import os
import sys

import pytest

from tasks.cli import main

ray = pytest.importorskip("ray")  # the dev environment and CI install the [ray] extra

# Two bands, one image each, tiny images: the cost is the workers' start-up (library, renderer).
TINY = ["--visibility", "0.3:0.8", "--visibility", "0.5:1.0", "--count", "1", "--seed", "4",
        "--width", "64", "--height", "48", "--distractors", "1", "--no-progress"]


@pytest.fixture(scope="module")
def local_ray():
    """One private Ray instance on loopback for the module (the executor joins it, never stops it)."""
    env = {"MUJOCO_GL": "egl", "OMP_WAIT_POLICY": "PASSIVE", "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False,
             runtime_env={"env_vars": env})
    yield
    ray.shutdown()


def _files(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_executor_options_are_checked(capsys, tmp_path):
    code = main(["scenes", "--out", str(tmp_path / "x"), *TINY, "--ray-address", "127.0.0.1:1"])
    assert code == 2 and "needs --executor ray" in capsys.readouterr().err
    code = main(["scenes", "--out", str(tmp_path / "x"), *TINY, "--workers", "0"])
    assert code == 2 and "--workers 0" in capsys.readouterr().err
    code = main(["scenes", "--out", str(tmp_path / "y"), *TINY, "--executor", "ray", "--ray-address", "127.0.0.1:1"])
    assert code == 2 and "127.0.0.1:1" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.fixture(scope="module")
def single_process(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes") / "single"
    assert main(["scenes", "--out", str(root), *TINY]) == 0
    return root


def test_ray_actors_write_the_files_of_the_single_process_run(tmp_path, single_process, local_ray):
    out = tmp_path / "ray"
    assert main(["scenes", "--out", str(out), *TINY, "--executor", "ray", "--workers", "2"]) == 0
    expected = _files(single_process)
    assert len([k for k in expected if k.startswith("test/000001/rgb/")]) == 2
    assert _files(out) == expected
    # a rerun on the other executor finds everything done and changes nothing
    assert main(["scenes", "--out", str(out), *TINY, "--executor", "local"]) == 0
    assert _files(out) == expected


def test_local_worker_processes_resume_a_partial_dataset_identically(tmp_path, single_process):
    import json

    from sim_scenes.bop import BopDataset, write_json_atomic

    out = tmp_path / "local2"
    assert main(["scenes", "--out", str(out), *TINY]) == 0
    # What a run killed before committing image 1 leaves: its files, but scene_camera.json (the
    # list of committed images the reader trusts) without it.
    camera = out / "test" / "000001" / "scene_camera.json"
    write_json_atomic(camera, {k: v for k, v in json.loads(camera.read_text()).items() if k != "1"})
    assert BopDataset(out).image_ids(1) == [0]
    assert main(["scenes", "--out", str(out), *TINY, "--executor", "local", "--workers", "2"]) == 0
    assert _files(out) == _files(single_process)
