"""Occlusion sweeps: scenes per visibility decile x methods -> scores, picks, tables, plots, rerun.

One *instance* is one seeded scene whose target's visible fraction was requested in one decile
band. For each instance every method estimates the target's pose from RGB-D + the ground-truth
visible mask + the CAD model; the estimate is scored with the BOP19 errors
(``tasks.scoring.pose_correctness``), and with ``pick`` a grasp planned from the estimate is
executed by the simulated Robotiq 2F-85 (and once from the ground-truth pose: the oracle).

Outputs under ``out``: ``records.jsonl`` (one record per (instance, method), key
``"<instance_id>/<method>"``), ``summary.json``, ``results.md``, PNG plots, ``sweep.rrd`` and
``sweep_config.json``. A killed run continues where it stopped when the same command runs again:
finished records are kept, missing ones are computed, nothing is counted twice.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from tasks.errors import TasksError
from tasks.records import RecordStore, write_json_atomic

__all__ = [
    "SweepConfig",
    "InstanceTask",
    "plan_instances",
    "run_sweep",
    "summarize_records",
    "load_sweep_config",
]

logger = logging.getLogger(__name__)

N_DECILES = 10
ORACLE = "oracle"


def decile_band(decile: int) -> tuple[float, float]:
    """The requested visibility band of a decile: [d/10, (d+1)/10), the last one closed at 1.0."""
    if not 0 <= decile < N_DECILES:
        raise TasksError(f"decile {decile} is outside 0..9 (0 = 0-10 % visible, 9 = 90-100 %)")
    return decile / N_DECILES, (decile + 1) / N_DECILES


@dataclass(frozen=True)
class SweepConfig:
    """Everything that defines a sweep (the resolved config is saved beside its outputs).

    methods: built-in names (``waldo``, ``sam6d``, ``vit-ransac``, ``fpfh-icp``) or a user's
        ``package.module:Name``. weights: method -> checkpoint path (default: shipped weights).
    deciles: which visibility deciles (0 = 0-10 % visible ... 9 = 90-100 %).
    per_decile: instances per decile. objects: target pool (default: the unseen test split;
        with ``pick`` only the objects that fit the gripper). distractors: clutter objects.
    grasp_planner: ``package.module:function`` with ``grasp_from_pose``'s signature, replacing it.
    workers: processes (each builds its own renderers and estimators).
    """

    methods: tuple[str, ...] = ("waldo", "sam6d")
    deciles: tuple[int, ...] = tuple(range(N_DECILES))
    per_decile: int = 3
    seed: int = 0
    pick: bool = False
    rerun: bool = False
    grasp_planner: str | None = None
    weights: Mapping[str, str] = field(default_factory=dict)
    objects: tuple[str, ...] = ()
    distractors: int = 3
    width: int = 640
    height: int = 480
    workers: int = 2

    def __post_init__(self) -> None:
        from tasks.methods import parse_methods

        object.__setattr__(self, "methods", tuple(parse_methods(",".join(self.methods))))
        object.__setattr__(self, "deciles", tuple(sorted({int(d) for d in self.deciles})))
        object.__setattr__(self, "objects", tuple(self.objects))
        object.__setattr__(self, "weights", dict(self.weights))
        for d in self.deciles:
            decile_band(d)
        if not self.deciles:
            raise TasksError("a sweep needs at least one decile (e.g. --deciles all)")
        if isinstance(self.per_decile, bool) or int(self.per_decile) < 1:
            raise TasksError(f"per_decile={self.per_decile!r}; expected an integer >= 1")
        if int(self.workers) < 1:
            raise TasksError(f"workers={self.workers!r}; expected an integer >= 1")
        unknown = sorted(set(self.weights) - set(self.methods))
        if unknown:
            raise TasksError(f"weights given for {unknown}, which are not among the methods {list(self.methods)}")

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in out.items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SweepConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise TasksError(f"sweep config: unknown keys {unknown}; known keys are {sorted(known)}")
        kwargs = dict(data)
        for key in ("methods", "deciles", "objects"):
            if key in kwargs and kwargs[key] is not None:
                value = kwargs[key]
                if key == "deciles" and value == "all":
                    value = list(range(N_DECILES))
                if isinstance(value, str):
                    value = [v.strip() for v in value.split(",") if v.strip()]
                kwargs[key] = tuple(value)
        return cls(**kwargs)

    def outcome_fields(self) -> dict[str, Any]:
        """The fields that change what a record contains (a resumed run must agree on them)."""
        d = self.to_dict()
        return {k: d[k] for k in ("seed", "pick", "grasp_planner", "weights", "objects", "distractors", "width", "height")}


def load_sweep_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a YAML or JSON sweep config (safe loader) as a dict of ``SweepConfig`` fields."""
    import yaml

    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise TasksError(f"sweep config {p} does not exist") from exc
    except yaml.YAMLError as exc:
        raise TasksError(f"sweep config {p} is not valid YAML/JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise TasksError(f"sweep config {p} must hold a mapping of options, got {type(data).__name__}")
    return data


@dataclass(frozen=True)
class InstanceTask:
    """One scene of the sweep: decile band, index within the decile, seed, target object."""

    instance_id: str
    decile: int
    index: int
    seed: int
    band: tuple[float, float]
    target: str


def plan_instances(config: SweepConfig, pool: Sequence[str]) -> list[InstanceTask]:
    """Deterministic plan: instance ``i`` of decile ``d`` depends only on (seed, d, i)."""
    if not pool:
        raise TasksError("the sweep's target object pool is empty")
    tasks = []
    for d in config.deciles:
        for i in range(config.per_decile):
            rng = np.random.default_rng([config.seed, d, i])
            target = pool[int(rng.integers(len(pool)))]
            tasks.append(
                InstanceTask(
                    instance_id=f"d{d}-i{i:03d}",
                    decile=d,
                    index=i,
                    seed=int(rng.integers(2**31 - 1)),
                    band=decile_band(d),
                    target=target,
                )
            )
    return tasks


def default_pool(config: SweepConfig) -> list[str]:
    """The target pool: ``config.objects`` or the test split (pickable ones when picking)."""
    from sim_scenes.objects import ObjectLibrary

    library = ObjectLibrary.default()
    if config.objects:
        return [library.get(o).name for o in config.objects]
    pool = list(library.names(split="test"))
    if config.pick:
        from tasks.envs.pick_env import PICKABLE_OBJECTS

        pickable = [n for n in pool if n in PICKABLE_OBJECTS]
        if not pickable:
            raise TasksError("no test-split object fits the gripper; pass objects=... explicitly")
        pool = pickable
    return pool


# ---------------------------------------------------------------------------------------------
# worker side: one process builds its env, estimators and models once, then runs instances


_WORKER: _InstanceRunner | None = None


class _InstanceRunner:
    def __init__(self, config: SweepConfig, pool: Sequence[str]) -> None:
        import torch

        torch.set_num_threads(1)  # one thread per worker process; the pool uses the cores
        from sim_scenes.mesh_render import MeshRenderer
        from tasks.methods import build_estimator

        self.config = config
        env_kwargs = {"width": config.width, "height": config.height, "objects": list(pool), "distractors": config.distractors}
        if config.pick:
            from tasks.envs.pick_env import OccludedPickEnv

            self.env: Any = OccludedPickEnv(**env_kwargs)
        else:
            from tasks.envs.pose_env import OccludedPoseEnv

            self.env = OccludedPoseEnv(**env_kwargs)
        self.library = self.env.library
        self.renderer = MeshRenderer()
        self.estimators = {m: build_estimator(m, config.weights.get(m), seed=config.seed) for m in config.methods}
        self.planner = _grasp_planner(config.grasp_planner)
        self._object_models: dict[int, Any] = {}
        self._scoring_models: dict[int, Any] = {}

    def object_model(self, obj_id: int) -> Any:
        if obj_id not in self._object_models:
            from waldo.templates import prepare_object_model

            asset = self.library.get(obj_id)
            self._object_models[obj_id] = prepare_object_model(
                asset.mesh_mm, obj_id, self.renderer, diameter_mm=asset.model_info.diameter_mm, name=asset.name
            )
        return self._object_models[obj_id]

    def scoring_model(self, obj_id: int) -> Any:
        if obj_id not in self._scoring_models:
            from tasks.scoring import ScoringModel

            asset = self.library.get(obj_id)
            self._scoring_models[obj_id] = ScoringModel.from_mesh(asset.mesh_mm, asset.model_info)
        return self._scoring_models[obj_id]

    def _reset(self, task: InstanceTask) -> tuple[dict[str, Any], dict[str, Any]]:
        return self.env.reset(seed=task.seed, options={"visibility": task.band, "object": task.target})

    def run(self, task: InstanceTask, methods: Sequence[str]) -> tuple[list[dict[str, Any]], list[Any]]:
        from sim_scenes.errors import SimScenesError

        base = {
            "instance_id": task.instance_id,
            "decile": task.decile,
            "index": task.index,
            "scene_seed": task.seed,
            "requested_visibility": list(task.band),
            "target": task.target,
        }
        try:
            obs, info = self._reset(task)
        except (SimScenesError, TasksError) as exc:
            reason = f"scene could not be generated: {exc}"
            return [{**base, "key": f"{task.instance_id}/{m}", "method": m, "status": "no_scene", "reason": reason} for m in methods], []
        frame = self.env.frame
        target = frame.target
        obj_id = int(target.obj_id)
        base.update(
            {
                "obj_id": obj_id,
                "obj_name": info["obj_name"],
                "visib_fract": float(target.visib_fract),
                "achieved_decile": min(int(math.floor(float(target.visib_fract) * N_DECILES)), N_DECILES - 1),
                "width": int(frame.width),
                "diameter_mm": float(self.library.get(obj_id).model_info.diameter_mm),
            }
        )
        model = self.object_model(obj_id)
        records: list[dict[str, Any]] = []
        logs: list[Any] = []
        picks_done = 0
        for method in methods:
            if method == ORACLE:
                R, t, score, status, reason, timings, est_extra = target.R_cam_obj, target.t_cam_obj_mm, 1.0, "ok", "", {}, {}
            else:
                R, t, score, status, reason, timings, est_extra = self._estimate(method, obs, frame, model, obj_id)
            rec = {**base, "key": f"{task.instance_id}/{method}", "method": method, "status": status, "reason": reason,
                   "timings_s": timings}
            if R is not None:
                rec.update(self._score(R, t, score, frame, obj_id))
            else:
                rec.update({"R": None, "t_mm": None, "score": None, "correctness": 0.0})
            path = None
            if self.config.pick:
                if picks_done:
                    obs, info = self._reset(task)  # same seed -> the same scene, rebuilt physics
                    frame = self.env.frame
                pick, path = self._pick(R, t)
                picks_done += 1
                rec["pick"] = pick
            records.append(rec)
            if self.config.rerun and method != ORACLE:
                logs.append(self._log_item(task, rec, frame, model, R, t, est_extra, path))
        return records, logs

    def _estimate(self, method: str, obs: Mapping[str, Any], frame: Any, model: Any, obj_id: int) -> tuple:
        from waldo.errors import WaldoError
        from waldo.types import NoEstimate, Observation

        observation = Observation(
            rgb=obs["rgb"], depth_m=obs["depth"], K=obs["K"], mask=np.asarray(obs["mask"], dtype=bool), obj_id=obj_id
        )
        estimator = self.estimators[method]
        t0 = time.perf_counter()
        try:
            result = estimator.estimate(observation, model)
        except WaldoError as exc:
            result = NoEstimate(obj_id=obj_id, reason=f"{type(exc).__name__}: {exc}")
        except Exception as exc:  # noqa: BLE001 - one failing instance (e.g. a user's estimator) must not end the sweep
            logger.warning("%s raised on %s: %s: %s (recorded as a miss)", method, observation.obj_id, type(exc).__name__, exc)
            wall = time.perf_counter() - t0
            return None, None, None, "estimator_error", f"{type(exc).__name__}: {exc}", {"total": wall}, {}
        wall = time.perf_counter() - t0
        diag = getattr(estimator, "last_diagnostics", None)  # waldo.types.EstimateDiagnostics, if offered
        extra: dict[str, Any] = {}
        if diag is not None:
            extra = {"obs_points_cam_mm": diag.obs_points_cam_mm, "obs_prob_bg": diag.obs_prob_bg,
                     "hypotheses": list(diag.hypotheses)}
        if isinstance(result, NoEstimate):
            return None, None, None, "no_estimate", result.reason, {"total": wall, **result.timings_s}, extra
        if not isinstance(result, Sequence) or isinstance(result, str):
            problem = f"the estimator returned a {type(result).__name__}, not a list of PoseEstimates or a NoEstimate"
            return None, None, None, "invalid_estimate", problem, {"total": wall}, extra
        if not result:
            return None, None, None, "no_estimate", "the estimator returned no pose", {"total": wall}, extra
        from tasks.scoring.pose_checks import pose_problem, scale_problem

        best = result[0]
        # the rules `score` applies to a results CSV, at the source: a bad estimate is a miss with its
        # reason (a NaN pose used to end the sweep in the scorer)
        problem = pose_problem(getattr(best, "R_cam_obj", None), getattr(best, "t_cam_obj_mm", None))
        if problem is None:
            try:
                score = float(best.score)
            except (AttributeError, TypeError, ValueError):
                score = math.nan
            if not math.isfinite(score):
                problem = f"the score is {getattr(best, 'score', None)!r}; an estimate needs a finite confidence"
        if problem is not None:
            logger.warning("%s on %s: invalid estimate (%s), recorded as a miss", method, observation.obj_id, problem)
            return None, None, None, "invalid_estimate", problem, {"total": wall}, extra
        extra.setdefault("hypotheses", [(e.R_cam_obj, e.t_cam_obj_mm) for e in result[1:]
                                        if pose_problem(getattr(e, "R_cam_obj", None), getattr(e, "t_cam_obj_mm", None)) is None])
        timings = {"total": wall, **{k: float(v) for k, v in getattr(best, "timings_s", {}).items()}}
        # a unit or scale mistake is scored as given, with the warning as the record's reason
        reason = scale_problem(best.t_cam_obj_mm, model.diameter_mm, observation.depth_m, observation.mask) or ""
        if reason:
            logger.warning("%s on %s: implausible translation: %s", method, observation.obj_id, reason)
        return np.asarray(best.R_cam_obj), np.asarray(best.t_cam_obj_mm), score, "ok", reason, timings, extra

    def _score(self, R: np.ndarray, t: np.ndarray, score: float, frame: Any, obj_id: int) -> dict[str, Any]:
        from tasks.scoring import pose_correctness

        pc = pose_correctness(R, t, frame.target, self.scoring_model(obj_id), frame.K, frame.depth_m, self.renderer)
        return {
            "R": np.asarray(R, dtype=np.float64).reshape(9).tolist(),
            "t_mm": np.asarray(t, dtype=np.float64).reshape(3).tolist(),
            "score": float(score),
            "vsd_errors": [float(v) for v in pc.vsd_errors],
            "mssd_mm": float(pc.mssd_mm),
            "mspd_px": float(pc.mspd_px),
            "ar_vsd": pc.ar_vsd,
            "ar_mssd": pc.ar_mssd,
            "ar_mspd": pc.ar_mspd,
            "correctness": pc.correctness,
        }

    def _pick(self, R: np.ndarray | None, t: np.ndarray | None) -> tuple[dict[str, Any], np.ndarray | None]:
        if R is None:
            return {"success": False, "reason": "no pose estimate"}, None
        env = self.env
        pose = _Pose(np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64))
        try:
            grasp = self.planner(pose, env.target_asset, env.frame.T_world_cam, env.table_top_z_mm)
        except (TasksError, ValueError) as exc:
            return {"success": False, "reason": f"grasp planning failed: {exc}"}, None
        if grasp is None:
            return {"success": False, "reason": "no executable grasp for this pose"}, None
        action = grasp.to_action() if hasattr(grasp, "to_action") else grasp
        t0 = time.perf_counter()
        _, reward, _, _, info = env.step(action)
        wall = time.perf_counter() - t0
        pick = {
            "success": bool(info.get("success", reward > 0)),
            "reason": str(info.get("reason", "")),
            "lift_height_m": info.get("lift_height_m"),
            "left_contact": info.get("left_contact"),
            "right_contact": info.get("right_contact"),
            "clutter_contacts": info.get("clutter_contacts", []),
            "support_contact": info.get("support_contact"),
            "sim_time_s": info.get("sim_time_s"),
            "wall_s": wall,
        }
        trajectory = info.get("gripper_path_world_m")
        return pick, None if trajectory is None else np.asarray(trajectory)

    def _log_item(self, task: InstanceTask, rec: Mapping[str, Any], frame: Any, model: Any, R: Any, t: Any,
                  extra: Mapping[str, Any], path: np.ndarray | None) -> Any:
        from tasks.rerun_log import InstanceLog

        names = [self.library.get(int(inst.obj_id)).name for inst in frame.instances]
        vsd = rec.get("vsd_errors")
        metrics = {"correctness": rec.get("correctness"), "mssd_mm": rec.get("mssd_mm"), "mspd_px": rec.get("mspd_px"),
                   "vsd": None if not vsd else float(np.mean(vsd))}
        return InstanceLog(
            instance_index=0,  # the scene's place in the plan, set by run_sweep
            method=str(rec["method"]),
            rgb=frame.rgb,
            depth_m=frame.depth_m,
            segmentation=frame.segmentation,
            K=frame.K,
            T_world_cam_mm=frame.T_world_cam,
            model_vertices_mm=model.vertices_mm,
            model_faces=model.faces,
            R_gt=frame.target.R_cam_obj,
            t_gt_mm=frame.target.t_cam_obj_mm,
            R_est=None if R is None else np.asarray(R),
            t_est_mm=None if t is None else np.asarray(t),
            instance_names=names,
            obs_points_cam_mm=extra.get("obs_points_cam_mm"),
            obs_prob_bg=extra.get("obs_prob_bg"),
            hypotheses=list(extra.get("hypotheses", ())),
            gripper_path_world_m=path,
            instance_id=task.instance_id,
            model_name=str(rec.get("obj_name") or task.target),
            visib_fract=rec.get("visib_fract"),
            status=str(rec.get("status", "")),
            reason=str(rec.get("reason", "")),
            metrics=metrics,
            pick=rec.get("pick"),
        )


