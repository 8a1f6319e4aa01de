"""``waldo-bench estimate`` on a one-image BOP dataset of a rendered, colour-patterned box."""

import csv
import json

import numpy as np
import pytest

from tasks.cli import main


@pytest.fixture(scope="module")
def dataset(box_dataset):
    return box_dataset


def test_estimate_writes_a_bop_results_csv_with_noisy_masks(dataset, tmp_path):
    out = tmp_path / "res.csv"
    code = main([
        "estimate", "--dataset", str(dataset), "--method", "sam6d", "--weights", "random", "--masks", "noisy",
        "--noise-level", "0.5", "--out", str(out), "--template-cache", str(tmp_path), "--no-progress",
    ])
    assert code == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 1 and rows[0]["obj_id"] == "1"
    R = np.array(rows[0]["R"].split(), dtype=float).reshape(3, 3)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
    assert float(rows[0]["time"]) > 0
    resolved = json.loads((tmp_path / "res.csv.config.json").read_text())
    assert resolved["masks"] == "noisy" and resolved["weights"] == "random"


def test_estimate_without_trained_weights_says_how_to_get_them(dataset, tmp_path, capsys, monkeypatch):
    import waldo.pipeline

    monkeypatch.setattr(waldo.pipeline, "default_weights_path", lambda name: tmp_path / f"{name}.pt")
    code = main(["estimate", "--dataset", str(dataset), "--method", "waldo", "--out", str(tmp_path / "r.csv")])
    assert code == 2
    err = capsys.readouterr().err
    assert "no trained weights" in err and "waldo-bench train" in err and "--weights random" in err
