"""Factor sweeps: sensor and clutter levels crossed with the deciles, paired, keyed and resumable."""

import json

import numpy as np
import pytest
import trimesh

from sim_scenes.depth_noise import DepthNoiseModel, axial_sigma_m
from tasks.errors import TasksError
from tasks.evaluation.sensor import SensorFactors, apply_sensor
from tasks.sweep import SweepConfig, paired_difference, plan_instances, record_key, run_sweep, sensor_cells

USER_ESTIMATOR = "examples.my_estimator:CentroidEstimator"
SMALL = {"width": 160, "height": 120, "objects": ("005_tomato_soup_can",), "workers": 1, "methods": (USER_ESTIMATOR,)}


def _records(out):
    return [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines()]


def _outcome(rec):
    return {k: v for k, v in rec.items() if k not in ("timings_s", "scene_s")}


def test_levels_scale_the_noise_model_linearly():
    base = DepthNoiseModel()
    assert not base.at_level(0).enabled
    one, half, two = base.at_level(1), base.at_level(0.5), base.at_level(2)
    assert one.enabled and one.sigma_base_m == base.sigma_base_m
    z = np.array([0.5, 1.0, 1.5])
    assert np.allclose(axial_sigma_m(z, half), 0.5 * axial_sigma_m(z, one))
    assert two.holes_per_image == 2 * base.holes_per_image and two.edge_dropout_prob == min(1.0, 2 * base.edge_dropout_prob)
    with pytest.raises(ValueError, match="depth-noise level"):
        base.at_level(-1)


def test_sensor_levels_share_their_random_stream():
    depth = np.full((60, 80), 0.8, dtype=np.float32)
    depth[20:40, 30:50] = 0.6
    mask = np.zeros((60, 80), dtype=bool)
    mask[20:40, 30:50] = True
    d0, m0 = apply_sensor(depth, mask, SensorFactors(), 7)
    assert np.array_equal(d0, depth) and np.array_equal(m0, mask) and d0 is not depth
    d1, _ = apply_sensor(depth, mask, SensorFactors(depth_noise=1.0), 7)
    dh, _ = apply_sensor(depth, mask, SensorFactors(depth_noise=0.5), 7)
    assert np.array_equal(d1, apply_sensor(depth, mask, SensorFactors(depth_noise=1.0), 7)[0])  # seeded
    both = (d1 > 0) & (dh > 0)
    # common random numbers: half the level is half the same axial deviation
    assert np.allclose((dh - depth)[both], 0.5 * (d1 - depth)[both], atol=1e-6)
    assert ((dh == 0) & (d1 > 0)).sum() < ((d1 == 0) & (dh > 0)).sum() + 5  # fewer dropouts at the lower level
    _, mn = apply_sensor(depth, mask, SensorFactors(mask_noise=1.0), 7)
    assert not np.array_equal(mn, mask)
    with pytest.raises(TasksError, match="mask_noise"):
        SensorFactors(mask_noise=1.5)
    with pytest.raises(TasksError, match="depth_noise"):
        SensorFactors(depth_noise="loud")


def test_config_parses_levels_and_natural_mode():
    cfg = SweepConfig.from_dict({"methods": "fpfh-icp", "depth_noise": "1,0,0.5", "mask_noise": [0.5, 0],
                                 "distractors": "6,0", "deciles": "natural"})
    assert cfg.depth_noise == (0.0, 0.5, 1.0) and cfg.mask_noise == (0.0, 0.5) and cfg.distractors == (0, 6)
    assert cfg.natural
    plan = plan_instances(SweepConfig(methods=("fpfh-icp",), per_decile=2, natural=True), ["x", "y"])
    assert len(plan) == 20 and plan[0].instance_id == "n-i000" and plan[0].band is None and plan[0].decile is None
    for bad, match in (({"mask_noise": "0,2"}, "severity"), ({"depth_noise": "a"}, "not a number"),
                       ({"distractors": "1.5"}, "whole number"), ({"depth_noise": "-1"}, ">= 0")):
        with pytest.raises(TasksError, match=match):
            SweepConfig.from_dict({"methods": "fpfh-icp", **bad})