@dataclass(frozen=True)
class _Pose:
    R_cam_obj: np.ndarray
    t_cam_obj_mm: np.ndarray


def _grasp_planner(spec: str | None) -> Any:
    if spec is None:
        from tasks.grasping import grasp_from_pose

        return grasp_from_pose
    from tasks.plugins import load_callable

    return load_callable(spec, "grasp planner")


def _worker_init(config: SweepConfig, pool: Sequence[str]) -> None:
    global _WORKER
    os.environ.setdefault("MUJOCO_GL", "egl")
    _WORKER = _InstanceRunner(config, pool)


def _worker_run(task: InstanceTask, methods: Sequence[str]) -> tuple[list[dict[str, Any]], list[Any]]:
    if _WORKER is None:
        raise RuntimeError("sweep worker was not initialised")
    return _WORKER.run(task, methods)


# ---------------------------------------------------------------------------------------------
# summary


def _instance_score(rec: Mapping[str, Any]) -> Any:
    """A ``tasks.scoring.InstanceScore`` rebuilt from a record's stored errors (misses are all-False)."""
    from tasks.scoring import InstanceScore
    from tasks.scoring.pose_errors import BOP_CORRECT_THRESHOLDS, VSD_TAUS
    from tasks.scoring.recall import correct_at_thresholds

    ths = BOP_CORRECT_THRESHOLDS
    if rec.get("vsd_errors") is not None:
        vsd, mssd, mspd = correct_at_thresholds(
            np.asarray(rec["vsd_errors"]), rec["mssd_mm"], rec["mspd_px"], rec["diameter_mm"], int(rec["width"])
        )
    else:
        vsd = np.zeros((len(VSD_TAUS), len(ths)), dtype=bool)
        mssd = np.zeros(len(ths), dtype=bool)
        mspd = np.zeros(len(ths), dtype=bool)
    return InstanceScore(
        scene_id=int(rec["decile"]),
        im_id=int(rec["index"]),
        gt_id=0,
        obj_id=int(rec["obj_id"]),
        visib_fract=float(rec["visib_fract"]),
        vsd_correct=vsd,
        mssd_correct=mssd,
        mspd_correct=mspd,
        has_estimate=rec.get("vsd_errors") is not None,
    )


