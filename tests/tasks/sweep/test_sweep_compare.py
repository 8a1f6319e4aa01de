"""``waldo-bench compare`` / ``tasks.sweep.compare``: methods against a reference over sweep folders."""

import json

import pytest

from tasks.cli import main
from tasks.errors import TasksError
from tasks.sweep import SweepConfig, run_sweep
from tasks.sweep.compare import compare_methods, load_base_records

SMALL = {"width": 160, "height": 120, "distractors": 1, "objects": ("005_tomato_soup_can",), "workers": 1}
USER_ESTIMATOR = "examples.my_estimator:CentroidEstimator"
METHODS = ("fpfh-icp", USER_ESTIMATOR)


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """Two sweeps of the same plan under two seeds: the same instance keys, other scenes."""
    out = []
    for seed in (0, 1):
        folder = tmp_path_factory.mktemp(f"s{seed}")
        run_sweep(SweepConfig(methods=METHODS, deciles=(2, 8), per_decile=2, seed=seed, **SMALL), folder, progress=False)
        out.append(folder)
    return out


def test_paired_differences_match_records_by_folder_and_instance(folders):
    result = compare_methods(folders, list(METHODS), reference=USER_ESTIMATOR)
    rows = result["rows"]
    ref, other = rows[USER_ESTIMATOR], rows["fpfh-icp"]
    assert ref["n_targets"] == other["n_targets"] == 8 and "vs_reference" not in ref
    vs = other["vs_reference"]
    assert vs["all"]["n_pairs"] == 8  # each instance key twice, once per folder, never across folders
    # the same instances on both sides: the paired difference is the difference of the two UARs
    assert vs["all"]["diff"] == pytest.approx(ref["uar"] - other["uar"], abs=1e-9)
    lo, hi = vs["all"]["ci95"]
    assert lo <= vs["all"]["diff"] <= hi
    assert vs["all"]["verdict"] == ("tie" if lo <= 0 <= hi else ("better" if lo > 0 else "worse"))
    assert vs["latency_ratio"] == pytest.approx(ref["median_latency_s"] / other["median_latency_s"])
    # the same records give the same intervals
    assert compare_methods(folders, list(METHODS), reference=USER_ESTIMATOR) == result


def test_low_deciles_hold_only_targets_under_half_visible(folders):
    result = compare_methods(folders, list(METHODS), reference=USER_ESTIMATOR)
    records = [r for f in folders for r in load_base_records(f)[USER_ESTIMATOR]]
    low = [r for r in records if r.achieved_decile < 5]
    assert result["rows"]["fpfh-icp"]["vs_reference"]["low5"]["n_pairs"] == len(low)


def test_the_command_writes_the_table_protocol_first(folders, tmp_path, capsys):
    out = tmp_path / "methods"
    code = main(["compare", "--runs", *map(str, folders), "--methods", ",".join(METHODS), "--reference", USER_ESTIMATOR,
                 "--out", str(out), "--note", "a smoke test"])
    assert code == 0
    saved = json.loads((out / "methods.json").read_text())
    assert saved["reference"] == USER_ESTIMATOR and set(saved["rows"]) == set(METHODS)
    md = (out / "methods.md").read_text()
    assert md.index("## Protocol") < md.index("## Table")
    assert "seeds 0 / 1" in md and "a smoke test" in md and "| fpfh-icp |" in md
    vs = saved["rows"]["fpfh-icp"]["vs_reference"]["all"]
    assert ("tie (" in md.split("| fpfh-icp |")[1].splitlines()[0]) == (vs["verdict"] == "tie")
    # where the time goes: fpfh-icp times its stages (RANSAC, ICP, ...)
    stages = saved["rows"]["fpfh-icp"]["stage_mean_s"]
    assert {"ransac", "icp"} <= set(stages) and "total" not in stages and "model_preparation" not in stages
    assert md.index("## Table") < md.index("## Where the time goes")
    assert "| fpfh-icp |" in md.split("## Where the time goes")[1]


def test_a_method_without_records_is_named(folders):
    with pytest.raises(TasksError, match="no records of \\['waldo'\\]"):
        compare_methods(folders, ["waldo", *METHODS], reference=USER_ESTIMATOR)
    with pytest.raises(TasksError, match="reference method"):
        compare_methods(folders, list(METHODS), reference="sam6d")
