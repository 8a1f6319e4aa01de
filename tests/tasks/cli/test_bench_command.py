"""``waldo-bench bench NAME``: one subcommand per benchmark module; bad options are refused up front."""

import pytest

from bench import BENCHMARKS
from tasks.cli import main


def test_bench_help_lists_all_eight_and_each_help_exits_0(capsys):
    assert BENCHMARKS == ("estimator", "methods", "scenes", "scoring", "envs", "sweep", "detect", "train")
    with pytest.raises(SystemExit) as exit_info:
        main(["bench", "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert [name for name in BENCHMARKS if f"\n    {name}" not in out] == []
    for name in BENCHMARKS:
        with pytest.raises(SystemExit) as exit_info:
            main(["bench", name, "--help"])
        assert exit_info.value.code == 0, name
        assert f"usage: waldo-bench bench {name}" in capsys.readouterr().out


def test_bench_without_a_name_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["bench"])
    assert exit_info.value.code == 2
    assert "BENCHMARK" in capsys.readouterr().err


@pytest.mark.parametrize(("name", "extra"), [("estimator", ["--instances", "1"]), ("methods", ["--dataset", "no-such-dataset"])])
@pytest.mark.parametrize("threads", ["0", "-2"])
def test_threads_below_one_are_refused(tmp_path, capsys, threads, name, extra):
    out = tmp_path / "bench.json"
    more = ["--md", str(tmp_path / "b.md")] if name == "methods" else []
    code = main(["bench", name, "--threads", threads, "--out", str(out), "--no-progress", *more, *extra])
    assert code == 2
    err = capsys.readouterr().err
    assert f"--threads {threads}: torch needs at least one thread; pass --threads 1 or more" in err
    assert "Traceback" not in err and "RuntimeError" not in err
    assert not out.exists() and not (tmp_path / "b.md").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["estimator", "--methods", "fpfh-icp"], "times the presets waldo and sam6d"),
        (["estimator", "--instances", "0"], "--instances 0"),
        (["scenes", "--scenes", "0"], "time at least 1 scene"),
        (["scoring", "--instances", "0"], "--instances 0"),
        (["envs", "--episodes", "0"], "--episodes 0"),
        (["sweep", "levels", "--levels", "1"], "--levels 1"),
        (["sweep", "executors", "--per-decile", "0"], "--per-decile 0"),
        (["detect", "--dataset", "d", "--per-decile", "0"], "--per-decile 0"),
        (["train", "--recipes", "frozen-b8,nope"], "unknown ['nope']"),
        (["train", "--threads", "0"], "every thread count must be >= 1"),
        (["train", "--threads", "two"], "pass comma-separated thread counts"),
        (["train", "--recipes", "frozen-b8-echo4", "--steps", "6"], "not a multiple of the echo"),
        (["train", "--steps", "0"], "must be >= 1"),
    ],
)
def test_bad_counts_are_refused_before_any_work(argv, message, capsys):
    assert main(["bench", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