def test_plan_keeps_instances_across_levels_and_keys_name_the_cell():
    one = plan_instances(SweepConfig(methods=("fpfh-icp",), deciles=(2,), per_decile=2), ["a", "b", "c"])
    grid = plan_instances(SweepConfig(methods=("fpfh-icp",), deciles=(2, 5), per_decile=2, distractors=(0, 3)), ["a", "b", "c"])
    same = [t for t in grid if t.decile == 2 and t.distractors == 3]
    assert [(t.instance_id, t.seed, t.target) for t in same] == [(t.instance_id, t.seed, t.target) for t in one]
    clutter0 = [t for t in grid if t.decile == 2 and t.distractors == 0]
    assert [(t.seed, t.target, t.band) for t in clutter0] == [(t.seed, t.target, t.band) for t in one]
    cells = sensor_cells(SweepConfig(methods=("fpfh-icp",), depth_noise=(0, 1), mask_noise=(0, 0.5)))
    keys = {record_key(t, c, "m") for t in grid for c in cells}
    assert len(keys) == len(grid) * 4
    assert record_key(one[0], cells[0], "m") == "d2-i000/m"  # the default cell keeps the earlier keys
    assert record_key(clutter0[0], cells[-1], "m") == "d2-i000/x0/dn1/mn0.5/m"


def test_paired_difference_and_its_interval():
    zero = paired_difference([0.5, 0.2, 0.9], [0.5, 0.2, 0.9], [0, 0, 1])
    assert zero["diff"] == 0.0 and zero["ci95"] == [0.0, 0.0]
    rng = np.random.default_rng(0)
    b = rng.random(200)
    a = b - 0.1 + rng.normal(0, 0.05, 200)
    d = paired_difference(a, b, rng.integers(0, 10, 200))
    assert d["ci95"][0] < d["diff"] < d["ci95"][1] and -0.12 < d["diff"] < -0.08 and d["n_pairs"] == 200
    assert d["ci95"][1] < 0  # a 0.1 drop in 200 pairs is significant


def test_grid_is_paired_keyed_and_resumes_to_the_same_records(tmp_path):
    grid = SweepConfig(deciles=(8,), per_decile=2, depth_noise=(0, 1), mask_noise=(0, 0.5), distractors=(1,), **SMALL)
    full = tmp_path / "full"
    summary = run_sweep(grid, full, progress=False)
    recs = _records(full)
    assert len(recs) == 2 * 2 * 2 and len({r["key"] for r in recs}) == len(recs)
    assert all(set(r["factors"]) == {"depth_noise", "mask_noise", "distractors", "masks"} for r in recs)
    by_instance = {}
    for r in recs:
        by_instance.setdefault(r["instance_id"], []).append(r)
    mask_changed = []
    for rs in by_instance.values():  # one scene per instance, whatever the sensor cell
        assert len({(r["scene_seed"], r["obj_id"], r["visib_fract"]) for r in rs}) == 1
        t = {(r["factors"]["depth_noise"], r["factors"]["mask_noise"]): r["t_mm"] for r in rs}
        assert t[(0.0, 0.0)] != t[(1.0, 0.0)]  # the estimator saw other pixels
        mask_changed.append(t[(0.0, 0.0)] != t[(0.0, 0.5)])
    assert any(mask_changed)  # severity 0.5 applies each corruption with probability 0.5
    fs = summary["factors"]
    assert set(fs) == {"depth_noise", "mask_noise"}
    assert [lv["n_instances"] for lv in fs["depth_noise"]["methods"][USER_ESTIMATOR]["per_level"]] == [2, 2]
    assert fs["mask_noise"]["methods"][USER_ESTIMATOR]["paired_vs_base"][1]["n_pairs"] == 2
    for name in ("heatmap_depth_noise.png", "uar_by_mask_noise.png"):
        assert (full / name).is_file()
    assert "ΔUAR" in (full / "results.md").read_text()

    # the same grid reached in steps (a first run with fewer levels, then the full command)
    steps = tmp_path / "steps"
    run_sweep(SweepConfig(deciles=(8,), per_decile=2, depth_noise=(0,), mask_noise=(0, 0.5), distractors=(1,), **SMALL),
              steps, progress=False)
    first = (steps / "records.jsonl").read_text()
    run_sweep(grid, steps, progress=False)
    assert (steps / "records.jsonl").read_text().startswith(first)  # old cells kept, never re-run
    run_sweep(grid, steps, progress=False)  # nothing left to do
    assert sorted(map(json.dumps, map(_outcome, _records(steps)))) == sorted(map(json.dumps, map(_outcome, recs)))
    with pytest.raises(TasksError, match="different settings"):
        run_sweep(SweepConfig(deciles=(8,), per_decile=2, depth_noise=(0, 1), distractors=(1,), **{**SMALL, "width": 128}),
                  steps, progress=False)


