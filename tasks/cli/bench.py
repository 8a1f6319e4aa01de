"""``waldo-bench bench NAME``: the project's benchmarks, one subcommand per module of ``benchmarks``.

    waldo-bench bench estimator [--methods waldo,sam6d] [--instances 20]   # per-stage latency, memory
    waldo-bench bench methods --dataset DIR [--methods A,B,...]            # every method side by side
    waldo-bench bench scenes [--scenes 20] [--hit-rate N]                  # scene generation speed
    waldo-bench bench scoring [--instances 1000]                           # pose-scoring speed
    waldo-bench bench envs [--oracle]                                      # environment speed, oracle picks
    waldo-bench bench sweep executors|memory|levels                        # sweep execution
    waldo-bench bench detect --dataset DIR                                 # detector speed per image

``waldo-bench bench NAME --help`` lists a benchmark's options. Each prints its numbers on this
machine; on a shared machine see CONTRIBUTING.md on timings.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

__all__ = ["register"]


def _project_benchmarks() -> ModuleType:
    """This project's ``benchmarks`` package, even where another distribution's shadows it.

    dash (a dependency of open3d) ships a top-level ``benchmarks`` package of its own, found
    before this one by the installed ``waldo-bench`` script (the editable install's finder comes
    after site-packages); ours sits beside ``tasks``, so it is loaded from there in its place.
    Renaming the package would remove the clash for good.
    """
    module = importlib.import_module("benchmarks")
    if hasattr(module, "BENCHMARKS"):
        return module
    root = Path(__file__).resolve().parents[2] / "benchmarks"
    spec = importlib.util.spec_from_file_location("benchmarks", root / "__init__.py", submodule_search_locations=[str(root)])
    if spec is None or spec.loader is None or not (root / "__init__.py").is_file():
        raise ImportError(f"the project's benchmarks package is not beside tasks ({root}); {module.__file__} is another one")
    for name in [n for n in sys.modules if n == "benchmarks" or n.startswith("benchmarks.")]:
        del sys.modules[name]
    module = importlib.util.module_from_spec(spec)
    sys.modules["benchmarks"] = module
    spec.loader.exec_module(module)
    return module


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``bench`` subcommand, with one subcommand per entry of ``benchmarks.BENCHMARKS``."""
    parser = subparsers.add_parser(
        "bench", help="benchmarks: estimator latency, methods side by side, scenes, scoring, envs, sweep, detector",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    benches = parser.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    for name in _project_benchmarks().BENCHMARKS:
        # each module imports its heavy dependencies inside run(), so building the parser stays fast
        module = importlib.import_module(f"benchmarks.{name}")
        doc = module.__doc__ or ""
        bench = benches.add_parser(
            name, help=doc.split("\n", 1)[0].rstrip("."), description=doc,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(bench)
        bench.set_defaults(handler=module.run)
