"""``waldo-bench declutter``: the clutter-removal protocol (VGN/GIGA) with any grasp planner.

``run_declutter(config, out_dir)`` plays ``config.episodes`` episodes of ``waldo/Declutter-v0``
(``tasks.envs.declutter_env``) with one planner and writes:

* ``records.jsonl`` -- one record per episode (key ``e0007``), appended atomically: every step's
  plan (status, reason, planner seconds), outcome, the object the grasp took (or aimed at), each
  remaining object's visible fraction, and the step's seconds beyond the planner. A rerun of
  the same command continues where it stopped; other settings in the same folder are refused.
* ``declutter.json`` -- the metrics: grasp success rate (successful grasps / grasps) and declutter
  rate (objects removed / objects placed), both pooled over episodes as VGN reports them, with
  95 % bootstrap intervals (episodes resampled), success per visibility decile of the object the
  grasp aimed at, how episodes ended, and step timings.
* ``declutter.md`` -- the same as a table (the objects differ from VGN/GIGA's, so only the
  protocol is comparable, not the numbers).
* ``declutter.rrd`` (with ``rerun``) -- a rerun recording of the episodes this run played, one
  step per grasp (``tasks.recording.declutter``); a resumed run keeps the earlier one beside it.

Planners: ``oracle`` (the pose-based planner on the ground-truth poses of every visible object:
a reference, not a fair competitor), ``antipodal`` (model-free), ``pose`` (needs a pose: it plans
nothing here, the episode ends at once) or a user's ``package.module:Name``
(``tasks.grasping.planners``). As in VGN, an episode also ends when the planner finds no grasp.
Episode ``i`` is seeded by ``(seed, i)`` alone, so results do not depend on the executor or order.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from tasks.errors import TasksError
from tasks.sweep.config import N_DECILES, ORACLE
from tasks.sweep.records import RecordStore, write_json_atomic

__all__ = ["ORACLE_PLANNER", "DeclutterConfig", "DeclutterWorker", "run_declutter", "summarize_declutter", "markdown_table"]

logger = logging.getLogger(__name__)

ORACLE_PLANNER = ORACLE
BOOTSTRAP_RESAMPLES = 2000
#: Published results of the same protocol (grasp success rate / declutter rate, %), GIGA (RSS 2021) Table I.
PUBLISHED = {
    "packed": {"VGN": (74.5, 79.2), "GIGA": (87.9, 86.0)},
    "pile": {"VGN": (60.7, 44.0), "GIGA": (69.8, 51.1)},
}


@dataclass(frozen=True)
class DeclutterConfig:
    """One declutter run. planner: ``oracle`` | ``antipodal`` | ``pose`` | ``package.module:Name``.
    layout: ``packed`` | ``pile``. max_steps: grasps per episode (None: 2 x objects_per_scene).
    objects: the pool objects are drawn from (default: ``PICKABLE_OBJECTS``). robot: ``floating``
    (the free-floating 2F-85) or ``ur5e`` (on a UR5e beside the table: each step executes the first
    of the planner's ranked grasps the arm reaches). executor / workers / ray_address: where
    episodes run (``tasks.sweep.executors``); rerun: write ``declutter.rrd``; not outcome settings."""

    planner: str = "antipodal"
    layout: str = "packed"
    objects_per_scene: int = 5
    episodes: int = 10
    seed: int = 0
    max_steps: int | None = None
    objects: tuple[str, ...] = ()
    width: int = 640
    height: int = 480
    robot: str = "floating"
    workers: int = 1
    executor: str = "local"
    ray_address: str | None = None
    rerun: bool = False

    def __post_init__(self) -> None:
        from tasks.envs.declutter_env import LAYOUTS

        if self.layout not in LAYOUTS:
            raise TasksError(f"--layout {self.layout!r}: choose one of {list(LAYOUTS)}")
        for name in ("objects_per_scene", "episodes", "width", "height", "workers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise TasksError(f"{name}={value!r}: expected a whole number >= 1")
        if self.max_steps is not None and (not isinstance(self.max_steps, int) or self.max_steps < 1):
            raise TasksError(f"max_steps={self.max_steps!r}: expected a whole number >= 1 (or leave it out: 2 x objects)")
        object.__setattr__(self, "objects", tuple(self.objects))
        from sim_scenes.pick_scene import ROBOTS

        if self.robot not in ROBOTS:
            raise TasksError(f"--robot {self.robot!r}: choose one of {list(ROBOTS)}")

    def outcome_settings(self) -> dict[str, Any]:
        """What the records depend on (a resumed run must match them)."""
        d = dataclasses.asdict(self)
        for k in ("episodes", "workers", "executor", "ray_address", "rerun"):
            d.pop(k)
        d["objects"] = list(self.objects)
        if self.robot == "floating":  # the settings runs saved before the arm existed: they still resume
            d.pop("robot")
        return d


def episode_seed(seed: int, index: int) -> int:
    """The reset seed of episode ``index``: from (seed, index) alone."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


class DeclutterWorker:
    """Plays episodes with the environment and planner built once (one per process or actor).
    ``library``: the objects (default: the built-in library)."""

    def __init__(self, config: DeclutterConfig, library: Any = None) -> None:
        from tasks.envs.declutter_env import DeclutterEnv
        from tasks.grasping.planners import load_planner

        self.config = config
        self.env = DeclutterEnv(
            width=config.width, height=config.height, objects=list(config.objects) or None,
            objects_per_scene=config.objects_per_scene, layout=config.layout, max_steps=config.max_steps,
            library=library, robot=config.robot,
        )
        self.planner = None if config.planner == ORACLE_PLANNER else load_planner(config.planner, seed=config.seed)

    def _plan(self, obs: Mapping[str, Any], seed: int) -> Any:
        from tasks.grasping.planners import GraspRequest, PlanOutcome, run_planner

        if self.planner is None:
            t0 = time.perf_counter()
            grasps = self.env.oracle_grasps()
            wall = time.perf_counter() - t0
            if not grasps:
                return PlanOutcome((), "no_grasp", "no visible object has an executable grasp from its true pose", wall)
            return PlanOutcome(tuple(grasps), "ok", "", wall)
        request = GraspRequest(
            rgb=obs["rgb"], depth_m=obs["depth"], K=obs["K"], T_world_cam_mm=obs["T_world_cam_mm"],
            table_z_mm=float(obs["table_z_mm"][0]), seed=seed,
        )
        return run_planner(self.planner, request)

    def run(self, index: int) -> tuple[dict[str, Any], list[Any]]:
        """The record of episode ``index`` and, with ``config.rerun``, its steps' recording logs
        (``tasks.recording.declutter.DeclutterStepLog``)."""
        seed = episode_seed(self.config.seed, index)
        t0 = time.perf_counter()
        obs, info = self.env.reset(seed=seed)
        reset_s = time.perf_counter() - t0
        steps: list[dict[str, Any]] = []
        visib = info["visib_fract"]
        end = "clear" if not info["placed"] else ""
        logs: list[Any] = []
        while not end:
            seen = self.env.frame  # what the planner sees: the recording's step
            plan = self._plan(obs, seed + len(steps))
            step: dict[str, Any] = {
                "visib_fract": {k: round(float(v), 4) for k, v in visib.items()},
                "plan": {"status": plan.status, "reason": plan.reason, "plan_s": plan.plan_s, "grasps": len(plan.grasps)},
            }
            if plan.best is None:
                steps.append(step)
                self._log_step(logs, index, seen, None, step)
                end = "no_grasp"
                break
            best, rank = plan.best, None
            if self.config.robot != "floating":
                # the first of the ranked grasps the arm reaches; none: the best, which fails as unreachable
                rank = self.env.first_reachable([g.to_action() for g in plan.grasps])
                best = best if rank is None else plan.grasps[rank]
                step["grasp_rank"] = rank
            action = best.to_action()
            t1 = time.perf_counter()
            obs, reward, terminated, truncated, out = self.env.step(action)
            step_s = time.perf_counter() - t1
            visib = out["visib_fract"]
            step.update({
                "success": bool(reward > 0), "reason": out["reason"], "grasped": out["grasped"], "aimed": out["aimed"],
                "aimed_visib_fract": out["aimed_visib_fract"], "left_scene": out["left_scene"],
                "clutter_contacts": out.get("clutter_contacts", []), "step_s": step_s,
                "grasp": {"score": float(best.score), "width_mm": float(best.width_mm),
                          "opening_mm": float(best.opening_mm)},
            })
            steps.append(step)
            self._log_step(logs, index, seen, action, step)
            if terminated or truncated:
                end = "clear" if out["remaining"] == 0 else "two_failures" if terminated else "step_limit"
        attempts = [s for s in steps if "success" in s]
        record = {
            "key": f"e{index:04d}",
            "episode": index,
            "seed": seed,
            "objects": info["objects"],
            "placed": info["placed"],
            "n_objects": len(info["placed"]),
            "removed": sum(1 for s in attempts if s["success"]),
            "attempts": len(attempts),
            "left_scene": sorted({n for s in attempts for n in s["left_scene"]}),
            "end": end,
            "reset_s": reset_s,
            "steps": steps,
        }
        return record, logs

    def _log_step(self, logs: list[Any], index: int, frame: Any, action: Any, step: Mapping[str, Any]) -> None:
        if self.config.rerun:
            from tasks.recording.declutter import step_log

            logs.append(step_log(index, len(logs), frame, action, step))


def _bootstrap_ratio(num: np.ndarray, den: np.ndarray, seed: int = 0) -> list[float | None]:
    """95 % percentile interval of sum(num) / sum(den), resampling episodes (pairs) with replacement."""
    if len(num) == 0 or den.sum() == 0:
        return [None, None]
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(num), size=(BOOTSTRAP_RESAMPLES, len(num)))
    d = den[idx].sum(axis=1)
    ratios = np.where(d > 0, num[idx].sum(axis=1) / np.maximum(d, 1), np.nan)
    lo, hi = np.nanpercentile(ratios, [2.5, 97.5])
    return [float(lo), float(hi)]


