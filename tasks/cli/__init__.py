"""The ``waldo-bench`` console entry: thin subcommands that parse, build a config, call a library.

Each subcommand lives in ``tasks/cli/<name>.py`` and exposes ``register(subparsers)``;
heavy imports (torch, mujoco) happen inside the handlers so ``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import sys

__all__ = ["main", "COMMANDS"]

#: Subcommand name -> module under tasks.cli. A module missing here is simply not offered.
COMMANDS: tuple[str, ...] = (
    "scenes", "detect", "estimate", "score", "train", "sweep", "compare", "bench", "ablate", "declutter",
)


#: errno of a failed write -> the fix; such an OSError is reported in one line naming the path.
_WRITE_ERRORS: dict[int, str] = {
    errno.ENOSPC: "free space on that disk or write elsewhere",
    errno.EDQUOT: "free space within your disk quota or write elsewhere",
    errno.ENAMETOOLONG: "choose a shorter name (file systems allow 255 bytes per name, and writes add a temporary suffix)",
    errno.EACCES: "fix its permissions or choose a location you can write to",
    errno.EPERM: "fix its permissions or choose a location you can write to",
    errno.EROFS: "the file system is read-only: choose another location",
}


def _write_error_message(exc: OSError) -> str | None:
    """One line for a write that the file system refused (full disk, overlong name, no permission)."""
    fix = _WRITE_ERRORS.get(exc.errno) if exc.errno is not None else None
    if fix is None:
        return None
    where = f"{exc.filename}" if exc.filename else "a file operation"
    return f"{where}: {exc.strerror}; {fix} (outputs completed before it are kept)"


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="waldo-bench",
        description="Simulation benchmark for unseen-object 6D pose estimation under controlled occlusion.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"tasks.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"tasks.cli.{name}":
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``waldo-bench``; returns the process exit code (2 for a user error)."""
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede `import mujoco`
    # Spinning OpenMP workers collapse under CPU contention (a 2-thread estimate went from 0.56 s to
    # 7.5 s on a busy 2-core machine); passive waiting costs nothing on idle cores. Before torch loads.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    parser = _build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # what was typed, for run records
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    quiet_before = os.environ.get("WALDO_BENCH_NO_PROGRESS")
    if getattr(args, "no_progress", False):
        # every bar, including those deep in the libraries ("render model", "rendering templates")
        # and in spawned workers, which inherit the environment; restored when the command ends
        os.environ["WALDO_BENCH_NO_PROGRESS"] = "1"
    from sim_scenes.errors import SimScenesError
    from waldo.errors import WaldoError

    user_errors: tuple[type[BaseException], ...] = (SimScenesError, WaldoError, FileNotFoundError)
    try:
        from tasks.errors import TasksError

        user_errors = (*user_errors, TasksError)
    except ImportError:
        pass
    try:
        return int(args.handler(args) or 0)
    except user_errors as exc:
        print(f"waldo-bench {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        message = _write_error_message(exc)
        if message is None:
            raise
        print(f"waldo-bench {args.command}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # train resumes only when asked (--resume); the other commands resume by rerunning as they were
        how = "rerun the same command with --resume to continue" if args.command == "train" else "rerun the same command to resume"
        print(f"waldo-bench {args.command}: interrupted; completed outputs are kept, {how}", file=sys.stderr)
        return 130
    finally:
        if quiet_before is None:
            os.environ.pop("WALDO_BENCH_NO_PROGRESS", None)
        else:
            os.environ["WALDO_BENCH_NO_PROGRESS"] = quiet_before


if __name__ == "__main__":
    sys.exit(main())
