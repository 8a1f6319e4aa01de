"""Options shared by the benchmarks that time estimators (``estimator`` and ``methods``), and the
``python -m bench.NAME`` entry every benchmark module keeps."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import NoReturn

__all__ = ["add_estimator_options", "check_threads", "run_as_script"]


def add_estimator_options(parser: argparse.ArgumentParser, methods_help: str) -> None:
    """``--methods``, ``--threads``, ``--seed``, ``--weights``, ``--out`` and ``--no-progress``."""
    parser.add_argument("--methods", default="waldo,sam6d", help=methods_help)
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--weights", action="append", default=[], metavar="METHOD=PATH", help="checkpoint per method")
    parser.add_argument("--out", type=Path, default=None, help="also write the results as JSON")
    parser.add_argument("--no-progress", action="store_true")


def check_threads(threads: int) -> None:
    """Refuse ``--threads`` below 1 before any work: ``torch.set_num_threads(0)`` raises a bare
    ``RuntimeError`` deep in a worker."""
    from tasks.errors import TasksError

    if threads < 1:
        raise TasksError(f"--threads {threads}: torch needs at least one thread; pass --threads 1 or more (default 2)")


def run_as_script(name: str) -> NoReturn:
    """``python -m bench.NAME [options]``: exactly ``waldo-bench bench NAME [options]`` (the same
    parser, environment defaults and error handling), so older notes that run the module still work."""
    from tasks.cli import main

    raise SystemExit(main(["bench", name, *sys.argv[1:]]))
