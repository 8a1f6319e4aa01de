"""``waldo-bench compare --picks`` / ``tasks.sweep.picks``: grasp planners on the same scenes."""

import json

import pytest

from tasks.cli import main
from tasks.errors import TasksError
from tasks.sweep import SweepConfig, run_sweep
from tasks.sweep.picks import compare_picks

SMALL = {"width": 160, "height": 120, "distractors": 1, "objects": ("005_tomato_soup_can",), "workers": 1,
         "methods": ("fpfh-icp",), "deciles": (3, 9), "per_decile": 2, "seed": 5, "pick": True}


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    out = []
    for planner in (None, "antipodal"):
        folder = tmp_path_factory.mktemp(f"p-{planner}")
        run_sweep(SweepConfig(grasp_planner=planner, **SMALL), folder, progress=False)
        out.append(folder)
    return out


def test_planners_on_the_same_scenes_are_set_side_by_side(folders, tmp_path):
    result = compare_picks(folders)
    assert [r["label"] for r in result["rows"]] == ["fpfh-icp + pose", "fpfh-icp + antipodal"]
    assert result["oracle_pick"]["count"] == 4
    (diff,) = result["differences"]
    assert diff["n_pairs"] == 4 and (diff["planner"], diff["against"]) == ("antipodal", "pose")
    # the paired difference is the mean over the achieved deciles of the per-decile success differences
    first, later = (r["pick"]["per_decile"] for r in result["rows"])
    per_decile = [b["success_rate"] - a["success_rate"] for a, b in zip(first, later, strict=True) if a]
    lo, hi = diff["ci95"]
    assert lo <= diff["diff"] <= hi and diff["diff"] == pytest.approx(sum(per_decile) / len(per_decile))
    assert main(["compare", "--picks", "--runs", *map(str, folders), "--out", str(tmp_path / "o")]) == 0
    written = json.loads((tmp_path / "o" / "picks.json").read_text())
    assert written["rows"] == json.loads(json.dumps(result["rows"]))
    assert "| oracle (GT pose) |" in (tmp_path / "o" / "picks.md").read_text()


def test_folders_of_other_scenes_are_refused(folders, tmp_path):
    other = tmp_path / "other"
    run_sweep(SweepConfig(grasp_planner="antipodal", **{**SMALL, "seed": 6, "deciles": (9,), "per_decile": 1}), other, progress=False)
    with pytest.raises(TasksError, match="differ in seed, deciles, per_decile"):
        compare_picks([folders[0], other])
    with pytest.raises(TasksError, match="two or more"):
        compare_picks([folders[0]])
