"""Gymnasium environment speed (median reset / step) and oracle pick success per object.

    waldo-bench bench envs                    # speed: median reset and step of OccludedPick-v0
    waldo-bench bench envs --pose             # ... of OccludedPose-v0 (ground-truth poses as actions)
    waldo-bench bench envs --oracle           # oracle success per built-in object, fully visible
    waldo-bench bench envs --oracle --distractors 3 --occluders 3   # ... in clutter

Speed: ``--episodes`` episodes of ``OccludedPick-v0`` at the default image size with the
oracle grasp as the action; the first episode (which builds the renderers and loads meshes) is
reported separately and left out of the medians. Targets: reset <= 0.5 s, step <= 1 s.

Oracle: for every object, ``--episodes`` single-object scenes (no distractors, no occluders,
so the object is fully visible) in random rest poses; the action is ``grasp_from_pose`` from
the ground-truth pose. Reports per object: episodes, how many had an executable grasp
("fits"), and successes among those.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

__all__ = ["SpeedResult", "OracleRow", "benchmark_speed", "benchmark_oracle", "add_arguments", "run"]


@dataclass(frozen=True)
class SpeedResult:
    """Wall times (s) of ``OccludedPick-v0``: medians over the warm episodes, and the first episode."""

    median_reset_s: float
    median_step_s: float
    first_reset_s: float
    first_step_s: float
    episodes: int
    successes: int


@dataclass(frozen=True)
class OracleRow:
    """Oracle pick outcome of one object over its episodes."""

    name: str
    obj_id: int
    episodes: int
    fits: int
    successes: int
    reasons: tuple[str, ...] = field(default_factory=tuple)

    @property
    def success_rate(self) -> float | None:
        """Successes over episodes with an executable grasp (None when none had one)."""
        return None if self.fits == 0 else self.successes / self.fits


def _oracle_or_none(env: object, avoid_clutter: bool = True) -> dict[str, np.ndarray] | None:
    return env.unwrapped.oracle_action(avoid_clutter)  # type: ignore[attr-defined]


def benchmark_speed(
    episodes: int = 10, seed: int = 0, width: int = 640, height: int = 480, env_id: str | None = None
) -> SpeedResult:
    """Time ``reset`` and one ``step`` of an environment (default ``OccludedPick-v0``: a whole grasp).

    Actions: the oracle grasp (pick) or the ground-truth pose (pose env, so the step is scored).
    """
    import gymnasium as gym

    import tasks

    env_id = env_id or tasks.PICK_ENV_ID
    env = gym.make(env_id, width=width, height=height)
    resets, steps, successes = [], [], 0
    rng = np.random.default_rng(seed)
    for _ in tqdm(range(episodes + 1), desc=f"{env_id} episodes", unit="ep"):
        t0 = time.perf_counter()
        _, info = env.reset(seed=int(rng.integers(2**31 - 1)))
        t1 = time.perf_counter()
        action: dict[str, Any] | None
        if env_id == tasks.POSE_ENV_ID:
            action = {"R": info["R_cam_obj"], "t_mm": info["t_cam_obj_mm"], "score": np.array([1.0])}
        else:
            action = _oracle_or_none(env)
        if action is None:  # no executable grasp: time a valid but hopeless grasp instead
            action = {"R": np.eye(3), "t_mm": np.array([0.0, 0.0, 600.0]), "opening_mm": np.array([80.0])}
        t2 = time.perf_counter()
        _, reward, _, _, _ = env.step(action)
        t3 = time.perf_counter()
        resets.append(t1 - t0)
        steps.append(t3 - t2)
        successes += int(float(reward) > 0)
    env.close()
    return SpeedResult(
        median_reset_s=statistics.median(resets[1:]),
        median_step_s=statistics.median(steps[1:]),
        first_reset_s=resets[0],
        first_step_s=steps[0],
        episodes=episodes,
        successes=successes,
    )


def benchmark_oracle(
    objects: Sequence[str | int] | None = None,
    episodes: int = 10,
    seed: int = 0,
    distractors: int = 0,
    occluders: int = 0,
    avoid_clutter: bool = True,
) -> list[OracleRow]:
    """Oracle grasp success per object in random rest poses (default: fully visible, alone).

    With ``distractors`` / ``occluders`` the target stands in clutter (natural occlusion, no
    band); ``avoid_clutter`` makes the oracle keep clear of the other objects seen in depth.
    """
    import gymnasium as gym

    import tasks
    from sim_scenes.objects import ObjectLibrary

    library = ObjectLibrary.default()
    names = list(library.names()) if not objects else [library.get(o).name for o in objects]
    env = gym.make(
        tasks.PICK_ENV_ID,
        library=library,
        objects=names,
        distractors=distractors,
        scene={"occluders": occluders},
    )
    rows = []
    rng = np.random.default_rng(seed)
    for name in tqdm(names, desc="objects", unit="obj"):
        fits = successes = 0
        reasons = []
        for _ in range(episodes):
            env.reset(seed=int(rng.integers(2**31 - 1)), options={"object": name})
            action = _oracle_or_none(env, avoid_clutter)
            if action is None:
                reasons.append("no_grasp")
                continue
            fits += 1
            _, reward, _, _, info = env.step(action)
            successes += int(float(reward) > 0)
            if float(reward) <= 0:
                reasons.append(info["reason"].split(":")[0])
        rows.append(OracleRow(name, int(library.get(name).obj_id), episodes, fits, successes, tuple(reasons)))
    env.close()
    return rows


def _print_oracle(rows: Sequence[OracleRow], pickable: Sequence[str]) -> None:
    print(f"{'obj_id':>6}  {'object':32s} {'fits':>6} {'success':>9}  failures")
    for r in rows:
        rate = "-" if r.success_rate is None else f"{100 * r.success_rate:.0f} %"
        fails = ", ".join(sorted(set(r.reasons)))
        mark = "*" if r.name in pickable else " "
        print(
            f"{r.obj_id:>6}{mark} {r.name:32s} {r.fits:>2}/{r.episodes:<3} {r.successes:>3}/{r.fits:<3} {rate:>6}  {fails}"
        )
    chosen = [r for r in rows if r.name in pickable]
    fit = sum(r.fits for r in chosen)
    ok = sum(r.successes for r in chosen)
    if fit:
        print(
            f"PICKABLE_OBJECTS (*): oracle success {ok}/{fit} = {100 * ok / fit:.1f} % of executable grasps"
        )
    fit_all = sum(r.fits for r in rows)
    ok_all = sum(r.successes for r in rows)
    if fit_all:
        print(
            f"all objects: oracle success {ok_all}/{fit_all} = {100 * ok_all / fit_all:.1f} % of executable grasps"
        )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``waldo-bench bench envs``."""
    parser.add_argument("--oracle", action="store_true", help="oracle pick success per object instead of speed")
    parser.add_argument("--episodes", type=int, default=10, help="episodes (per object with --oracle; default 10)")
    parser.add_argument("--objects", nargs="*", default=None, help="object names or ids (--oracle; default: all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pose", action="store_true", help="time OccludedPose-v0 instead of OccludedPick-v0")
    parser.add_argument("--distractors", type=int, default=0, help="--oracle: clutter objects around the target")
    parser.add_argument("--occluders", type=int, default=0, help="--oracle: occluder objects available")
    parser.add_argument(
        "--no-avoid", action="store_true", help="--oracle: ignore the clutter seen in depth when choosing the grasp"
    )