def test_environment_takes_the_sensor_factors():
    from tasks.envs.pose_env import OccludedPoseEnv

    env = OccludedPoseEnv(width=160, height=120, objects=["005_tomato_soup_can"], distractors=1)
    clean, info = env.reset(seed=4, options={"visibility": (0.6, 0.9)})
    noisy, ninfo = env.reset(seed=4, options={"visibility": (0.6, 0.9), "depth_noise": 1.0, "mask_noise": 0.5})
    assert ninfo["sensor"] == {"depth_noise": 1.0, "mask_noise": 0.5} and info["sensor"]["depth_noise"] == 0.0
    assert np.array_equal(clean["rgb"], noisy["rgb"])  # the same scene
    depth, mask = apply_sensor(clean["depth"], clean["mask"], SensorFactors(1.0, 0.5), info["scene_config"]["seed"])
    assert np.array_equal(noisy["depth"], depth) and np.array_equal(noisy["mask"].astype(bool), mask)
    assert not np.array_equal(noisy["depth"], clean["depth"])
    with pytest.raises(TasksError, match="mask_noise"):
        env.reset(seed=4, options={"mask_noise": 3})


def test_custom_mesh_joins_the_pool_and_objects_can_name_it(tmp_path):
    mesh_path = tmp_path / "crate.stl"
    trimesh.creation.box(extents=(60.0, 40.0, 30.0)).export(mesh_path)
    out = tmp_path / "mesh"
    cfg = {**SMALL, "objects": ("crate",)}
    summary = run_sweep(SweepConfig(deciles=(9,), per_decile=1, meshes=(f"{mesh_path}:mm",), distractors=(1,), **cfg),
                        out, progress=False)
    (rec,) = _records(out)
    assert rec["obj_name"] == "crate" and rec["obj_id"] >= 1001 and rec["status"] == "ok"
    assert summary["methods"][USER_ESTIMATOR]["n_instances"] == 1
    saved = json.loads((out / "sweep_config.json").read_text())
    assert saved["meshes"] == [f"{mesh_path.resolve()}:mm"]


def test_detector_masks_are_a_mask_source_beside_the_ground_truth(tmp_path):
    out = tmp_path / "det"
    cfg = {**SMALL, "width": 320, "height": 240}
    summary = run_sweep(SweepConfig(deciles=(9,), per_decile=1, masks=("gt", "detector"), distractors=(1,), **cfg),
                        out, progress=False)
    recs = {r["key"]: r for r in _records(out)}
    gt, det = recs[f"d9-i000/x1/{USER_ESTIMATOR}"], recs[f"d9-i000/x1/det/{USER_ESTIMATOR}"]
    assert gt["factors"]["masks"] == "gt" and "detection" not in gt
    assert det["factors"]["masks"] == "detector" and det["status"] in ("ok", "not_detected")
    assert 0.0 <= det["detection"]["iou"] <= 1.0 and det["timings_s"]["detect"] > 0
    cell = next(c for c in summary["cells"] if c["factors"]["masks"] == "detector")
    assert cell["methods"][USER_ESTIMATOR]["detection"]["count"] == 1
    assert "detection recall per visibility decile" in (out / "results.md").read_text()
    with pytest.raises(TasksError, match="does not combine"):
        SensorFactors(mask_noise=0.5, masks="detector")
    with pytest.raises(TasksError, match="choose from"):
        SweepConfig(methods=("fpfh-icp",), masks=("sam",))
    with pytest.raises(TasksError, match="add gt to the mask sources"):
        SweepConfig(methods=("fpfh-icp",), masks=("detector",), mask_noise=(0, 0.5))
