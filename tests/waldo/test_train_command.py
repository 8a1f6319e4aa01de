import json

import pytest
from train_fixtures import tiny_config

from tasks.cli import main
from waldo.config import config_to_dict


@pytest.mark.slow  # 10-60 s with the machine's load: library, physics scenes, templates; the loop is tested fast elsewhere
def test_train_command_runs_on_simulated_scenes(tmp_path, capsys):
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(config_to_dict(tiny_config("sam6d"))))
    out = tmp_path / "run"
    argv = [
        "train", "--preset", "sam6d", "--config", str(config), "--out", str(out), "--steps", "2", "--batch", "1",
        "--workers", "0", "--objects", "bbq_sauce", "--procedural", "1", "--width", "160", "--height", "120",
        "--template-pairs", "1", "--cache-dir", str(tmp_path / "cache"), "--no-progress", "--validation-size", "0",
        "--depth-noise", "1.5", "--mask-noise", "0.5", "--detector-masks", "0.5", "--echo", "2",
    ]
    assert main(argv) == 0
    for name in ("checkpoint.pt", "curves.csv", "curves.png", "run.json", "final.pt"):
        assert (out / name).is_file(), name
    record = json.loads((out / "run.json").read_text())
    assert record["steps"] == 2 and record["preset"] == "sam6d"
    assert record["command"].startswith("waldo-bench train --preset sam6d --config") and "--steps 2" in record["command"]
    recipe = record["data_recipe"]
    assert recipe["objects_train"] == ["bbq_sauce"] and recipe["procedural_shapes"] == 1
    assert len(recipe["occlusion_bands"]) == 10
    # the benchmark's sensor and the echo factor are training settings: recorded, checked on resume
    assert recipe["sensor"] == {"depth_noise_max": 1.5, "mask_noise_max": 0.5, "detector_share": 0.5}
    data = record["train_config"]["data"]
    assert data["sensor_depth_noise_max"] == 1.5 and data["sensor_mask_noise_max"] == 0.5 and data["echo"] == 2
    assert data["sensor_detector_share"] == 0.5
    # the sam6d preset trains without the occlusion-focused augmentations
    aug = record["train_config"]["augment"]
    assert aug["p_mask_split"] == 0 and aug["p_depth_ellipse_dropout"] == 0 and aug["p_view_single"] == 0


def test_train_command_refuses_test_split_objects(tmp_path, capsys):
    argv = ["train", "--preset", "waldo", "--out", str(tmp_path / "x"), "--objects", "025_mug", "--cache-dir", str(tmp_path)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "025_mug" in err and "test split" in err


@pytest.mark.parametrize(("flag", "value", "message"), [
    ("--depth-noise", "-1", "sensor_depth_noise_max=-1.0; pass a level >= 0"),
    ("--mask-noise", "2", "sensor_mask_noise_max=2.0; pass a severity in [0, 1]"),
    ("--echo", "0", "--echo 0: pass 1"),
    ("--detector-masks", "1.5", "sensor_detector_share=1.5; pass a share in [0, 1]"),
])
def test_train_command_refuses_bad_sensor_and_echo_settings(tmp_path, capsys, flag, value, message):
    assert main(["train", "--preset", "waldo", "--out", str(tmp_path / "x"), flag, value]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()


def test_train_command_refuses_zero_steps(tmp_path, capsys):
    assert main(["train", "--preset", "waldo", "--out", str(tmp_path / "x"), "--steps", "0"]) == 2
    assert "at least 1 step" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()  # no untrained final.pt


def test_interrupted_train_says_to_resume_with_the_flag(tmp_path, capsys, monkeypatch):
    import tasks.cli.train as train_command

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(train_command, "make_sim_world", interrupted)
    assert main(["train", "--preset", "waldo", "--out", str(tmp_path / "x"), "--steps", "3"]) == 130
    assert "--resume" in capsys.readouterr().err


def test_ship_copies_weights_and_record_and_enforces_the_size_limit(tmp_path):
    from tasks.cli.train import _ship
    from waldo.errors import WeightsError

    src = tmp_path / "final.pt"
    src.write_bytes(b"w" * 1000)
    src.with_suffix(".json").write_text('{"steps": 3}')
    (tmp_path / "curves.csv").write_text("step,loss\n0,1.0\n")
    target = _ship(src, "waldo", tmp_path / "weights" / "waldo.pt")
    assert target.read_bytes() == src.read_bytes()
    assert json.loads(target.with_suffix(".json").read_text()) == {"steps": 3}
    assert (tmp_path / "weights" / "waldo_curves.csv").read_text().startswith("step,loss")
    assert not (tmp_path / "weights" / "waldo_curves.png").exists()  # the run had none
    big = tmp_path / "big.pt"
    with big.open("wb") as f:
        f.truncate(51_000_000)  # sparse file: 51 MB without writing them
    with pytest.raises(WeightsError, match="50 MB"):
        _ship(big, "waldo", tmp_path / "weights" / "x.pt")


def test_train_needs_preset_and_out_unless_it_diagnoses(tmp_path, capsys):
    assert main(["train", "--out", str(tmp_path / "x")]) == 2
    assert "--preset and --out" in capsys.readouterr().err
    assert main(["train", "--diagnose", str(tmp_path / "w.pt"), "--ship"]) == 2
    assert "drop --ship" in capsys.readouterr().err
    assert main(["train", "--diagnose", str(tmp_path / "a.pt"), str(tmp_path / "b.pt"), "--out", str(tmp_path / "d.json")]) == 2
    assert "drop --out" in capsys.readouterr().err
    assert main(["train", "--diagnose", str(tmp_path / "missing.pt")]) == 2
    assert "missing.pt does not exist" in capsys.readouterr().err


@pytest.mark.slow  # two set builds on simulated scenes (10-60 s each with the machine's load)
def test_diagnose_recomputes_the_run_records_last_diagnostics(tmp_path, capsys):
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(config_to_dict(tiny_config("waldo"))))
    out = tmp_path / "run"
    world = ["--objects", "bbq_sauce", "--procedural", "1", "--width", "160", "--height", "120",
             "--cache-dir", str(tmp_path / "cache"), "--no-progress", "--validation-size", "1", "--threads", "1"]
    argv = ["train", "--preset", "waldo", "--config", str(config), "--out", str(out), "--steps", "1", "--batch", "1",
            "--workers", "0", "--template-pairs", "1", "--validate-every", "0", *world]
    assert main(argv) == 0
    record = json.loads((out / "run.json").read_text())["validation"]
    # the command line's template pairs differ from the run's: the record's data settings win
    assert main(["train", "--diagnose", str(out / "final.pt"), "--template-pairs", "3", *world]) == 0
    report = json.loads((out / "final.diagnostics.json").read_text())
    assert report["preset"] == "waldo" and report["step"] == 1 and report["data"]["n_template_pairs"] == 1
    assert report["prior_recipe"]["prior_registration"] == "fpfh-icp"
    for name in ("seen", "unseen"):
        for key in ("coarse_corr_acc_no_prior", "coarse_corr_acc_prior", "coarse_corr_acc_prior_only", "coarse_occ_auc"):
            assert report["validation"][name][key] == pytest.approx(record[name][key], nan_ok=True), (name, key)
    assert "final.diagnostics.json" in capsys.readouterr().out