def _pick_summary(recs: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
    picks = [r for r in recs if r.get("pick") is not None]
    if not picks:
        return None
    per_decile: list[dict[str, Any] | None] = []
    for d in range(N_DECILES):
        sel = [r for r in picks if r["achieved_decile"] == d]
        per_decile.append(
            None if not sel else {"count": len(sel), "success_rate": float(np.mean([r["pick"]["success"] for r in sel]))}
        )
    return {"count": len(picks), "success_rate": float(np.mean([r["pick"]["success"] for r in picks])), "per_decile": per_decile}


def summarize_records(records: Iterable[Mapping[str, Any]], methods: Sequence[str]) -> dict[str, Any]:
    """Per-method AR / UAR / per-decile AR (by achieved visibility), pick success and latency."""
    from tasks.scoring import summarize

    by_method: dict[str, list[Mapping[str, Any]]] = {}
    skipped: dict[str, int] = {}
    hidden: dict[str, int] = {}
    for rec in records:
        if rec.get("status") == "no_scene":
            skipped[rec["instance_id"]] = 1
            continue
        if float(rec.get("visib_fract", 1.0)) <= 0.0:  # not a target under the UAR / BOP rules
            hidden[rec["instance_id"]] = 1
            continue
        by_method.setdefault(rec["method"], []).append(rec)
    out: dict[str, Any] = {"methods": {}, "scenes_not_generated": sorted(skipped), "fully_hidden_targets": sorted(hidden)}
    for method in methods:
        recs = sorted(by_method.get(method, []), key=lambda r: r["key"])
        if method == ORACLE or not recs:
            continue
        scores = summarize([_instance_score(r) for r in recs], preset="uar", n_estimates=sum(r["status"] == "ok" for r in recs))
        js = scores.to_json()
        latencies = [r["timings_s"]["total"] for r in recs if r.get("timings_s", {}).get("total") is not None]
        out["methods"][method] = {
            "n_instances": len(recs),
            "n_no_estimate": sum(r["status"] != "ok" for r in recs),
            **{k: js[k] for k in ("ar", "ar_vsd", "ar_mssd", "ar_mspd", "uar", "uar_vsd", "uar_mssd", "uar_mspd")},
            "per_decile": [None if d["count"] == 0 else {k: d[k] for k in ("count", "ar", "ar_vsd", "ar_mssd", "ar_mspd")}
                           for d in js["per_decile"]],
            "empty_deciles": js["empty_deciles"],
            "pick": _pick_summary(recs),
            "latency_s": None if not latencies else {"median": float(np.median(latencies)), "p90": float(np.percentile(latencies, 90))},
        }
    oracle = by_method.get(ORACLE, [])
    out["oracle_pick"] = _pick_summary(oracle)
    return out


# ---------------------------------------------------------------------------------------------
# driver


def _check_resume(out: Path, config: SweepConfig) -> None:
    """Refuse a folder holding records of a sweep with other outcome settings; a folder whose saved
    settings have no records yet (an earlier start that failed) takes the new settings."""
    saved_path = out / "sweep_config.json"
    if not saved_path.exists():
        return
    import json

    records = out / "records.jsonl"
    if not records.is_file() or not records.read_bytes().strip():
        logger.info("%s: no records yet; the saved settings are replaced by this run's", out)
        return
    try:
        saved = json.loads(saved_path.read_text(encoding="utf-8"))
        theirs = SweepConfig.from_dict(saved).outcome_fields()
    except (json.JSONDecodeError, TasksError) as exc:
        raise TasksError(f"{saved_path} is unreadable ({exc}); it belongs to the records beside it: choose another --out") from exc
    mine = config.outcome_fields()
    if theirs != mine:
        diff = {k: (theirs[k], mine[k]) for k in mine if theirs.get(k) != mine[k]}
        raise TasksError(
            f"{out} holds a sweep with different settings {diff} (saved, requested); "
            "resume with the same settings or choose another --out"
        )


def validate_sweep(config: SweepConfig) -> list[str]:
    """Everything a sweep needs, checked before its folder is claimed: the object pool, every
    method (a plug-in imports, a learned method's weights load), the grasp planner. Returns the pool."""
    pool = default_pool(config)
    for method in config.methods:
        from tasks.methods import build_estimator

        build_estimator(method, config.weights.get(method), seed=config.seed)  # raises naming the problem
    _grasp_planner(config.grasp_planner)  # every worker loads it
    return pool


def run_sweep(config: SweepConfig, out_dir: str | os.PathLike[str], progress: bool = True) -> dict[str, Any]:
    """Run (or resume) a sweep; writes every output under ``out_dir`` and returns the summary."""
    from tasks.report import markdown_report, write_plots

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise TasksError(f"--out {out} is a file; a sweep writes a folder")
    pool = validate_sweep(config)  # before the folder is claimed: a failed start leaves no settings behind
    out.mkdir(parents=True, exist_ok=True)
    _check_resume(out, config)
    write_json_atomic(out / "sweep_config.json", config.to_dict())
    tasks = plan_instances(config, pool)
    store = RecordStore(out / "records.jsonl")
    wanted = list(config.methods) + ([ORACLE] if config.pick else [])
    todo = [(t, [m for m in wanted if f"{t.instance_id}/{m}" not in store]) for t in tasks]
    todo = [(t, ms) for t, ms in todo if ms]
    logger.info("sweep: %d instances planned, %d records done, %d instances to run", len(tasks), len(store), len(todo))

    recorder = None
    if config.rerun:
        from tasks.rerun_log import SweepRecorder

        # a fresh recording id per run: a resumed run's file opens beside the earlier one
        recorder = SweepRecorder(out / "sweep.rrd.partial", recording_name=f"{out.name} {time.strftime('%Y-%m-%d %H:%M:%S')}")
    # the instance time is the scene's place in the plan, so that a resumed run's scenes do not
    # start again at 0; scenes are logged in plan order although workers finish out of order
    plan_step = {t.instance_id: i for i, t in enumerate(tasks)}
    if recorder is not None:
        recorder.expect(plan_step[t.instance_id] for t, _ in todo)

    def handle(task: InstanceTask, records: list[dict[str, Any]], logs: list[Any]) -> None:
        for rec in records:
            store.add(rec)
        if recorder is not None:
            step = plan_step[task.instance_id]
            recorder.submit(step, [dataclasses.replace(item, instance_index=step) for item in logs])

    bar = tqdm(total=len(todo), desc="sweep", unit="instance", disable=not progress)
    try:
        if config.workers <= 1 or len(todo) <= 1:
            _worker_init(config, pool)
            for task, methods in todo:
                handle(task, *_worker_run(task, methods))
                bar.update(1)
        else:
            ctx = get_context("spawn")  # torch and the GL contexts do not survive fork
            with ProcessPoolExecutor(max_workers=config.workers, mp_context=ctx, initializer=_worker_init,
                                     initargs=(config, pool)) as executor:
                pending: dict[Future, InstanceTask] = {}
                queue = list(todo)
                while queue or pending:
                    while queue and len(pending) < 2 * config.workers:
                        task, methods = queue.pop(0)
                        pending[executor.submit(_worker_run, task, methods)] = task
                    done, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in done:
                        handle(pending.pop(fut), *fut.result())
                        bar.update(1)
    finally:
        bar.close()
        if recorder is not None:
            recorder_close(recorder, out, store, config)

    summary = summarize_records(store, wanted)
    summary["config"] = config.to_dict()
    write_json_atomic(out / "summary.json", summary)
    (out / "results.md").write_text(markdown_report(summary), encoding="utf-8")
    write_plots(summary, out)
    return summary


def recorder_close(recorder: Any, out: Path, store: RecordStore, config: SweepConfig) -> None:
    """Add the per-decile bar charts, close the recording and compact it into place."""
    try:
        summary = summarize_records(store, list(config.methods) + ([ORACLE] if config.pick else []))
        for method, m in summary["methods"].items():
            recorder.log_decile_scalars(method, [None if d is None else d["ar"] for d in m["per_decile"]], "ar")
            if m.get("pick"):
                recorder.log_decile_scalars(method, [None if d is None else d["success_rate"] for d in m["pick"]["per_decile"]], "pick")
    except TasksError:
        pass  # nothing scored yet: the recording keeps what was logged
    recorder.close()
    from tasks.rerun_log import optimize_recording

    partial = out / "sweep.rrd.partial"
    final = out / "sweep.rrd"
    if final.exists():  # a resumed run: keep earlier instances' recording beside the new one
        stamp = time.strftime("%Y%m%d-%H%M%S")
        os.replace(final, out / f"sweep.{stamp}.rrd")
    # the logged file has a few small chunks per entity and step; the viewer loads the compacted one faster
    if optimize_recording(partial, out / "sweep.rrd.optimized"):
        os.replace(out / "sweep.rrd.optimized", final)
        partial.unlink()
    else:
        os.replace(partial, final)
