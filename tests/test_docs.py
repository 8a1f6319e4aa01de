"""The documentation stays true and for users: what the README names runs, and no tracked file
tells the project's history by development round (git history does; docs/design-decisions.md
keeps the conclusions)."""

from __future__ import annotations

import argparse
import contextlib
import fnmatch
import importlib.util
import io
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

import tasks.cli.bench
from bench import BENCHMARKS
from tasks.cli import COMMANDS, main

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
README_MAX_LINES = 300

#: The word for development rounds, as a whole word, any case.
WORD = "ses" + "sion"  # spelt in two parts so that this file passes its own check
ROUND_WORD = re.compile(rf"\b{WORD}s?\b", re.IGNORECASE)
#: Real uses of the word that are not history (pytest's fixture scope).
REAL_USES = re.compile(rf"""scope=["']{WORD}["']""")
#: Files allowed to hold the word, each with its reason. Keep this list short.
ALLOWED = {
    # weights records: the same metadata is embedded in the .pt beside them; they change only
    # when the weights are retrained and shipped again
    "waldo/weights/*.json": "weights records",
}
#: Never scanned: the lock file and folders that are not the project's text.
SKIPPED = ("uv.lock",)
SKIPPED_DIRS = {".git", ".venv", "runs", "__pycache__", "node_modules", ".pytest_cache", ".ruff_cache"}


def _tracked_files() -> list[Path]:
    """Every tracked file (``git ls-files``); without git, the tree minus venv, git and runs."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
        names = [n for n in out.decode().split("\0") if n]
    except (OSError, subprocess.CalledProcessError):
        names = [
            str(p.relative_to(ROOT))
            for p in ROOT.rglob("*")
            if p.is_file() and not SKIPPED_DIRS.intersection(p.relative_to(ROOT).parts)
        ]
    return [ROOT / n for n in sorted(names) if n not in SKIPPED and (ROOT / n).is_file()]


def _text(path: Path) -> str | None:
    """The file's text, or None for a binary (a NUL byte, or not UTF-8)."""
    data = path.read_bytes()
    if b"\0" in data:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def _allowed(rel: str) -> bool:
    return any(fnmatch.fnmatch(rel, pattern) for pattern in ALLOWED)


def round_word_hits(files: list[Path], root: Path = ROOT) -> list[str]:
    """``path:line: text`` for every line that uses the development-round word."""
    hits = []
    for path in files:
        rel = path.relative_to(root).as_posix()
        if _allowed(rel):
            continue
        text = _text(path)
        if text is None:
            continue
        for number, line in enumerate(text.splitlines(), 1):
            if ROUND_WORD.search(REAL_USES.sub("", line)):
                hits.append(f"{rel}:{number}: {line.strip()[:120]}")
    return hits


def test_no_tracked_file_tells_history_by_development_round():
    hits = round_word_hits(_tracked_files())
    assert not hits, (
        "describe the code as it is, in the project's terms ('the 3,350-step networks', 'before the "
        "symmetry fix', 'an earlier version'), not by development round:\n" + "\n".join(hits)
    )


def test_the_round_word_check_finds_the_word_and_spares_real_uses(tmp_path):
    (tmp_path / "notes.md").write_text(f"ok\nThe Twelfth {WORD.title()}'s draw\nsub{WORD}s\n")
    (tmp_path / "conftest.py").write_text(f'@pytest.fixture(scope="{WORD}")\n')
    (tmp_path / "blob.bin").write_bytes(WORD.encode() + b"\0")
    assert round_word_hits(sorted(tmp_path.iterdir()), tmp_path) == [f"notes.md:2: The Twelfth {WORD.title()}'s draw"]


#: Only shipped network weights may be large; data, curves and records stay small.
LARGE_FILE_BYTES = 1_000_000
LARGE_FILES_ALLOWED = "waldo/weights/*"


def test_no_large_tracked_file_outside_the_weights():
    large = [
        f"{p.relative_to(ROOT).as_posix()} ({p.stat().st_size / 1e6:.1f} MB)"
        for p in _tracked_files()
        if p.stat().st_size > LARGE_FILE_BYTES and not fnmatch.fnmatch(p.relative_to(ROOT).as_posix(), LARGE_FILES_ALLOWED)
    ]
    assert not large, "tracked files over 1 MB outside waldo/weights/ (keep data in runs/ or the cache):\n" + "\n".join(large)


def test_readme_is_short():
    lines = README.read_text().splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines: move sections into docs/ (at most {README_MAX_LINES})"


def _readme_subcommands() -> set[str]:
    return set(re.findall(r"waldo-bench ([a-z][a-z-]*)", README.read_text()))


def test_every_subcommand_the_readme_names_exists():
    missing = _readme_subcommands() - set(COMMANDS)
    assert not missing, f"README.md names waldo-bench subcommands that tasks.cli does not offer: {sorted(missing)}"