def summarize_declutter(records: Iterable[Mapping[str, Any]], config: DeclutterConfig) -> dict[str, Any]:
    """The metrics of the records (see the module docstring)."""
    from tasks.scoring.recall import visibility_decile

    recs = sorted(records, key=lambda r: r["episode"])
    successes = np.array([r["removed"] for r in recs], dtype=np.float64)
    attempts = np.array([r["attempts"] for r in recs], dtype=np.float64)
    objects = np.array([r["n_objects"] for r in recs], dtype=np.float64)
    steps = [s for r in recs for s in r["steps"] if "success" in s]
    per_decile: list[dict[str, Any] | None] = []
    for d in range(N_DECILES):
        sel = [s for s in steps if s.get("aimed_visib_fract") is not None
               and visibility_decile(s["aimed_visib_fract"]) == d]
        per_decile.append(None if not sel else {"count": len(sel), "success_rate": float(np.mean([s["success"] for s in sel]))})
    step_s = [float(s["step_s"]) for s in steps]
    plan_s = [float(s["plan"]["plan_s"]) for r in recs for s in r["steps"]]
    ends: dict[str, int] = {}
    for r in recs:
        ends[r["end"]] = ends.get(r["end"], 0) + 1
    return {
        "planner": config.planner,
        "layout": config.layout,
        "objects_per_scene": config.objects_per_scene,
        "episodes": len(recs),
        "grasps": int(attempts.sum()),
        "objects": int(objects.sum()),
        "removed": int(successes.sum()),
        "grasp_success_rate": None if attempts.sum() == 0 else float(successes.sum() / attempts.sum()),
        "grasp_success_ci95": _bootstrap_ratio(successes, attempts),
        "declutter_rate": None if objects.sum() == 0 else float(successes.sum() / objects.sum()),
        "declutter_ci95": _bootstrap_ratio(successes, objects),
        "success_per_decile": per_decile,
        "ends": dict(sorted(ends.items())),
        "left_scene": int(sum(len(r["left_scene"]) for r in recs)),
        "step_s_median": None if not step_s else float(np.median(step_s)),
        "plan_s_median": None if not plan_s else float(np.median(plan_s)),
        "published": PUBLISHED[config.layout],
        "settings": config.outcome_settings(),
    }


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def markdown_table(summary: Mapping[str, Any]) -> str:
    """The summary as markdown, beside VGN/GIGA's published numbers for the same protocol."""
    gs, dr = summary["grasp_success_ci95"], summary["declutter_ci95"]
    lines = [
        f"# Clutter removal: {summary['layout']}, {summary['objects_per_scene']} objects per scene",
        "",
        "The protocol is VGN's (Breyer et al. 2020) and GIGA's (Jiang et al. 2021): one grasp per step, a held object is "
        "removed, an episode ends when the table is clear, after 2 consecutive failures, or at the step limit "
        "(2 x objects unless set). "
        "**The objects, gripper and camera differ from VGN/GIGA's**, so only the protocol is comparable, not the numbers.",
        "",
        "| planner | episodes | grasps | grasp success % [95 % CI] | declutter rate % [95 % CI] |",
        "|---|---|---|---|---|",
        f"| {summary['planner']} | {summary['episodes']} | {summary['grasps']} | {_pct(summary['grasp_success_rate'])} "
        f"[{_pct(gs[0])}, {_pct(gs[1])}] | {_pct(summary['declutter_rate'])} [{_pct(dr[0])}, {_pct(dr[1])}] |",
    ]
    for name, (g, d) in summary["published"].items():
        lines.append(f"| {name} (published, their objects) | - | - | {g} | {d} |")
    lines += ["", "Grasp success per visibility decile of the object the grasp aimed at:", "",
              "| decile | " + " | ".join(f"{10 * d}-{10 * d + 10} %" for d in range(N_DECILES)) + " |",
              "|---|" + "---|" * N_DECILES,
              "| success (n) | " + " | ".join("-" if c is None else f"{c['success_rate']:.2f} ({c['count']})"
                                          for c in summary["success_per_decile"]) + " |", ""]
    step, plan = summary.get("step_s_median"), summary.get("plan_s_median")
    step_text = "-" if step is None else f"{step:.2f}"
    plan_text = "-" if plan is None else f"{plan:.2f}"
    lines.append(f"Episodes ended: {summary['ends']}; objects that fell off the workspace: {summary['left_scene']}; "
                 f"median step {step_text} s beyond the planner, median plan {plan_text} s.")
    return "\n".join(lines) + "\n"


