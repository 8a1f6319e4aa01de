"""``waldo-bench ablate``: methods and the paper's ablations on one dataset (see ``tasks.evaluation.ablation``)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

__all__ = ["register"]


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("ablate", help="evaluate trained weights: methods, K, N, sampling, augmentation",
                              description=__doc__)
    p.add_argument("--dataset", type=Path, required=True, help="BOP dataset made by `waldo-bench scenes`")
    p.add_argument("--methods", default="waldo,sam6d,vit-ransac", help="methods evaluated on every image")
    p.add_argument("--no-ablations", action="store_true", help="methods only (plus any --variant)")
    p.add_argument(
        "--variant", action="append", default=[], metavar="NAME=METHOD[:FIELD=VALUE,...]",
        help="an extra variant on the ablation subset, e.g. 'K16 N1=waldo:pipeline.hypotheses=16,pipeline.refine_steps=1'",
    )
    p.add_argument("--ablation-per-decile", type=int, default=10, help="images per decile for the ablations")
    p.add_argument("--weights", action="append", default=[], metavar="METHOD=PATH", help="checkpoint per method")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("results/ablation.json"), help="JSON results (markdown beside)")
    p.add_argument(
        "--record", action="append", type=Path, default=[], metavar="JSON",
        help="also store the evaluation in this weights record (waldo/weights/<name>.json); repeatable",
    )
    p.add_argument(
        "--record-key", default="evaluation", choices=("evaluation", "selection", "selection_meshes"),
        help="where --record stores it: the evaluation, or a validation that chose the preset: 'selection' (seen "
        "objects) or 'selection_meshes' (untextured validation meshes); default evaluation",
    )
    p.add_argument("--dataset-note", default=None, help="how the dataset was made, for --record (default: its path)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    import shlex

    import torch

    from tasks.evaluation.ablation import (
        Variant,
        default_variants,
        markdown,
        parse_variant,
        record_evaluation,
        run_ablation,
        write_results,
    )
    from tasks.methods import parse_methods, parse_weights

    torch.set_num_threads(2)
    methods = tuple(parse_methods(args.methods))
    variants = [Variant(m, m) for m in methods] if args.no_ablations else default_variants(methods)
    variants += [parse_variant(v) for v in args.variant]
    weights: dict[str, str | None] = dict(parse_weights(args.weights))
    results = run_ablation(args.dataset, variants, weights, args.ablation_per_decile, args.seed, progress=not args.no_progress)
    parts = ["waldo-bench", "ablate", "--dataset", str(args.dataset), "--methods", ",".join(methods),
             "--ablation-per-decile", str(args.ablation_per_decile), "--seed", str(args.seed)]
    parts += [f"--weights={w}" for w in args.weights] + (["--no-ablations"] if args.no_ablations else [])
    parts += [f"--variant={v}" for v in args.variant]
    command = " ".join(shlex.quote(p) for p in parts)
    md = args.out.with_suffix(".md")
    write_results(results, args.out, md, command)
    print(markdown(results, command))
    print(f"written to {args.out} and {md}")
    for record in args.record:
        record_evaluation(record, results, command, args.dataset_note or str(args.dataset), key=args.record_key)
        print(f"evaluation stored in {record}")
    return 0
