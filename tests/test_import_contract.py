"""The one-way import rule, read from the source (every import statement, at any depth): waldo never
imports the simulator or the harness (so it runs on a real camera's frames), sim_scenes never
imports torch, waldo or the harness, atomic_files (the atomic writers all three share) imports none
of them, the harness never imports the benchmarks, and only the entry points import the CLI."""

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FORBIDDEN = {
    "atomic_files": ("sim_scenes", "waldo", "tasks", "bench", "torch", "mujoco"),
    "waldo": ("sim_scenes", "mujoco", "tasks", "bench"),
    "sim_scenes": ("torch", "waldo", "tasks", "bench"),
    "tasks": ("bench",),  # `waldo-bench bench` finds the benchmark modules by name (tasks/cli/bench.py)
}

#: the entry points: the console script's package and the ``python -m bench.NAME`` entry
CLI_ENTRY_POINTS = ("tasks/cli", "bench/options.py")
#: the only modules at the top of tasks/; everything else lives in a folder per job
TASKS_TOP_LEVEL = {"__init__.py", "errors.py", "methods.py", "plugins.py"}


def _imports(path: Path, imported_names: bool = False) -> list[tuple[int, str]]:
    """(line, module) of every import; with ``imported_names`` also ``module.name`` of each
    ``from module import name`` (``from tasks import cli`` imports ``tasks.cli``)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
            if imported_names:
                found += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return found


def _violations(package: str, forbidden: tuple[str, ...]) -> list[str]:
    out = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for line, name in _imports(path):
            if name.split(".")[0] in forbidden:
                out.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    return out


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_the_packages_import_one_way(package):
    assert _violations(package, FORBIDDEN[package]) == []


def test_the_packages_write_through_the_shared_atomic_writers():
    users = {
        package: any(name.split(".")[0] == "atomic_files" for path in (ROOT / package).rglob("*.py") for _, name in _imports(path))
        for package in ("sim_scenes", "waldo", "tasks")
    }
    assert users == {"sim_scenes": True, "waldo": True, "tasks": True}
    assert not (ROOT / "waldo" / "atomic.py").exists() and not (ROOT / "sim_scenes" / "atomic.py").exists()


def _cli_users(root: Path) -> list[str]:
    users = []
    for package in ("sim_scenes", "waldo", "tasks", "bench", "examples"):
        for path in sorted((root / package).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            if rel.startswith(CLI_ENTRY_POINTS):
                continue
            users += [f"{rel}:{line} imports {name}" for line, name in _imports(path, imported_names=True)
                      if name == "tasks.cli" or name.startswith("tasks.cli.")]
    return sorted(set(users))


def test_only_the_entry_points_import_the_cli():
    assert _cli_users(ROOT) == []


def test_the_cli_check_finds_an_import_of_a_command(tmp_path):
    (tmp_path / "tasks" / "sweep").mkdir(parents=True)
    (tmp_path / "tasks" / "sweep" / "bad.py").write_text("from tasks.cli.scenes import register\nfrom tasks import cli\n")
    assert _cli_users(tmp_path) == [
        "tasks/sweep/bad.py:1 imports tasks.cli.scenes", "tasks/sweep/bad.py:1 imports tasks.cli.scenes.register",
        "tasks/sweep/bad.py:2 imports tasks.cli",
    ]


def test_tasks_top_level_holds_only_the_shared_modules():
    modules = {p.name for p in (ROOT / "tasks").glob("*.py")}
    assert modules <= TASKS_TOP_LEVEL, f"modules outside a job folder: {sorted(modules - TASKS_TOP_LEVEL)}"


def test_the_check_finds_a_forbidden_import(tmp_path, monkeypatch):
    (tmp_path / "waldo").mkdir()
    (tmp_path / "waldo" / "bad.py").write_text("def f():\n    from sim_scenes.scene import SceneGenerator\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert _violations("waldo", FORBIDDEN["waldo"]) == ["waldo/bad.py:2 imports sim_scenes.scene"]
