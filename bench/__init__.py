"""Benchmarks, one module per benchmark, all run through ``waldo-bench bench NAME [options]``.

Each module in ``BENCHMARKS`` exposes ``add_arguments(parser)`` (its options, next to its code)
and ``run(args) -> int``; ``tasks.cli.bench`` registers one subcommand per module, and each module
also runs as ``python -m bench.NAME`` through the same parser (``bench.options``). Module-level
imports stay light (no torch, trimesh, scipy or mujoco) so ``waldo-bench --help`` stays fast; the
heavy ones happen inside the functions that need them.
"""

__all__ = ["BENCHMARKS"]

#: ``waldo-bench bench`` subcommand names, each a module of this package, in the order ``--help`` lists them.
BENCHMARKS: tuple[str, ...] = ("estimator", "methods", "scenes", "scoring", "envs", "sweep", "detect", "train")