def run(args: argparse.Namespace) -> int:
    """``waldo-bench bench envs``: print the speed medians or the per-object oracle table."""
    import tasks
    from tasks.errors import TasksError

    if args.episodes < 1:
        raise TasksError(f"--episodes {args.episodes}: run at least 1 episode")
    if args.oracle:
        from tasks.envs.pick_env import PICKABLE_OBJECTS

        rows = benchmark_oracle(
            args.objects, args.episodes, args.seed, args.distractors, args.occluders, not args.no_avoid
        )
        _print_oracle(rows, PICKABLE_OBJECTS)
        return 0
    env_id = tasks.POSE_ENV_ID if args.pose else tasks.PICK_ENV_ID
    result = benchmark_speed(args.episodes, args.seed, env_id=env_id)
    what = "ground-truth poses" if args.pose else "oracle grasps"
    print(
        f"{env_id} (640x480, {what}, {result.episodes} warm episodes, {result.successes} rewarded "
        f"of {result.episodes + 1}):\n"
        f"  median reset {result.median_reset_s:.3f} s (target <= 0.5 s), first {result.first_reset_s:.2f} s\n"
        f"  median step  {result.median_step_s:.3f} s (pick target <= 1.0 s), first {result.first_step_s:.2f} s"
    )
    return 0


if __name__ == "__main__":
    from bench.options import run_as_script

    run_as_script("envs")
