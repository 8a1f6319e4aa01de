"""The worker side of a sweep: one process (or actor) builds its environment, estimators and
object models once, then runs work items: a scene, generated once, evaluated in each of its
sensor cells by each method, scored and (with ``pick``) grasped.

A work item's records depend only on (seed, decile, index, factors) and the methods' own seeds,
never on which worker ran it or what it ran before.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import signal
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tasks.errors import TasksError
from tasks.evaluation.sensor import SensorFactors, apply_sensor
from tasks.sweep.config import ORACLE, SweepConfig
from tasks.sweep.plan import InstanceTask, WorkItem, factor_values, record_key, sweep_library
from tasks.sweep.records import SweepRecord

__all__ = ["InstanceRunner", "grasp_planner", "STILL_RUNNING_LOG_S", "WORKER_MEMORY_GB"]

logger = logging.getLogger(__name__)

#: An estimate still running after this many seconds is logged (and again every as many), so a
#: stuck plug-in shows which instance it is on instead of stalling the sweep without a word.
STILL_RUNNING_LOG_S = 60.0
#: Resident memory of one worker (renderers, environment, estimators, object models), measured
#: with the default methods at 640 x 480; named when ``--workers`` asks for more than the CPUs.
WORKER_MEMORY_GB = 1.1


_UNARMED_NOTED: list[bool] = []


@dataclass(frozen=True)
class _Estimate:
    """A method's outcome on one sensed scene: the pose (None: a miss, with its status and reason),
    the stage timings and the estimator's diagnostics for the recording."""

    R: np.ndarray | None
    t_mm: np.ndarray | None
    score: float | None
    status: str
    reason: str
    timings_s: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def miss(cls, status: str, reason: str, timings_s: dict[str, float] | None = None,
             extra: dict[str, Any] | None = None) -> _Estimate:
        return cls(None, None, None, status, reason, timings_s or {}, extra or {})


class EstimateTimeout(BaseException):
    """Raised in the estimating thread when ``estimate_timeout`` runs out. A BaseException, so an
    estimator's own ``except Exception`` cannot swallow it."""


@contextlib.contextmanager
def _watched(what: str, timeout_s: float | None) -> Iterator[None]:
    """Log "still on ..." while the body runs past ``STILL_RUNNING_LOG_S``; with ``timeout_s``,
    raise EstimateTimeout in the body after that many seconds.

    The hard limit is a SIGALRM timer, so it needs the process's main thread (where the local
    executor's workers and the in-process run estimate); elsewhere only the log line is given.
    Python handles a signal between bytecodes: a single long native call (one torch op) ends first.
    An alarm another component had set is re-armed afterwards with the time it had left."""
    done = threading.Event()
    t0 = time.perf_counter()

    def watch() -> None:
        while not done.wait(STILL_RUNNING_LOG_S):
            logger.warning("sweep: still on %s (%.0f s)", what, time.perf_counter() - t0)

    threading.Thread(target=watch, name="estimate-watchdog", daemon=True).start()
    armed = timeout_s is not None and threading.current_thread() is threading.main_thread()
    if timeout_s is not None and not armed and not _UNARMED_NOTED:
        _UNARMED_NOTED.append(True)  # once per process, not per estimate
        logger.warning("estimate_timeout needs the worker's main thread (an alarm signal); this worker runs estimates on "
                       "another, so they are not stopped, only logged while they run")
    state = {"armed": armed}

    def on_alarm(signum: int, frame: Any) -> None:
        if state["armed"]:  # not once the body has returned: its result stands
            raise EstimateTimeout

    previous: Any = None
    earlier = (0.0, 0.0)
    if armed:
        previous = signal.signal(signal.SIGALRM, on_alarm)
        earlier = signal.setitimer(signal.ITIMER_REAL, float(timeout_s))  # type: ignore[arg-type]
    try:
        yield
    finally:
        state["armed"] = False
        done.set()
        if armed:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
            signal.signal(signal.SIGALRM, previous)
            if earlier[0] > 0:
                signal.setitimer(signal.ITIMER_REAL, max(earlier[0] - (time.perf_counter() - t0), 1e-3), earlier[1])


