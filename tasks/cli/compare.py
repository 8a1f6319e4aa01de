"""``waldo-bench compare``: methods against a reference method over sweep folders (the methods table).

    waldo-bench compare --runs runs/methods_s2026 runs/methods_s2027 \\
        --methods fpfh-icp,fpfh-icp+verify,waldo-nonet,waldo-noprior,waldo,sam6d --out results/methods/

Per method, over every folder's base cell: UAR, AR, UAR over the five lowest visibility deciles,
the number of targets and the median latency per instance; for ``--reference`` (default
``waldo``) against every other method: the paired difference on the same instances (records
matched by folder + instance key), overall and over the five lowest deciles, each with its 95 %
stratified bootstrap interval ("tie" when it contains 0), and the latency ratio (reference median
/ row median). Writes ``methods.json`` and ``methods.md`` (protocol first) under ``--out``
(``tasks.sweep.compare``). Reads records only: nothing is estimated again.

With ``--picks``, the folders are sweeps of one plan with different ``--grasp-planner``s, and the
output is ``picks.json`` / ``picks.md``: every planner's pick success per visibility decile beside
the oracle, and paired differences against the first folder's planner (``tasks.sweep.picks``).

With ``--losses``, the folders are sensor sweeps (several levels of depth noise, mask noise or
mask source on the same scenes), and the output is ``losses.json`` / ``losses.md``: per method,
what each single-factor condition costs against the base cell on the same scenes, and the
reference's loss minus every other method's, each with its 95 % stratified bootstrap interval
(``tasks.sweep.losses``).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``compare`` subcommand."""
    parser = subparsers.add_parser(
        "compare", help="methods against a reference over sweep folders: paired differences, latency (methods table)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--runs", nargs="+", required=True, type=Path, metavar="DIR", help="sweep folders (waldo-bench sweep --out)")
    parser.add_argument("--methods", help="comma-separated methods, in the table's order (records' method names)")
    parser.add_argument(
        "--picks", action="store_true",
        help="compare grasp planners instead: --runs are sweeps of the same plan, one per --grasp-planner; "
        "writes picks.json and picks.md (pick success per visibility decile beside the oracle, paired differences)",
    )
    parser.add_argument(
        "--losses", action="store_true",
        help="sensor sweeps: what each condition (depth noise, mask noise, detector masks) costs each method on the "
        "same scenes, and the reference's loss minus each other method's; writes losses.json and losses.md",
    )
    parser.add_argument(
        "--best-of", default="", metavar="A,B",
        help="with --losses: add the per-scene best of these methods (by the ground truth) as a row, e.g. "
        "waldo-nonet,waldo-noprior (waldo's two halves: what its ranking gives away)",
    )
    parser.add_argument("--reference", default="waldo", help="the method every other is compared with (default waldo)")
    parser.add_argument("--out", required=True, type=Path, help="folder for methods.json and methods.md")
    parser.add_argument("--note", default="", help="a line added to the table's protocol")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``waldo-bench compare``."""
    from tasks.errors import TasksError
    from tasks.sweep.compare import compare_methods, methods_markdown, write_comparison

    command = "waldo-bench " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else ""
    if args.picks:
        from tasks.sweep.picks import compare_picks, picks_markdown, write_picks

        if args.losses:
            raise TasksError("--picks and --losses are two different comparisons; pass one")
        picks = compare_picks(args.runs, seed=args.seed)
        json_path, md_path = write_picks(args.out, picks, command=command)
        print(picks_markdown(picks))
        print(f"written: {json_path}, {md_path}")
        return 0
    if not args.methods:
        raise TasksError("--methods is needed (e.g. --methods fpfh-icp,waldo), unless --picks compares grasp planners")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if not methods or len(set(methods)) != len(methods):
        raise TasksError(f"--methods {args.methods!r}: name each method once, e.g. --methods fpfh-icp,waldo")
    if args.losses:
        from tasks.sweep.losses import compare_losses, losses_markdown, write_losses

        best_of = [m.strip() for m in args.best_of.split(",") if m.strip()]
        result = compare_losses(args.runs, methods, reference=args.reference, seed=args.seed, best_of=best_of)
        json_path, md_path = write_losses(result, args.out, note=args.note, command=command)
        print(losses_markdown(result, args.note))
        print(f"written: {json_path}, {md_path}")
        return 0
    if args.best_of:
        raise TasksError("--best-of belongs to --losses; pass --losses too")
    comparison = compare_methods(args.runs, methods, reference=args.reference, seed=args.seed)
    json_path, md_path = write_comparison(args.out, comparison, note=args.note, command=command)
    print(methods_markdown(comparison, args.note))
    print(f"written: {json_path}, {md_path}")
    return 0
