"""Rerun recordings of declutter runs (``waldo-bench declutter --rerun``): ``DIR/declutter.rrd``.

One ``grasp`` timeline step per step of every episode (a grasp, or the last look at a table on
which the planner found none), numbered through the run in episode order, with an ``episode``
timeline beside it. Workers finish episodes out of order; ``DeclutterRecorder.expect`` +
``submit`` log them in episode order anyway, and a resumed run numbers on after the episodes
its folder already holds. Each step shows what the planner saw (RGB, depth, segmentation, the
RGB-D cloud), the objects on the table at their ground-truth poses (each in its own colour, the
one its visibility curve has), the table, the executed grasp (gripper glyph and TCP waypoints,
green when it held an object, red when it failed), a label with the outcome, and scalars: every
remaining object's visible fraction and the grasp's success. The entity layout is the sweep
recordings' (``tasks.recording.blueprint``); the shared parts are in ``tasks.recording.scene``.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from tasks.recording import blueprint as bp
from tasks.recording.scene import (
    CLOUD_MAX_POINTS,
    GraspPose,
    InOrder,
    MeshInstances,
    MutedObjects,
    OrderedRecording,
    SceneObject,
    TableBox,
    log_camera,
    log_cloud,
    log_grasp,
    log_table,
)

__all__ = ["DeclutterRecorder", "DeclutterStepLog", "step_log"]

#: The grasp glyph's colour: held an object / failed.
HELD_RGB = (40, 160, 60)
FAILED_RGB = (200, 70, 30)
_OBJECT_ALPHA = 170


@dataclass(frozen=True)
class DeclutterStepLog:
    """One step of an episode as the recording shows it: the frame the planner saw (camera frame
    poses in mm, as ``tasks.recording.sweep.InstanceLog``), the objects on the table, the executed
    grasp (None: the planner found none) and ``outcome``, the step's record
    (``tasks.grasping.declutter``: ``plan``, ``success``, ``reason``, ``grasped``, ``aimed``, ...)."""

    episode: int
    step: int
    rgb: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray
    T_world_cam_mm: np.ndarray
    segmentation: np.ndarray
    objects: tuple[SceneObject, ...]
    grasp: GraspPose | None = None
    outcome: Mapping[str, Any] = field(default_factory=dict)


def step_log(episode: int, step: int, frame: Any, action: Mapping[str, Any] | None,
             outcome: Mapping[str, Any]) -> DeclutterStepLog:
    """The log of one step from the ``sim_scenes.types.Frame`` the planner saw and the action run."""
    return DeclutterStepLog(
        episode=int(episode), step=int(step), rgb=np.asarray(frame.rgb), depth_m=np.asarray(frame.depth_m),
        K=np.asarray(frame.K), T_world_cam_mm=np.asarray(frame.T_world_cam),
        segmentation=np.asarray(frame.segmentation),
        objects=tuple(SceneObject(str(inst.name), np.asarray(inst.R_cam_obj), np.asarray(inst.t_cam_obj_mm))
                      for inst in frame.instances),
        grasp=None if action is None else GraspPose.from_action(action),
        outcome=dict(outcome),
    )


class DeclutterRecorder(OrderedRecording):
    """Writes one ``.rrd`` file for a declutter run (see the module docstring).

    ``object_mesh(name) -> (vertices_mm, faces)``: the objects' meshes; ``table``: the table.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        object_mesh: Callable[[str], tuple[np.ndarray, np.ndarray]],
        table: TableBox | None = None,
        recording_name: str | None = None,
        application_id: str = "waldo-bench",
        cloud_max_points: int = CLOUD_MAX_POINTS,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.recording_id = f"declutter-{uuid.uuid4()}"
        self._rec = rr.RecordingStream(application_id, recording_id=self.recording_id)
        self._rec.set_log_time_enabled(False)
        self._rec.save(str(self.path))
        if recording_name:
            self._rec.send_recording_name(recording_name)
        self._rec.log(bp.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._table = table
        self._centre_m = np.array([0.0, 0.0, 0.0 if table is None else table.top_z_m])
        self._meshes = MeshInstances(self._rec, "grasp")
        self._objects = MutedObjects(self._meshes, object_mesh)
        self._cloud_max_points = int(cloud_max_points)
        self._in_order = InOrder(self._log_episode)
        self._n_steps: dict[int, int] = {}  # episode -> steps, of every episode before the next one logged
        self._visibility: set[str] = set()  # visibility entities that have a curve
        self._styled: set[str] = set()
        self._blueprint_sent = False
        self._grasp_entities: set[str] = set()
        self.n_steps_logged = 0

    def expect(self, episodes: Iterable[int], done_steps: Mapping[int, int] | None = None) -> None:
        """The episodes ``submit`` will receive, in the order to log them; ``done_steps``: episode
        -> steps of the episodes the folder already holds (the numbering goes on after them)."""
        self._n_steps = {int(k): int(v) for k, v in (done_steps or {}).items()}
        self._in_order.expect(episodes)

    def submit(self, episode: int, logs: Sequence[DeclutterStepLog]) -> None:
        """One episode's steps, in any episode order."""
        self._in_order.submit(episode, list(logs))

    def _log_episode(self, episode: int, logs: list[DeclutterStepLog]) -> None:
        first = sum(n for e, n in self._n_steps.items() if e < episode)
        self._n_steps[episode] = len(logs)
        for k, log in enumerate(logs):
            self._log_step(first + k, log)

    def _log_step(self, index: int, log: DeclutterStepLog) -> None:
        rec = self._rec
        rec.set_time("grasp", sequence=index)
        rec.set_time("episode", sequence=log.episode)
        self.n_steps_logged += 1
        names = [o.name for o in log.objects]
        if not self._blueprint_sent:  # the 3D view starts at the workspace, from the camera's side
            camera_m = np.asarray(log.T_world_cam_mm, dtype=np.float64)[:3, 3] / 1000.0
            rec.send_blueprint(bp.declutter_blueprint(eye=bp.eye_near(self._centre_m, camera_m, 0.12)))
            self._blueprint_sent = True
        log_camera(rec, log.rgb, log.depth_m, log.K, log.T_world_cam_mm, log.segmentation, names)
        log_cloud(rec, log.rgb, log.depth_m, log.K, log.T_world_cam_mm, self._cloud_max_points)
        log_table(rec, self._table)
        self._meshes.begin_step(index, self._centre_m)
        self._objects.place(log.objects, log.T_world_cam_mm, rgba=lambda name: (*bp.object_rgb(name), _OBJECT_ALPHA))
        self._meshes.end_step()
        logged: set[str] = set()
        if log.grasp is not None:
            rgb = HELD_RGB if log.outcome.get("success") else FAILED_RGB
            logged = log_grasp(rec, bp.PLANNER, log.grasp, log.T_world_cam_mm, rgb)
        for stale in self._grasp_entities - logged:
            rec.log(stale, rr.Clear(recursive=False))
        self._grasp_entities = logged
        visib = {str(k): float(v) for k, v in (log.outcome.get("visib_fract") or {}).items()}
        shown = set()
        for name, value in visib.items():
            entity = f"{bp.METRICS}/visibility/{rr.escape_entity_path_part(name)}"
            shown.add(entity)
            self._scalar(entity, value, bp.object_rgb(name), f"{name} visible", points=False)
        for entity in self._visibility - shown:  # taken away: the curve stops (a Clear breaks the line)
            rec.log(entity, rr.Clear(recursive=False))
        self._visibility |= shown
        if "success" in log.outcome:
            self._scalar(f"{bp.METRICS}/grasp_success", 1.0 if log.outcome["success"] else 0.0, (60, 60, 60),
                         "grasp held", points=True)
        rec.log(bp.LABEL, rr.TextDocument(_label(index, log, visib), media_type="text/markdown"))

    def _scalar(self, entity: str, value: float, rgb: tuple, name: str, points: bool) -> None:
        if entity not in self._styled:
            self._styled.add(entity)
            style = rr.SeriesPoints(colors=[rgb], names=[name], marker_sizes=[4.0]) if points else rr.SeriesLines(colors=[rgb], names=[name])
            self._rec.log(entity, style, static=True)
        self._rec.log(entity, rr.Scalars(value))

    def _final_blueprint(self) -> Any:
        return bp.declutter_blueprint()


def _label(index: int, log: DeclutterStepLog, visib: Mapping[str, float]) -> str:
    out = log.outcome
    plan = out.get("plan") or {}
    lines = [f"### episode {log.episode} · step {log.step}", "", f"run step {index} · planner **{plan.get('status', '?')}**"
             + (f" ({plan['grasps']} grasps, {plan['plan_s']:.2f} s)" if "grasps" in plan and "plan_s" in plan else "")
             + (f": {plan['reason']}" if plan.get("reason") else ""), ""]
    if "success" in out:
        aimed = out.get("aimed")
        before = out.get("aimed_visib_fract")
        result = f"held **{out.get('grasped')}**" if out["success"] else f"**failed**: {out.get('reason') or '?'}"
        lines.append(f"grasp: {result} · aimed at {aimed or '–'}"
                     + ("" if before is None else f" ({float(before):.2f} visible)"))
        if out.get("left_scene"):
            lines.append(f"fell off the workspace: {', '.join(out['left_scene'])}")
    else:
        lines.append("no grasp: the episode ends")
    lines += ["", "| object on the table | visible fraction |", "|---|---|"]
    lines += [f"| {name} | {value:.2f} |" for name, value in sorted(visib.items())]
    lines += ["", "Objects in their own colours (as their visibility curves); the grasp green when it held an object, "
              "red when it failed."]
    return "\n".join(lines)
