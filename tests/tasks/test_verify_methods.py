"""The method registry (``tasks.methods``): ``+verify`` / ``+verify-icp`` names (every method given
waldo's candidate budget and verification) and the ablations ``waldo-nonet`` / ``waldo-noprior``."""

import csv
import json

import pytest

from tasks.cli import main
from tasks.errors import TasksError
from tasks.methods import base_method, build_estimator, is_learned, parse_methods, split_verify
from waldo.rerank import VerifiedEstimator

PLUGIN = "examples.my_estimator:CentroidEstimator"


def test_fpfh_icp_verify_gets_the_candidate_budget_of_nine_hypotheses():
    est = build_estimator("fpfh-icp+verify", seed=3)
    assert isinstance(est, VerifiedEstimator) and est.name == "fpfh-icp+verify"
    assert est.settings.budget == 9 and not est.settings.icp and est.settings.seed == 3
    assert est.base.settings.n_hypotheses == 9 and est.base.settings.seed == 3
    icp = build_estimator("fpfh-icp+verify-icp")
    assert icp.settings.icp and icp.base.settings.n_hypotheses == 9
    assert build_estimator("fpfh-icp").settings.n_hypotheses == 8  # the plain baseline keeps its own


def test_learned_methods_with_the_suffix_load_the_base_weights():
    est = build_estimator("sam6d+verify", weights="random")
    assert est.base.name == "sam6d" and est.weights_description == "random"
    assert est.config.name == "sam6d"  # the resolved config is the base's (estimate's config.json)
    assert is_learned("waldo+verify") and is_learned("waldo-icp+verify-icp") and not is_learned("fpfh-icp+verify")


def test_names_parse_with_either_suffix_on_any_method():
    names = parse_methods(f"fpfh-icp+verify,waldo+verify-icp,{PLUGIN}+verify,fpfh-icp")
    assert names[2] == f"{PLUGIN}+verify"
    assert split_verify("waldo+verify-icp") == ("waldo", "+verify-icp")
    assert split_verify("waldo") == ("waldo", None) and base_method(f"{PLUGIN}+verify") == PLUGIN
    for bad in ("nope+verify", "+verify", "waldo+verify+verify", "waldo+icp"):
        with pytest.raises(TasksError, match="unknown method"):
            parse_methods(bad)


def test_sweep_config_takes_suffixed_methods_and_their_weights():
    from tasks.sweep.config import SweepConfig
    from tasks.sweep.plan import record_key

    config = SweepConfig(methods=("fpfh-icp+verify", "waldo+verify"), weights={"waldo+verify": "w.pt"})
    assert config.methods == ("fpfh-icp+verify", "waldo+verify")
    with pytest.raises(TasksError, match="fpfh-icp\\+verify, which loads no weights"):
        SweepConfig(methods=("fpfh-icp+verify",), weights={"fpfh-icp+verify": "w.pt"})
    from tasks.sweep.plan import InstanceTask

    task = InstanceTask("d3_i0", 3, 0, 1, (0.3, 0.4), "025_mug")
    assert record_key(task, None, "fpfh-icp+verify") == f"{task.scene_key}/fpfh-icp+verify"


@pytest.fixture(scope="module")
def dataset(box_dataset):
    return box_dataset


def _estimate(dataset, tmp_path, method, name):
    out = tmp_path / name
    code = main(["estimate", "--dataset", str(dataset), "--method", method, "--out", str(out),
                 "--template-cache", str(tmp_path / "cache"), "--no-progress"])
    assert code == 0
    return list(csv.DictReader(out.open())), json.loads((tmp_path / f"{name}.config.json").read_text())


def test_a_plugin_with_verify_runs_through_estimate_and_writes_its_csv(dataset, tmp_path):
    plain, _ = _estimate(dataset, tmp_path, PLUGIN, "plain.csv")
    rows, resolved = _estimate(dataset, tmp_path, f"{PLUGIN}+verify", "centroid+verify.csv")
    assert resolved["method"] == f"{PLUGIN}+verify" and resolved["estimates"] == 1
    assert len(rows) == 1 and rows[0]["obj_id"] == "1"
    assert rows[0]["R"] == plain[0]["R"] and rows[0]["t"] == plain[0]["t"]  # one candidate: the same pose
    assert float(rows[0]["score"]) != float(plain[0]["score"])  # scored by the verification, not the plug-in's 1.0
    again, _ = _estimate(dataset, tmp_path, f"{PLUGIN}+verify", "again.csv")
    assert again[0]["score"] == rows[0]["score"]  # same seed, same output


def test_the_ablations_build_waldo_with_one_pose_source():
    nonet = build_estimator("waldo-nonet", seed=2)
    assert nonet.name == "waldo-nonet" and nonet.config.pipeline.stages == "prior_only" and nonet.seed == 2
    assert nonet.weights_description.endswith("waldo.pt")  # waldo's architecture; the network never runs
    noprior = build_estimator("waldo-noprior", weights="random")
    assert noprior.config.pipeline.stages == "network_only" and noprior.weights_description == "random"
    assert is_learned("waldo-noprior") and not is_learned("waldo-nonet") and not is_learned("waldo-nonet+verify")
    assert parse_methods("waldo-nonet,waldo-noprior+verify") == ["waldo-nonet", "waldo-noprior+verify"]
    from tasks.sweep.config import SweepConfig

    with pytest.raises(TasksError, match="waldo-nonet, which loads no weights"):
        SweepConfig(methods=("waldo-nonet",), weights={"waldo-nonet": "w.pt"})


def test_waldo_nonet_runs_through_estimate_and_repeats_itself(dataset, tmp_path):
    rows, resolved = _estimate(dataset, tmp_path, "waldo-nonet", "nonet.csv")
    assert resolved["method"] == "waldo-nonet" and resolved["estimates"] == 1
    again, _ = _estimate(dataset, tmp_path, "waldo-nonet", "nonet_again.csv")
    assert [(r["R"], r["t"], r["score"]) for r in rows] == [(r["R"], r["t"], r["score"]) for r in again]
