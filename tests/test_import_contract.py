"""The one-way import rule, read from the source (every import statement, at any depth): waldo never
imports the simulator or the harness (so it runs on a real camera's frames), sim_scenes never
imports torch, waldo or the harness, atomic_files (the atomic writers all three share) imports none
of them, and only the console entry point imports the CLI."""

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FORBIDDEN = {
    "atomic_files": ("sim_scenes", "waldo", "tasks", "torch", "mujoco"),
    "waldo": ("sim_scenes", "mujoco", "tasks"),
    "sim_scenes": ("torch", "waldo", "tasks"),
}


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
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


def test_only_the_entry_point_imports_the_cli():
    users = []
    for package in ("sim_scenes", "waldo", "tasks", "examples"):
        for path in sorted((ROOT / package).rglob("*.py")):
            if path == ROOT / "tasks" / "cli.py":
                continue
            users += [f"{path.relative_to(ROOT)}:{line}" for line, name in _imports(path) if name == "tasks.cli"]
    assert users == []


def test_the_check_finds_a_forbidden_import(tmp_path, monkeypatch):
    (tmp_path / "waldo").mkdir()
    (tmp_path / "waldo" / "bad.py").write_text("def f():\n    from sim_scenes.scene import SceneGenerator\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert _violations("waldo", FORBIDDEN["waldo"]) == ["waldo/bad.py:2 imports sim_scenes.scene"]