def _check_settings(out: Path, config: DeclutterConfig) -> None:
    path = out / "declutter_config.json"
    settings = config.outcome_settings()
    if path.exists() and (out / "records.jsonl").is_file() and (out / "records.jsonl").stat().st_size > 0:
        saved = json.loads(path.read_text(encoding="utf-8"))
        diff = {k: (saved.get(k), v) for k, v in settings.items() if saved.get(k) != v}
        if diff:
            raise TasksError(
                f"{out} holds a declutter run with different settings {diff} (saved, requested); "
                "resume with the same settings or choose another --out"
            )
    write_json_atomic(path, settings)


def run_declutter(
    config: DeclutterConfig, out_dir: str | os.PathLike[str], progress: bool = True, library: Any = None
) -> dict[str, Any]:
    """Run (or resume) the episodes; writes the records, ``declutter.json`` and ``declutter.md``.
    ``library``: the objects (default: the built-in library; it travels to every worker)."""
    from tasks.grasping.planners import load_planner
    from tasks.sweep.executors import capped_workers, make_executor

    if config.planner != ORACLE_PLANNER:
        load_planner(config.planner)  # a bad plug-in is named before any work
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _check_settings(out, config)
    store = RecordStore(out / "records.jsonl")
    todo = [i for i in range(config.episodes) if f"e{i:04d}" not in store]
    wanted = {f"e{i:04d}" for i in range(config.episodes)}
    if todo:
        recorder = _recorder(config, out, library) if config.rerun else None
        if recorder is not None:
            recorder.expect(todo, {int(r["episode"]): len(r["steps"]) for r in store})
        workers = capped_workers(min(config.workers, len(todo)), "one environment and renderer each")
        factory = partial(DeclutterWorker, config, library)
        try:
            with make_executor(config.executor, factory, workers, config.ray_address) as executor:
                for n, (index, (record, logs)) in enumerate(executor.run(todo), start=1):
                    store.add(record)
                    if recorder is not None:
                        recorder.submit(index, logs)
                    if progress:
                        print(f"declutter: episode {index} ({n}/{len(todo)}): removed {record['removed']}/{record['n_objects']} "
                              f"in {record['attempts']} grasps, ended {record['end']}", flush=True)
        finally:
            if recorder is not None:
                from tasks.recording.sweep import place_recording

                recorder.close()
                place_recording(out / "declutter.rrd.partial", out / "declutter.rrd")
    summary = summarize_declutter([r for r in store if r["key"] in wanted], config)
    write_json_atomic(out / "declutter.json", summary)
    (out / "declutter.md").write_text(markdown_table(summary), encoding="utf-8")
    return summary


def _recorder(config: DeclutterConfig, out: Path, library: Any) -> Any:
    from sim_scenes.render import TableLook
    from tasks.envs.declutter_env import _TABLE_SIZE_XY_M, _TABLE_TOP_Z_M
    from tasks.recording.declutter import DeclutterRecorder
    from tasks.recording.scene import TableBox, library_mesh

    if library is None:
        from sim_scenes.objects import ObjectLibrary

        library = ObjectLibrary.default()
    table = TableBox(_TABLE_SIZE_XY_M, _TABLE_TOP_Z_M, TableLook().thickness_m)
    return DeclutterRecorder(
        out / "declutter.rrd.partial", partial(library_mesh, library), table,
        recording_name=f"{out.name} {config.planner} {config.layout} {time.strftime('%Y-%m-%d %H:%M:%S')}",
    )


def parse_objects(text: str | None) -> tuple[str, ...]:
    """Comma-separated object names (None or empty: the default pool)."""
    return tuple(n.strip() for n in (text or "").split(",") if n.strip())