class InstanceRunner:
    """Runs work items with resources built once (env, renderer, estimators, object models)."""

    def __init__(self, config: SweepConfig, pool: Sequence[str]) -> None:
        import torch

        torch.set_num_threads(1)  # one thread per worker process; the pool uses the cores
        from sim_scenes.mesh_render import MeshRenderer
        from tasks.methods import build_estimator

        self.config = config
        self.library = sweep_library(config)
        env_kwargs = {"width": config.width, "height": config.height, "objects": list(pool), "library": self.library}
        if config.pick:
            from tasks.envs.pick_env import OccludedPickEnv

            self.env: Any = OccludedPickEnv(robot=config.robot, **env_kwargs)
        else:
            from tasks.envs.pose_env import OccludedPoseEnv

            self.env = OccludedPoseEnv(**env_kwargs)
        self.renderer = MeshRenderer()
        self.estimators = {m: build_estimator(m, config.weights.get(m), seed=config.seed) for m in config.methods}
        self.planner = grasp_planner(config.grasp_planner, seed=config.seed)
        self._object_models: dict[int, Any] = {}
        self._scoring_models: dict[int, Any] = {}
        self._grasp_action: Mapping[str, Any] | None = None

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
        return self.env.reset(
            seed=task.seed, options={"visibility": task.band, "object": task.target, "distractors": task.distractors}
        )

    def run(self, item: WorkItem) -> tuple[list[SweepRecord], list[Any]]:
        """Every record of ``item`` (and its rerun log items, when the sweep records)."""
        from sim_scenes.errors import SimScenesError
        from tasks.scoring import visibility_decile

        task = item.task

        def planned(method: str, cell: Any, status: str, reason: str, **scene: Any) -> SweepRecord:
            cell = None if method == ORACLE else cell
            return SweepRecord(
                key=record_key(task, cell, method), instance_id=task.instance_id, method=method, decile=task.decile,
                index=task.index, scene_seed=task.seed, requested_visibility=None if task.band is None else tuple(task.band),
                target=task.target, factors=factor_values(task, cell), status=status, reason=reason, **scene,
            )

        t0 = time.perf_counter()
        try:
            obs, info = self._reset(task)
        except (SimScenesError, TasksError) as exc:
            reason = f"scene could not be generated: {exc}"
            return [planned(m, cell, "no_scene", reason) for cell, methods in item.cells for m in methods], []
        scene_s = time.perf_counter() - t0
        frame = self.env.frame
        target = frame.target
        obj_id = int(target.obj_id)
        scene_seed = int(info["scene_config"]["seed"])
        scene = {
            "obj_id": obj_id,
            "obj_name": info["obj_name"],
            "visib_fract": float(target.visib_fract),
            "achieved_decile": visibility_decile(target.visib_fract),
            "width_px": int(frame.width),
            "diameter_mm": float(self.library.get(obj_id).model_info.diameter_mm),
            "scene_s": scene_s,
        }
        model = self.object_model(obj_id)
        records: list[SweepRecord] = []
        logs: list[Any] = []
        fresh = True  # the pick physics is as reset left it
        for cell, methods in item.cells:
            depth_m, mask = apply_sensor(obs["depth"], obs["mask"], cell, scene_seed)
            sensed = {**obs, "depth": depth_m, "mask": mask}
            detection = None
            if cell.masks == "detector" and any(m != ORACLE for m in methods):
                detection = self._detect(sensed, frame, obj_id)
                sensed["mask"] = detection.pop("mask")
            cell_logs = []
            for method in methods:
                oracle = method == ORACLE
                if oracle:
                    est = _Estimate(target.R_cam_obj, target.t_cam_obj_mm, 1.0, "ok", "")
                elif detection is not None and sensed["mask"] is None:
                    est = _Estimate.miss("not_detected", "the detector found no instance of the target's object")
                else:
                    est = self._estimate(method, sensed, model, obj_id, record_key(task, cell, method))
                timings = est.timings_s
                detected = None
                if detection is not None and not oracle:
                    detected = {k: v for k, v in detection.items() if k != "detect_s"}
                    timings = {**timings, "detect": detection["detect_s"]}
                rec = planned(method, cell, est.status, est.reason, **scene, timings_s=timings, detection=detected,
                              **(self._score(est, frame, obj_id) if est.R is not None else {"correctness": 0.0}))
                path = None
                self._grasp_action = None  # the grasp _execute ran, drawn in the recording
                if self.config.pick:
                    if not fresh:
                        self.env.restart_episode()  # the same frame's physics, rebuilt: no new scene
                    pick, path = self._pick(est.R, est.t_mm, sensed, oracle)
                    fresh = False
                    rec = dataclasses.replace(rec, pick=pick)
                records.append(rec)
                if self.config.rerun and not oracle:
                    cell_logs.append(self._log_item(task, cell, rec, frame, sensed, model, est, path, self._grasp_action))
            if cell_logs:
                logs.append((cell, cell_logs))
        return records, logs

    def _detect(self, sensed: Mapping[str, Any], frame: Any, obj_id: int) -> dict[str, Any]:
        """The target's mask from ``rgbd-templates`` on the sensed image: the best detection of its
        object among the scene's objects (the candidates a BOP targets list names), chosen without
        the ground truth; returns mask (None: not detected), score, IoU with the GT visible mask, time."""
        from waldo.detection import detect_scene_objects, match_target

        t0 = time.perf_counter()
        detections = detect_scene_objects(
            sensed["rgb"], sensed["depth"], sensed["K"], (inst.obj_id for inst in frame.instances), self.object_model
        )
        match = match_target(detections, obj_id, np.asarray(frame.target.mask_visib, dtype=bool))
        det = match.detection
        return {"mask": None if det is None else np.asarray(det.mask, dtype=bool),
                "score": None if det is None else float(det.score), "iou": match.iou,
                "detections": len(detections), "detect_s": time.perf_counter() - t0}

    def _estimate(self, method: str, obs: Mapping[str, Any], model: Any, obj_id: int, key: str) -> _Estimate:
        from waldo.errors import WaldoError
        from waldo.types import NoEstimate, Observation

        observation = Observation(
            rgb=obs["rgb"], depth_m=obs["depth"], K=obs["K"], mask=np.asarray(obs["mask"], dtype=bool), obj_id=obj_id
        )
        estimator = self.estimators[method]
        t0 = time.perf_counter()
        timeout_s = self.config.estimate_timeout
        try:
            with _watched(f"instance {key}", timeout_s):
                result = estimator.estimate(observation, model)
        except EstimateTimeout:
            wall = time.perf_counter() - t0
            # stopped mid-estimate, its state is unknown: the next instance gets a fresh one
            from tasks.methods import build_estimator

            self.estimators[method] = build_estimator(method, self.config.weights.get(method), seed=self.config.seed)
            logger.warning("sweep: %s stopped after %.1f s (estimate_timeout %g s), recorded as a miss", key, wall, timeout_s)
            reason = f"timeout: the estimate took longer than estimate_timeout={timeout_s:g} s and was stopped"
            return _Estimate.miss("timeout", reason, {"total": wall})
        except WaldoError as exc:
            result = NoEstimate(obj_id=obj_id, reason=f"{type(exc).__name__}: {exc}")
        except Exception as exc:  # noqa: BLE001 - one failing instance (e.g. a user's estimator) must not end the sweep
            logger.warning("%s raised on %s: %s: %s (recorded as a miss)", method, observation.obj_id, type(exc).__name__, exc)
            wall = time.perf_counter() - t0
            return _Estimate.miss("estimator_error", f"{type(exc).__name__}: {exc}", {"total": wall})
        wall = time.perf_counter() - t0
        diag = getattr(estimator, "last_diagnostics", None)  # waldo.types.EstimateDiagnostics, if offered
        extra: dict[str, Any] = {}
        if diag is not None:
            extra = {"obs_points_cam_mm": diag.obs_points_cam_mm, "obs_prob_bg": diag.obs_prob_bg,
                     "hypotheses": list(diag.hypotheses)}
        from tasks.plugins import estimate_result_problem
        from tasks.scoring.pose_checks import pose_problem, scale_problem

        # the check `estimate` applies too, and the rules `score` applies to a results CSV, at the
        # source: a return that cannot be scored is a miss with its reason (a NaN pose used to end
        # the sweep in the scorer, a list of dicts gave "R has shape ()")
        checked = estimate_result_problem(result, estimator, method)
        if checked is not None:
            status, problem = checked
            timings = {"total": wall, **(result.timings_s if isinstance(result, NoEstimate) else {})}
            if status == "invalid_estimate":
                logger.warning("%s on %s: invalid estimate (%s), recorded as a miss", method, observation.obj_id, problem)
            return _Estimate.miss(status, problem, timings, extra)
        best = result[0]
        score = float(best.score)
        extra.setdefault("hypotheses", [(e.R_cam_obj, e.t_cam_obj_mm) for e in result[1:]
                                        if pose_problem(e.R_cam_obj, e.t_cam_obj_mm) is None])
        timings = {"total": wall, **{k: float(v) for k, v in getattr(best, "timings_s", {}).items()}}
        # a unit or scale mistake is scored as given, with the warning as the record's reason
        reason = scale_problem(best.t_cam_obj_mm, model.diameter_mm, observation.depth_m, observation.mask) or ""
        if reason:
            logger.warning("%s on %s: implausible translation: %s", method, observation.obj_id, reason)
        return _Estimate(np.asarray(best.R_cam_obj), np.asarray(best.t_cam_obj_mm), score, "ok", reason, timings, extra)

    def _score(self, est: _Estimate, frame: Any, obj_id: int) -> dict[str, Any]:
        """The ``SweepRecord`` fields of a pose estimate: the pose and its BOP19 errors and recalls."""
        from tasks.scoring import pose_correctness, symmetries_digest

        if est.R is None or est.t_mm is None or est.score is None:
            raise TasksError(f"a miss ({est.status}) has no pose to score")  # run() scores poses only
        # scored against the exact rendered depth: the errors judge the pose, not the sensor
        pc = pose_correctness(est.R, est.t_mm, frame.target, self.scoring_model(obj_id), frame.K, frame.depth_m, self.renderer)
        return {
            "symmetries_digest": symmetries_digest(self.library.get(obj_id).model_info),
            "R": tuple(np.asarray(est.R, dtype=np.float64).reshape(9).tolist()),
            "t_mm": tuple(np.asarray(est.t_mm, dtype=np.float64).reshape(3).tolist()),
            "score": float(est.score),
            "vsd_errors": tuple(float(v) for v in pc.vsd_errors),
            "mssd_mm": float(pc.mssd_mm),
            "mspd_px": float(pc.mspd_px),
            "ar_vsd": pc.ar_vsd,
            "ar_mssd": pc.ar_mssd,
            "ar_mspd": pc.ar_mspd,
            "correctness": pc.correctness,
        }

    def _pick(self, R: np.ndarray | None, t: np.ndarray | None, sensed: Mapping[str, Any] | None = None,
              oracle: bool = False) -> tuple[dict[str, Any], np.ndarray | None]:
        if self.config.grasp_planner is not None and not oracle:
            return self._pick_planned(R, t, sensed or {})
        if R is None:
            return {"success": False, "reason": "no pose estimate"}, None
        env = self.env
        pose = _Pose(np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64))
        try:
            # the oracle row is always the built-in planner on the true pose, beside any --grasp-planner
            planner = self.planner if self.config.grasp_planner is None else _builtin_grasp_from_pose()
            grasp = planner(pose, env.target_asset, env.frame.T_world_cam, env.table_top_z_mm)
        except (TasksError, ValueError) as exc:
            return {"success": False, "reason": f"grasp planning failed: {exc}"}, None
        if grasp is None:
            return {"success": False, "reason": "no executable grasp for this pose"}, None
        return self._execute(grasp.to_action() if hasattr(grasp, "to_action") else grasp)

    def _pick_planned(self, R: np.ndarray | None, t: np.ndarray | None,
                      sensed: Mapping[str, Any]) -> tuple[dict[str, Any], np.ndarray | None]:
        """A pick with ``--grasp-planner``: the planner gets what the method saw (the sensed depth and
        mask) and its pose estimate, if any; a model-free planner needs none."""
        from tasks.grasping.planners import GraspRequest, run_planner

        env = self.env
        mask = sensed.get("mask")
        request = GraspRequest(
            rgb=sensed.get("rgb", env.frame.rgb), depth_m=sensed.get("depth", env.frame.depth_m), K=env.frame.K,
            T_world_cam_mm=env.frame.T_world_cam, table_z_mm=env.table_top_z_mm,
            target_mask=None if mask is None else np.asarray(mask, dtype=bool),
            pose=None if R is None else _Pose(np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)),
            object_model=env.target_asset, seed=self.config.seed,
        )
        outcome = run_planner(self.planner, request)
        plan = {"status": outcome.status, "reason": outcome.reason, "plan_s": outcome.plan_s, "grasps": len(outcome.grasps)}
        if outcome.best is None:
            return {"success": False, "reason": f"{outcome.status}: {outcome.reason}", "planner": self.config.grasp_planner,
                    "plan": plan}, None
        best = outcome.best
        extra: dict[str, Any] = {}
        if self.config.robot != "floating":
            # of the ranked grasps the first the arm reaches; none reachable: the best, which fails as unreachable
            k = env.first_reachable([g.to_action() for g in outcome.grasps])
            best = best if k is None else outcome.grasps[k]
            extra["grasp_rank"] = k
        pick, path = self._execute(best.to_action())
        return {**pick, "planner": self.config.grasp_planner, "plan": plan, **extra}, path

    def _execute(self, action: Any) -> tuple[dict[str, Any], np.ndarray | None]:
        env = self.env
        self._grasp_action = action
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
        if "robot" in info:  # the arm's picks say so; the floating gripper's records stay as they were
            pick["robot"] = info["robot"]
        trajectory = info.get("gripper_path_world_m")
        return pick, None if trajectory is None else np.asarray(trajectory)

    def _log_item(self, task: InstanceTask, cell: SensorFactors, rec: SweepRecord, frame: Any,
                  sensed: Mapping[str, Any], model: Any, est: _Estimate,
                  path: np.ndarray | None, grasp_action: Mapping[str, Any] | None = None) -> Any:
        from tasks.recording.scene import GraspPose, SceneObject, TableBox
        from tasks.recording.sweep import InstanceLog

        names = [self.library.get(int(inst.obj_id)).name for inst in frame.instances]
        vsd = rec.vsd_errors
        metrics = {"correctness": rec.correctness, "mssd_mm": rec.mssd_mm, "mspd_px": rec.mspd_px,
                   "vsd": None if not vsd else float(np.mean(vsd))}
        R, t, extra = est.R, est.t_mm, est.extra
        return InstanceLog(
            instance_index=0,  # the scene's place in the plan, set by run_sweep
            method=rec.method,
            rgb=frame.rgb,
            depth_m=sensed["depth"],  # what the estimator saw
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
            model_name=str(rec.obj_name or task.target),
            visib_fract=rec.visib_fract,
            status=rec.status,
            reason=rec.reason,
            metrics=metrics,
            pick=rec.pick,
            factors=factor_values(task, cell),
            scene_objects=tuple(SceneObject(names[i], inst.R_cam_obj, inst.t_cam_obj_mm)
                                for i, inst in enumerate(frame.instances) if i != frame.target_index),
            table=TableBox.from_scene_meta(frame.meta),
            grasp=None if grasp_action is None else GraspPose.from_action(grasp_action),
        )


@dataclass(frozen=True)
class _Pose:
    R_cam_obj: np.ndarray
    t_cam_obj_mm: np.ndarray


def _builtin_grasp_from_pose() -> Any:
    from tasks.grasping.candidates import grasp_from_pose

    return grasp_from_pose


def grasp_planner(spec: str | None, seed: int = 0) -> Any:
    """Without ``--grasp-planner``, ``tasks.grasping.candidates.grasp_from_pose`` (today's picks, records
    unchanged); else the planner it names (``tasks.grasping.planners.load_planner``: ``pose``,
    ``antipodal`` or ``package.module:Name``), raising ``PluginError`` naming a bad one."""
    if spec is None:
        return _builtin_grasp_from_pose()
    from tasks.grasping.planners import load_planner

    return load_planner(spec, seed=seed)