def test_every_module_and_script_the_readme_names_exists():
    text = README.read_text()
    modules = re.findall(r"python -m ([\w.]+)", text)
    scripts = re.findall(r"bash (scripts/[\w./-]+\.sh)", text)
    assert scripts
    assert [m for m in modules if importlib.util.find_spec(m) is None] == []
    assert [s for s in scripts if not (ROOT / s).is_file()] == []


@pytest.mark.parametrize("command", [*COMMANDS, *(f"bench {name}" for name in BENCHMARKS)])
def test_subcommand_help_runs(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([*command.split(), "--help"])
    assert exit_info.value.code == 0
    assert f"waldo-bench {command}" in capsys.readouterr().out


#: Files whose benchmark commands must run as written (docs/CHANGELOG.md tells history).
BENCH_DOCS = ("README.md", "CONTRIBUTING.md", "docs/*.md", "results/*.md", "results/*/*.md", "waldo/*.md",
              "waldo/*/*.md", "bench/*.md", "bench/*/*.md", "scripts/*.sh")
#: A benchmark command (``$wb`` is scripts/results.sh's name for the venv's waldo-bench), up to a comment.
BENCH_COMMAND = re.compile(r"(?:waldo-bench|\$wb) bench\b([^`#\n]*)")
#: A placeholder such as ``DIR`` or ``N``: parsed as a value that every option takes.
PLACEHOLDER = re.compile(r"^[A-Z][A-Z_]*$")


def _documented_bench_commands() -> list[tuple[str, str]]:
    """(file, text after ``bench``) of every benchmark command in BENCH_DOCS; an inline code span
    may wrap over lines, a fenced block's lines are commands of their own."""
    found = []
    for pattern in BENCH_DOCS:
        for path in sorted(ROOT.glob(pattern)):
            rel = path.relative_to(ROOT).as_posix()
            if rel == "docs/CHANGELOG.md":
                continue
            text = path.read_text()
            if path.suffix == ".md":
                blocks = re.findall(r"```.*?```", text, re.S)
                rest = re.sub(r"```.*?```", "", text, flags=re.S)
                spans = [m.replace("\n", " ") for m in re.findall(r"`([^`]+)`", rest)]
                text = "\n".join([*blocks, *spans])
            found += [(rel, m.group(1).strip()) for m in BENCH_COMMAND.finditer(text.replace("\\\n", " "))]
    return found


def test_every_documented_benchmark_command_parses():
    parser = argparse.ArgumentParser(prog="waldo-bench")
    tasks.cli.bench.register(parser.add_subparsers(dest="command"))
    commands = _documented_bench_commands()
    assert len(commands) >= len(BENCHMARKS)
    bad = []
    for rel, rest in commands:
        tokens = shlex.split(rest.replace("\\|", "|"))
        if not tokens or tokens[0] in ("--help", "-h", "NAME"):
            continue
        if tokens[0] not in BENCHMARKS:
            bad.append(f"{rel}: waldo-bench bench {rest}: {tokens[0]!r} is not one of {BENCHMARKS}")
            continue
        if any(c in rest for c in "[|") or "..." in rest:
            continue  # a usage line with alternatives: the name is checked, not the options
        argv = ["bench", *("1" if PLACEHOLDER.match(t) else t for t in tokens)]
        with contextlib.redirect_stderr(io.StringIO()) as err, contextlib.suppress(SystemExit):
            parser.parse_args(argv)
        if err.getvalue():
            bad.append(f"{rel}: waldo-bench bench {rest}: {err.getvalue().strip().splitlines()[-1]}")
    assert not bad, "documented benchmark commands that waldo-bench bench refuses:\n" + "\n".join(bad)


def test_every_documented_benchmark_module_exists():
    modules = set()
    for pattern in BENCH_DOCS:
        for path in ROOT.glob(pattern):
            modules.update(re.findall(r"python3? -m (bench(?:\.[a-z_]+)*)\b(?!\.[A-Z])", path.read_text()))
    assert modules, "no python -m bench... command found"
    assert sorted(m for m in modules if importlib.util.find_spec(m) is None) == []


def test_bench_runs_from_outside_the_repository(tmp_path):
    """The installed ``waldo-bench`` script finds this project's ``bench`` package from any folder
    (dash, an open3d dependency, ships a top-level ``benchmarks`` package: the name ours avoids)."""
    code = "import sys; from tasks.cli import main; sys.exit(main(['bench', 'scoring', '--help']))"
    run = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "waldo-bench bench scoring" in run.stdout


@pytest.mark.slow
def test_readme_python_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks, "README.md has no ```python example"
    out = io.StringIO()
    start = time.perf_counter()
    with contextlib.redirect_stdout(out):
        exec(compile(blocks[0], "README.md example", "exec"), {"__name__": "readme_example"})
    elapsed_s = time.perf_counter() - start
    printed = out.getvalue()
    assert re.search(r"visib 0\.\d\d  MSSD [\d.]+ mm  correctness [01]\.\d\d", printed), printed
    assert elapsed_s < 120, f"the README example took {elapsed_s:.0f} s"
