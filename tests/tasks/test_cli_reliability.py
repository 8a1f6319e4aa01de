"""Clear errors for the small input mistakes of issue 13, through the CLI."""

from tasks.cli import main
from tests.tasks.test_estimate_reliability import _write


def test_scenes_out_pointing_at_a_file(tmp_path, capsys):
    target = tmp_path / "taken"
    target.write_text("x")
    assert main(["scenes", "--out", str(target), "--deciles", "all", "--count", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "is a file" in err and "Traceback" not in err and target.read_text() == "x"


def test_estimator_config_that_is_not_a_mapping(tmp_path, capsys):
    dataset = _write(tmp_path / "bop", images=1)
    config = tmp_path / "cfg.yaml"
    config.write_text("- just\n- a list\n")
    code = main(["estimate", "--dataset", str(dataset), "--method", "sam6d", "--config", str(config),
                 "--weights", "random", "--out", str(tmp_path / "r.csv"), "--no-progress"])
    assert code == 2
    assert "must hold a mapping" in capsys.readouterr().err


def test_no_progress_hides_the_template_bar(tmp_path, capsys):
    dataset = _write(tmp_path / "bop", images=1)
    code = main(["estimate", "--dataset", str(dataset), "--method", "examples.my_estimator:CentroidEstimator",
                 "--template-cache", str(tmp_path / "cache"), "--out", str(tmp_path / "r.csv"), "--no-progress"])
    assert code == 0
    assert "rendering templates" not in capsys.readouterr().err
    assert list((tmp_path / "cache" / "templates").glob("*.npz"))  # the templates were rendered
