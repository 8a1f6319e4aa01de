"""``waldo-bench declutter``: the VGN/GIGA clutter-removal protocol with a grasp planner (``tasks.grasping.declutter``)."""

from __future__ import annotations

import argparse
from typing import Any

__all__ = ["register"]


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "declutter",
        help="clear packed or piled tables one grasp at a time: grasp success and declutter rate of a planner",
        description="The clutter-removal protocol of VGN/GIGA in waldo/Declutter-v0: objects laid out packed or as a pile, "
        "one grasp per step, a held object is removed, an episode ends when the table is clear, after two consecutive "
        "failures or at 2 x objects grasps. Writes records.jsonl, declutter.json and declutter.md (and with --rerun "
        "declutter.rrd). "
        "Rerunning the same command resumes.",
    )
    p.add_argument("--planner", default="antipodal",
                   help="oracle (ground-truth poses), antipodal (model-free), pose, or package.module:Name (default antipodal)")
    p.add_argument("--layout", choices=("packed", "pile"), default="packed")
    p.add_argument("--objects-per-scene", type=int, default=5)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, help="grasps per episode (default 2 x --objects-per-scene)")
    p.add_argument("--objects", help="comma-separated object pool (default: the objects that fit the gripper)")
    p.add_argument("--robot", choices=("floating", "ur5e"), default="floating",
                   help="what executes the grasps: floating (the free-floating 2F-85, default) or ur5e (on a UR5e beside "
                        "the table; the first of the planner's grasps it reaches is executed)")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--workers", type=int, default=1, help="processes, or Ray actors (default 1)")
    p.add_argument("--executor", choices=("local", "ray"), default="local")
    p.add_argument("--ray-address", metavar="ADDR")
    p.add_argument("--rerun", action=argparse.BooleanOptionalAction, default=False,
                   help="write DIR/declutter.rrd: a rerun recording, one step per grasp (default off)")
    p.add_argument("--out", required=True, help="output folder, e.g. runs/declutter-packed")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    from tasks.grasping.declutter import DeclutterConfig, parse_objects, run_declutter

    config = DeclutterConfig(
        planner=args.planner, layout=args.layout, objects_per_scene=args.objects_per_scene, episodes=args.episodes,
        seed=args.seed, max_steps=args.max_steps, objects=parse_objects(args.objects), width=args.width,
        height=args.height, robot=args.robot, workers=args.workers, executor=args.executor, ray_address=args.ray_address,
        rerun=args.rerun,
    )
    summary = run_declutter(config, args.out, progress=not args.no_progress)
    from tasks.grasping.declutter import markdown_table

    print(markdown_table(summary), end="")
    if config.rerun:
        from pathlib import Path

        print(f"rerun:    {Path(args.out) / 'declutter.rrd'}  (open it with: rerun {Path(args.out) / 'declutter.rrd'})")
    return 0
