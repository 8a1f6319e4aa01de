"""``waldo-bench compare --losses`` / ``tasks.sweep.losses``: sensor losses paired on the same scenes."""

import json

import pytest

from tasks.cli import main
from tasks.errors import TasksError
from tasks.sweep import SweepConfig, run_sweep
from tasks.sweep.losses import compare_losses

SMALL = {"width": 160, "height": 120, "distractors": 1, "objects": ("005_tomato_soup_can",), "workers": 1}
USER_ESTIMATOR = "examples.my_estimator:CentroidEstimator"
METHODS = ("fpfh-icp", USER_ESTIMATOR)


@pytest.fixture(scope="module")
def sensor_sweep(tmp_path_factory):
    """One plan in four sensor cells: exact, depth noise 0.5, mask noise 0.5 and both (crossed)."""
    folder = tmp_path_factory.mktemp("sensor")
    run_sweep(SweepConfig(methods=METHODS, deciles=(3, 8), per_decile=2, seed=0, depth_noise=(0.0, 0.5),
                          mask_noise=(0.0, 0.5), **SMALL), folder, progress=False)
    return folder


def test_each_condition_is_paired_against_the_base_cell_and_crossed_cells_are_left_out(sensor_sweep):
    result = compare_losses([sensor_sweep], list(METHODS), reference="fpfh-icp")
    assert result["conditions"] == ["depth noise 0.5", "mask noise 0.5"] and result["scenes"] == 4
    for m in METHODS:
        row = result["per_method"][m]
        for cond in result["conditions"]:
            loss = row[cond]["loss"]
            assert loss["n_pairs"] == 4  # every scene has both cells
            # all scenes paired: the loss is the difference of the two cells' UARs
            assert loss["diff"] == pytest.approx(row[cond]["uar"] - row["base"]["uar"], abs=1e-9)
            lo, hi = loss["ci95"]
            assert lo <= loss["diff"] <= hi
    diff = result["difference_of_losses"][USER_ESTIMATOR]
    for cond in result["conditions"]:
        expected = result["per_method"]["fpfh-icp"][cond]["loss"]["diff"] - result["per_method"][USER_ESTIMATOR][cond]["loss"]["diff"]
        assert diff[cond]["diff"] == pytest.approx(expected, abs=1e-9)
    assert "fpfh-icp" not in result["difference_of_losses"]
    assert compare_losses([sensor_sweep], list(METHODS), reference="fpfh-icp") == result  # seeded bootstrap


def test_the_command_writes_both_tables_and_refuses_a_sweep_without_conditions(sensor_sweep, tmp_path, capsys):
    out = tmp_path / "losses"
    code = main(["compare", "--losses", "--runs", str(sensor_sweep), "--methods", ",".join(METHODS),
                 "--reference", "fpfh-icp", "--out", str(out)])
    assert code == 0
    saved = json.loads((out / "losses.json").read_text())
    assert saved["reference"] == "fpfh-icp" and set(saved["per_method"]) == set(METHODS)
    md = (out / "losses.md").read_text()
    assert "## Difference of losses" in md and "| `fpfh-icp` - `examples.my_estimator:CentroidEstimator` |" in md
    plain = tmp_path / "plain"
    run_sweep(SweepConfig(methods=("fpfh-icp",), deciles=(5,), per_decile=1, seed=0, **SMALL), plain, progress=False)
    with pytest.raises(TasksError, match="only the base sensor cell"):
        compare_losses([plain], ["fpfh-icp"], reference="fpfh-icp")
    with pytest.raises(TasksError, match="no records"):
        compare_losses([sensor_sweep], ["fpfh-icp", "sam6d"], reference="fpfh-icp")


def test_the_best_of_two_methods_is_a_row_and_each_cell_has_the_reference_gap(sensor_sweep):
    result = compare_losses([sensor_sweep], ["fpfh-icp"], reference="fpfh-icp", best_of=list(METHODS))
    best = "best of " + " / ".join(METHODS)
    assert result["methods"] == ["fpfh-icp", best] and result["best_of"] == list(METHODS)
    plain = compare_losses([sensor_sweep], list(METHODS), reference="fpfh-icp")
    for cell in ["base", *result["conditions"]]:
        row = result["per_method"][best][cell]
        uar = row["uar"]
        for m in METHODS:  # the per-scene best scores at least each of the two
            other = plain["per_method"][m][cell]["uar"]
            assert uar >= other - 1e-9
        gap = result["difference_per_cell"][best][cell]
        assert gap["diff"] <= 1e-9  # the reference is one of the two: it never beats their best
    assert plain["difference_per_cell"][USER_ESTIMATOR]["base"]["diff"] == pytest.approx(
        plain["per_method"]["fpfh-icp"]["base"]["uar"] - plain["per_method"][USER_ESTIMATOR]["base"]["uar"], abs=1e-9)
    with pytest.raises(TasksError, match="at least two"):
        compare_losses([sensor_sweep], ["fpfh-icp"], reference="fpfh-icp", best_of=["fpfh-icp"])
