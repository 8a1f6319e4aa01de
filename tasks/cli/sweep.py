"""``waldo-bench sweep``: the project's main job (see ``tasks.sweep``)."""

from __future__ import annotations

import argparse
from typing import Any

__all__ = ["register"]


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "sweep",
        help="sweep occlusion deciles: scenes x methods -> AR/UAR per decile, picks, tables, plots, rerun",
        description="Generate scenes per visibility decile, run each method, score AR / UAR per decile, "
        "optionally pick with the simulated gripper, and write records, tables, plots and a rerun recording. "
        "Rerunning the same command resumes.",
    )
    p.add_argument("--config", help="YAML/JSON file with any of the options below (command-line flags win)")
    p.add_argument(
        "--methods",
        help="comma-separated: waldo, sam6d, vit-ransac, fpfh-icp, waldo-icp, waldo-nonet (waldo without its network: "
        "the registration prior's runs ranked by waldo's score), waldo-noprior (waldo's network with the prior "
        "withheld), or package.module:Class; any may end in "
        "+verify (e.g. fpfh-icp+verify: its first 9 hypotheses re-ranked by waldo's Eq. 3 x depth-consistency score) "
        "or +verify-icp (ICP on the depth first)",
    )
    p.add_argument(
        "--deciles",
        help="'all', comma-separated decile indices 0..9 (0 = 0-10%% visible), or 'natural': 10 x --per-decile "
        "clutter scenes without occlusion control (AR beside UAR)",
    )
    p.add_argument("--per-decile", type=int, help="instances per decile")
    p.add_argument("--seed", type=int)
    p.add_argument("--pick", action=argparse.BooleanOptionalAction, default=None, help="execute grasps (and the oracle)")
    p.add_argument("--rerun", action=argparse.BooleanOptionalAction, default=None, help="write sweep.rrd")
    p.add_argument("--grasp-planner", metavar="PLANNER",
                   help="pose (grasp_from_pose on each estimate, the default's grasps), antipodal (model-free, on the sensed depth and mask) "
                        "or package.module:Name (tasks.grasping.planners); default: tasks.grasping.candidates.grasp_from_pose on each estimate")
    p.add_argument("--robot", choices=("floating", "ur5e"),
                   help="what executes the picks: floating (the free-floating 2F-85, default) or ur5e (the 2F-85 on a UR5e "
                        "beside the table: grasps out of its reach fail as unreachable)")
    p.add_argument("--weights", action="append", default=None, metavar="METHOD=PATH", help="checkpoint for a method (repeatable)")
    p.add_argument("--objects", help="comma-separated target objects (default: the --split objects)")
    p.add_argument(
        "--split", metavar="SPLIT",
        help="the objects targets are drawn from: test (the unseen test split, default; what tables publish) or val "
        "(the validation objects 301..309, what methods and settings are selected on)",
    )
    p.add_argument("--distractors", metavar="K[,K...]", help="clutter objects per scene; levels, e.g. 0,3,6 (default 3)")
    p.add_argument(
        "--depth-noise", metavar="L[,L...]",
        help="depth-noise levels, e.g. 0,0.5,1: 0 exact depth, 1 the default sensor model, linear in between (default 0)",
    )
    p.add_argument(
        "--mask-noise", metavar="S[,S...]",
        help="mask corruption severities in [0, 1], e.g. 0,0.5: 0 the ground-truth visible mask (default 0)",
    )
    p.add_argument(
        "--masks", metavar="SOURCE[,SOURCE]",
        help="target mask source: gt (ground-truth visible mask, default), detector (rgbd-templates detections), or gt,detector",
    )
    p.add_argument(
        "--mesh", action="append", default=None, metavar="PATH[:UNIT]",
        help="add a custom OBJ/STL/PLY mesh to the target pool (unit mm|cm|m, default mm); repeatable; --objects can name it",
    )
    p.add_argument("--width", type=int)
    p.add_argument("--height", type=int)
    p.add_argument("--workers", type=int, help="processes, or Ray actors (default 2)")
    p.add_argument("--executor", choices=("local", "ray"), help="local processes (default) or Ray actors")
    p.add_argument("--ray-address", metavar="ADDR", help="Ray cluster to join (e.g. auto, or host:6379; default: a private local one)")
    p.add_argument(
        "--estimate-timeout", type=float, metavar="S",
        help="stop an estimate after S seconds and record it as a miss (status timeout); default: no limit "
        "(a long estimate is logged as 'still on instance ...' either way)",
    )
    p.add_argument("--out", required=True, help="output folder, e.g. runs/NAME")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    from tasks.sweep import SweepConfig, load_sweep_config, run_sweep

    options: dict[str, Any] = load_sweep_config(args.config) if args.config else {}
    flags = {
        "methods": args.methods,
        "deciles": args.deciles,
        "per_decile": args.per_decile,
        "seed": args.seed,
        "pick": args.pick,
        "rerun": args.rerun,
        "grasp_planner": args.grasp_planner,
        "robot": args.robot,
        "objects": args.objects,
        "split": args.split,
        "distractors": args.distractors,
        "depth_noise": args.depth_noise,
        "mask_noise": args.mask_noise,
        "masks": args.masks,
        "width": args.width,
        "height": args.height,
        "workers": args.workers,
        "executor": args.executor,
        "ray_address": args.ray_address,
        "estimate_timeout": args.estimate_timeout,
    }
    options.update({k: v for k, v in flags.items() if v is not None})
    if args.mesh:
        options["meshes"] = [*list(options.get("meshes") or []), *args.mesh]
    if args.weights:
        from tasks.methods import parse_weights

        options["weights"] = {**dict(options.get("weights") or {}), **parse_weights(args.weights)}
    config = SweepConfig.from_dict(options)
    summary = run_sweep(config, args.out, progress=not args.no_progress)
    from pathlib import Path

    out = Path(args.out)
    print()
    from tasks.sweep.report import level_text

    base = ", ".join(f"{k} {level_text(v)}" for k, v in summary.get("base_factors", {}).items())
    for name, m in summary["methods"].items():
        print(f"{name:>12}: UAR {m['uar']:.3f}  AR {m['ar']:.3f}  ({m['n_instances']} instances; {base})")
    for factor, fs in summary.get("factors", {}).items():
        for name, fm in fs["methods"].items():
            cells = "  ".join(
                f"{level_text(lv['level'])}: {'-' if lv['uar'] is None else format(lv['uar'], '.3f')}" for lv in fm["per_level"]
            )
            print(f"{name:>12}: UAR by {factor}  {cells}")
    if summary.get("oracle_pick"):
        print(f"{'oracle pick':>12}: {summary['oracle_pick']['success_rate']:.2f}")
    print(f"\nrecords:  {out / 'records.jsonl'}\nsummary:  {out / 'summary.json'}\ntables:   {out / 'results.md'}")
    print(f"plots:    {out / 'recall_per_decile.png'}, {out / 'ar_vs_uar.png'}" + (f", {out / 'pick_per_decile.png'}" if config.pick else ""))
    if config.rerun:
        print(f"rerun:    {out / 'sweep.rrd'}  (open it with: rerun {out / 'sweep.rrd'})")
    return 0
