"""Clear errors for the small input mistakes of issues 13 and 33, through the CLI."""

import errno
import os

import pytest

from tasks.cli import main
from tests.tasks.cli.test_estimate_reliability import _write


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


# ---------------------------------------------------------------------------------------------
# Filesystem failures (issue 33): named in one line before any work where they can be foreseen,
# at the CLI boundary otherwise; results written before stay whole. Root-proof: no chmod.


class _FullDisk:
    """A file whose every write fails with ``code`` (a full disk, a read-only mount...) when its
    name holds ``victim``; other files are written as usual."""

    code = errno.ENOSPC
    victim = "r.csv"

    def __init__(self, path, *args, **kwargs):
        self._fails = self.victim in str(path)
        self._fh = open(path, *args, **kwargs)

    def write(self, data):
        if self._fails:
            raise OSError(self.code, os.strerror(self.code))
        return self._fh.write(data)

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self._fh.close()

    def __getattr__(self, name):
        return getattr(self._fh, name)


@pytest.mark.parametrize(
    ("code", "fix"),
    [(errno.ENOSPC, "free space on that disk"), (errno.EROFS, "the file system is read-only"), (errno.EACCES, "fix its permissions")],
)
def test_a_failing_write_is_one_line_and_keeps_the_earlier_results(tmp_path, monkeypatch, capsys, code, fix):
    import atomic_files

    dataset = _write(tmp_path / "bop", images=1)
    out = tmp_path / "r.csv"
    out.write_text("precious\n")
    monkeypatch.setattr(atomic_files, "open", type("Full", (_FullDisk,), {"code": code}), raising=False)
    argv = ["estimate", "--dataset", str(dataset), "--method", "examples.my_estimator:CentroidEstimator",
            "--template-cache", str(tmp_path / "cache"), "--out", str(out), "--overwrite", "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"waldo-bench estimate: error: {out}: {os.strerror(code)}; {fix}" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert out.read_text() == "precious\n" and not list(tmp_path.glob(".*.tmp"))


def test_an_overlong_output_name_is_refused_before_any_work(tmp_path, capsys):
    dataset = _write(tmp_path / "bop", images=1)
    for name in ("r" * 300 + ".csv", "r" * 236 + ".csv"):  # too long; fits, but not with .config.json and a temp name
        argv = ["estimate", "--dataset", str(dataset), "--method", "examples.my_estimator:CentroidEstimator",
                "--template-cache", str(tmp_path / "cache"), "--out", str(tmp_path / name), "--no-progress"]
        assert main(argv) == 2
        assert "choose a shorter name" in capsys.readouterr().err
    assert not (tmp_path / "cache").exists()  # refused before the templates were rendered
    code = main(["scenes", "--out", str(tmp_path / ("d" * 300) / "ds"), "--deciles", "all", "--count", "1", "--no-progress"])
    assert code == 2 and "has 300 bytes" in capsys.readouterr().err


def test_an_unwritable_scenes_folder_is_refused_before_any_work(tmp_path, monkeypatch, capsys):
    import tasks.sweep.outputs

    monkeypatch.setattr(tasks.sweep.outputs.os, "access", lambda path, mode: False)  # root ignores chmod
    assert main(["scenes", "--out", str(tmp_path / "ds"), "--deciles", "all", "--count", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"--out {tmp_path / 'ds'} cannot be created: {tmp_path} is not writable" in err


def test_a_cache_variable_pointing_at_a_file_is_named(tmp_path, monkeypatch, capsys):
    blocker = tmp_path / "cache_file"
    blocker.write_text("x")
    monkeypatch.setenv("WALDO_BENCH_CACHE", str(blocker))
    assert main(["scenes", "--out", str(tmp_path / "ds"), "--deciles", "all", "--count", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"WALDO_BENCH_CACHE={blocker} is a file, not a folder; point WALDO_BENCH_CACHE at a writable folder" in err
    dataset = _write(tmp_path / "bop", images=1)
    code = main(["estimate", "--dataset", str(dataset), "--method", "examples.my_estimator:CentroidEstimator",
                 "--out", str(tmp_path / "r.csv"), "--no-progress"])
    assert code == 2 and f"WALDO_BENCH_CACHE={blocker} (cache folder {blocker / 'templates'})" in capsys.readouterr().err
    assert blocker.read_text() == "x" and not (tmp_path / "ds").exists() and not (tmp_path / "r.csv").exists()


@pytest.mark.parametrize("command", ["estimate", "detect"])
def test_a_template_cache_that_is_a_file_is_named(tmp_path, capsys, command):
    dataset = _write(tmp_path / "bop", images=1)
    blocker = tmp_path / "cache_file"
    blocker.write_text("x")
    argv = [command, "--dataset", str(dataset), "--template-cache", str(blocker), "--out", str(tmp_path / "out.json"),
            "--no-progress"]
    if command == "estimate":
        argv += ["--method", "examples.my_estimator:CentroidEstimator"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"--template-cache {blocker / 'templates'} lies under {blocker}, which is a file" in err
    assert "pass a writable folder as --template-cache" in err and blocker.read_text() == "x"
