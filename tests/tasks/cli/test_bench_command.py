"""``waldo-bench bench``: bad options are refused up front, through the CLI."""

import pytest

from tasks.cli import main


@pytest.mark.parametrize("extra", [[], ["--dataset", "no-such-dataset"]])
@pytest.mark.parametrize("threads", ["0", "-2"])
def test_threads_below_one_are_refused(tmp_path, capsys, threads, extra):
    out = tmp_path / "bench.json"
    code = main(["bench", "--threads", threads, "--instances", "1", "--out", str(out), "--md", str(tmp_path / "b.md"),
                 "--no-progress", *extra])
    assert code == 2
    err = capsys.readouterr().err
    assert f"--threads {threads}: torch needs at least one thread; pass --threads 1 or more" in err
    assert "Traceback" not in err and "RuntimeError" not in err
    assert not out.exists() and not (tmp_path / "b.md").exists()
