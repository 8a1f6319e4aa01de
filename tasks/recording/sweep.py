"""Rerun recordings of sweeps: what a user opens with ``rerun PATH.rrd``.

The entity layout and the default blueprint are in ``tasks.recording.blueprint``. One ``instance``
timeline step per scene, numbered by the scene's place in the sweep's plan (a resumed run's
recording continues the numbering instead of starting again at 0), with every method of the
scene at that step under ``/world/<method>``. Scene data (RGB, depth, segmentation, ground
truth, camera) is logged once per scene. Workers finish out of order; ``SweepRecorder.expect``
+ ``submit`` log scenes in plan order anyway.

Each object model is logged once, static, decimated with a quadric simplifier, with vertex
normals; each step only moves it (``tasks.recording.scene.MeshInstances``). Besides the target's
models each scene has the RGB-D cloud of the whole image, the other objects at their
ground-truth poses (translucent grey, coarser meshes, when the recorder has ``object_mesh``),
the table, and for each pick the gripper glyph at the executed grasp (``tasks.recording.scene``).

Reading back goes through ``read_recording`` / ``recorded_entity_paths`` only: rerun's read API
has moved often.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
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
    cam_points_to_world_m,
    log_camera,
    log_cloud,
    log_grasp,
    log_table,
    prepare_mesh,
    world_pose_m,
)

__all__ = [
    "InstanceLog",
    "RecordingContents",
    "SweepRecorder",
    "optimize_recording",
    "place_recording",
    "prepare_mesh",
    "read_recording",
    "recorded_entity_paths",
]

logger = logging.getLogger(__name__)

_HYPOTHESIS_POINTS = 200
# viridis at 0, 0.25, 0.5, 0.75, 1
_VIRIDIS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64)


#: Colours of the sensor factor levels in the per-instance plot.
_FACTOR_RGB = {"depth_noise": (150, 100, 40), "mask_noise": (40, 150, 150)}


@dataclass(frozen=True)
class InstanceLog:
    """Everything logged for one (instance, method).

    Poses are OpenCV camera frame with translation in mm; ``T_world_cam_mm`` likewise.
    ``obs_points_cam_mm`` (N, 3) with optional ``obs_prob_bg`` (N,) in [0, 1].
    ``hypotheses``: list of (R (3,3), t_mm (3,)). ``gripper_path_world_m``: (T, 3).
    ``instance_index`` is the scene's place in the plan (the ``instance`` time). The scene
    fields (rgb ... ``visib_fract``) are read from the first item of a scene. ``metrics``:
    e.g. ``correctness``, ``mssd_mm``, ``mspd_px``, ``vsd`` (shown in the label); ``pick``:
    the sweep's pick record (``success``, ``reason``, ...). ``factors``: the sweep cell's factor
    values (``distractors``, ``depth_noise``, ``mask_noise``), shown in the label, the sensor
    levels also plotted under ``metrics/factors``; ``depth_m`` is then the depth the estimator saw.
    ``scene_objects``: the scene's other objects at their ground-truth poses (scene data);
    ``table``: the table (scene data); ``grasp``: the grasp this method's pick executed.
    """

    instance_index: int
    method: str
    rgb: np.ndarray
    depth_m: np.ndarray
    segmentation: np.ndarray
    K: np.ndarray
    T_world_cam_mm: np.ndarray
    model_vertices_mm: np.ndarray
    model_faces: np.ndarray
    R_gt: np.ndarray
    t_gt_mm: np.ndarray
    R_est: np.ndarray | None = None
    t_est_mm: np.ndarray | None = None
    instance_names: Sequence[str] = ()
    obs_points_cam_mm: np.ndarray | None = None
    obs_prob_bg: np.ndarray | None = None
    hypotheses: Sequence[tuple[np.ndarray, np.ndarray]] = field(default_factory=tuple)
    gripper_path_world_m: np.ndarray | None = None
    label: str = ""
    instance_id: str = ""
    model_name: str = ""
    visib_fract: float | None = None
    status: str = ""
    reason: str = ""
    metrics: Mapping[str, float | None] = field(default_factory=dict)
    pick: Mapping[str, Any] | None = None
    factors: Mapping[str, Any] = field(default_factory=dict)
    scene_objects: Sequence[SceneObject] = ()
    table: TableBox | None = None
    grasp: GraspPose | None = None


@dataclass
class _Model:
    vertices_m: np.ndarray  # model frame, metres
    faces: np.ndarray
    normals: np.ndarray
    sample_m: np.ndarray  # a few hundred vertices for the hypotheses


def _colormap(values: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Viridis over the values' own range (a narrow span would otherwise be one colour)."""
    lo, hi = float(np.min(values)), float(np.max(values))
    x = np.zeros(len(values)) + 0.5 if hi - lo < 1e-9 else (values - lo) / (hi - lo)
    stops = np.linspace(0.0, 1.0, len(_VIRIDIS))
    rgb = np.stack([np.interp(x, stops, _VIRIDIS[:, c]) for c in range(3)], axis=1)
    return rgb.astype(np.uint8), lo, hi


def _fmt(value: Any, spec: str = ".2f") -> str:
    return "–" if value is None else format(float(value), spec)


class SweepRecorder(OrderedRecording):
    """Writes one ``.rrd`` file for a sweep; one ``instance`` timeline step per scene.

    ``recording_id`` defaults to a fresh UUID, so that two runs (or a run and its resumption)
    opened together stay two recordings.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        application_id: str = "waldo-bench",
        recording_id: str | None = None,
        recording_name: str | None = None,
        object_mesh: Callable[[str], tuple[np.ndarray, np.ndarray]] | None = None,
        cloud_max_points: int = CLOUD_MAX_POINTS,
    ) -> None:
        """``object_mesh(name) -> (vertices_mm, faces)``: the scene's other objects' meshes
        (None: they are not drawn); ``cloud_max_points``: the RGB-D cloud's size per scene."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.recording_id = recording_id or f"sweep-{uuid.uuid4()}"
        self._rec = rr.RecordingStream(application_id, recording_id=self.recording_id)
        self._rec.set_log_time_enabled(False)  # one timeline, ``instance``: wall-clock log time means nothing here
        self._rec.save(str(self.path))
        if recording_name:
            self._rec.send_recording_name(recording_name)
        self._blueprint_sent = False  # sent with the first scene, whose target the 3D view starts at
        self._rec.log(bp.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._models: dict[str, _Model] = {}
        self._meshes = MeshInstances(self._rec, "instance")
        self._muted = None if object_mesh is None else MutedObjects(self._meshes, object_mesh)
        self._cloud_max_points = int(cloud_max_points)
        self._methods: list[str] = []
        self._method_entities: dict[str, set[str]] = {}  # method -> per-step entities last logged
        self._styled: set[str] = set()
        self._in_order = InOrder(lambda _step, items: self.log_scene(items))
        self._n_scenes = 0

    # -- ordering ---------------------------------------------------------------------------

    def expect(self, steps: Iterable[int]) -> None:
        """The steps ``submit`` will receive, in the order they are to be logged."""
        self._in_order.expect(steps)

    def submit(self, step: int, items: Sequence[InstanceLog]) -> None:
        """Hand over one scene's items (possibly none) in any order; logs in ``expect`` order."""
        self._in_order.submit(step, list(items))

    # -- logging ------------------------------------------------------------------------------

    def log_instance(self, item: InstanceLog) -> None:
        """One method of one scene (a scene of its own)."""
        self.log_scene([item])

    def log_scene(self, items: Sequence[InstanceLog]) -> None:
        """All methods of one scene at one ``instance`` step; scene data from ``items[0]``."""
        if not items:
            return
        rec = self._rec
        scene = items[0]
        step = int(scene.instance_index)
        rec.set_time("instance", sequence=step)
        self._n_scenes += 1
        log_camera(rec, scene.rgb, scene.depth_m, scene.K, scene.T_world_cam_mm, scene.segmentation, scene.instance_names)
        log_cloud(rec, scene.rgb, scene.depth_m, scene.K, scene.T_world_cam_mm, self._cloud_max_points)
        log_table(rec, scene.table)
        model_key = self._model_key(scene)
        model = self._model(model_key, scene)
        R_gt, t_gt = world_pose_m(scene.T_world_cam_mm, scene.R_gt, scene.t_gt_mm)
        if not self._blueprint_sent:  # the 3D view starts near the first target (the table is small)
            camera_m = np.asarray(scene.T_world_cam_mm, dtype=np.float64)[:3, 3] / 1000.0
            radius_m = float(np.max(np.linalg.norm(model.vertices_m, axis=1)))
            rec.send_blueprint(bp.default_blueprint(eye=bp.eye_near(t_gt, camera_m, radius_m)))
            self._blueprint_sent = True
        meshes = self._meshes
        meshes.begin_step(step, t_gt)
        gt_entity = f"{bp.GROUND_TRUTH}/{model_key}"
        meshes.ensure(gt_entity, model.vertices_m, model.faces, model.normals, bp.GT_RGBA)
        meshes.place(gt_entity, R_gt, t_gt)
        if self._muted is not None:
            self._muted.place(scene.scene_objects, scene.T_world_cam_mm)
        if scene.visib_fract is not None:
            self._scalar(f"{bp.METRICS}/visibility", float(scene.visib_fract), (90, 90, 90), "visibility", points=False)
        for name, value in scene.factors.items():
            # the sensor levels (0-1 scale) beside visibility and correctness; clutter counts are in the label
            if value is not None and name in _FACTOR_RGB:
                self._scalar(f"{bp.METRICS}/factors/{name}", float(value), _FACTOR_RGB[name], name, points=True)

        for item in items:
            method = item.method
            if method not in self._methods:
                self._methods.append(method)
            root = bp.method_path(method)
            colour = bp.method_rgb(method)
            logged: set[str] = set()
            if item.R_est is not None and item.t_est_mm is not None:
                entity = f"{root}/estimate/{model_key}"
                meshes.ensure(entity, model.vertices_m, model.faces, model.normals, (*colour, 210))
                meshes.place(entity, *world_pose_m(scene.T_world_cam_mm, item.R_est, item.t_est_mm))
            if item.obs_points_cam_mm is not None and len(item.obs_points_cam_mm):
                pts = cam_points_to_world_m(scene.T_world_cam_mm, item.obs_points_cam_mm)
                if item.obs_prob_bg is not None and len(item.obs_prob_bg) == len(pts):
                    colors, _, _ = _colormap(np.asarray(item.obs_prob_bg, dtype=np.float64))
                else:
                    colors = np.tile(np.array([[120, 120, 120]], dtype=np.uint8), (len(pts), 1))
                rec.log(f"{root}/observation", rr.Points3D(pts.astype(np.float32), colors=colors, radii=0.0015))
                logged.add(f"{root}/observation")
            if item.hypotheses:
                hyps = [model.sample_m @ np.asarray(R, dtype=np.float64).T + np.asarray(t, dtype=np.float64).reshape(3) / 1000.0
                        for R, t in item.hypotheses]
                pts = cam_points_to_world_m(scene.T_world_cam_mm, np.concatenate(hyps) * 1000.0)
                light = tuple(int(0.5 * c + 0.5 * 255) for c in colour)  # paler than the estimate
                rec.log(f"{root}/hypotheses", rr.Points3D(pts.astype(np.float32), colors=[light], radii=0.0007))
                logged.add(f"{root}/hypotheses")
            has_path = item.gripper_path_world_m is not None and len(item.gripper_path_world_m) > 1
            if has_path:
                path = np.asarray(item.gripper_path_world_m, dtype=np.float32)
                rec.log(f"{root}/gripper_path", rr.LineStrips3D([path], colors=[bp.gripper_rgb(method)], radii=0.002))
                logged.add(f"{root}/gripper_path")
            if item.grasp is not None:
                # the executed wrist path, where there is one, says where the gripper went: no planned line beside it
                logged |= log_grasp(rec, root, item.grasp, scene.T_world_cam_mm, bp.gripper_rgb(method), waypoints=not has_path)
            for stale in self._method_entities.get(method, set()) - logged:
                rec.log(stale, rr.Clear(recursive=False))
            self._method_entities[method] = logged
            correctness = item.metrics.get("correctness")
            self._scalar(f"{bp.METRICS}/correctness/{bp.method_part(method)}",
                         0.0 if correctness is None else float(correctness), colour, f"{method} correctness", points=False)
            if item.pick is not None:
                self._scalar(f"{bp.METRICS}/pick/{bp.method_part(method)}",
                             1.0 if item.pick.get("success") else 0.0, bp.gripper_rgb(method), f"{method} pick", points=True)
        present = {it.method for it in items}
        for method in self._methods:  # a method without a record in this scene (a resumed run)
            if method not in present:
                for stale in self._method_entities.get(method, set()):
                    rec.log(stale, rr.Clear(recursive=False))
                self._method_entities[method] = set()
        meshes.end_step()
        rec.log(bp.LABEL, rr.TextDocument(self._label(items), media_type="text/markdown"))

    def _model_key(self, scene: InstanceLog) -> str:
        if scene.model_name:
            return rr.escape_entity_path_part(scene.model_name)
        import hashlib

        h = hashlib.sha1(np.ascontiguousarray(scene.model_vertices_mm, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(scene.model_faces, dtype=np.int64).tobytes())
        return f"model_{h.hexdigest()[:10]}"

    def _model(self, key: str, scene: InstanceLog) -> _Model:
        if key not in self._models:
            v, f, n = prepare_mesh(scene.model_vertices_mm, scene.model_faces)
            sample = v[:: max(1, len(v) // _HYPOTHESIS_POINTS)] / 1000.0
            self._models[key] = _Model(vertices_m=v / 1000.0, faces=f, normals=n, sample_m=sample)
        return self._models[key]

    def _scalar(self, entity: str, value: float, rgb: tuple, name: str, points: bool) -> None:
        if entity not in self._styled:
            self._styled.add(entity)
            style = rr.SeriesPoints(colors=[rgb], names=[name], marker_sizes=[4.0]) if points else rr.SeriesLines(colors=[rgb], names=[name])
            self._rec.log(entity, style, static=True)
        self._rec.log(entity, rr.Scalars(value))

    def _label(self, items: Sequence[InstanceLog]) -> str:
        scene = items[0]
        title = " · ".join(x for x in (scene.instance_id, scene.model_name) if x) or f"instance {scene.instance_index}"
        factors = " · ".join(f"{k} **{v:g}**" if isinstance(v, int | float) else f"{k} **{v}**"
                             for k, v in scene.factors.items() if v is not None)
        lines = [f"### {title}", "", f"visibility **{_fmt(scene.visib_fract)}** · instance step {scene.instance_index}"
                 + (f" · {factors}" if factors else ""), "",
                 "| method | status | correctness | MSSD mm | MSPD px | VSD | pick |", "|---|---|---|---|---|---|---|"]
        notes = []
        for it in items:
            m = it.metrics
            pick = "–" if it.pick is None else ("ok" if it.pick.get("success") else f"failed ({it.pick.get('reason') or '?'})")
            lines.append(f"| {it.method} | {it.status or '–'} | {_fmt(m.get('correctness'))} | {_fmt(m.get('mssd_mm'), '.1f')} "
                         f"| {_fmt(m.get('mspd_px'), '.1f')} | {_fmt(m.get('vsd'))} | {pick} |")
            if it.reason:
                notes.append(f"- {it.method}: {it.reason}")
            if it.obs_prob_bg is not None and len(it.obs_prob_bg):
                p = np.asarray(it.obs_prob_bg, dtype=np.float64)
                notes.append(f"- {it.method} observation: background probability {p.min():.2f} (purple) … {p.max():.2f} (yellow)")
            if it.label:
                notes.append(f"- {it.label}")
        legend = ", ".join(f"{it.method} rgb{bp.method_rgb(it.method)}" for it in items)
        lines += ["", *notes, "", f"Ground truth green; estimates and hypotheses in the method's colour ({legend}); "
                  "gripper paths a darker shade."]
        return "\n".join(lines)

    def log_decile_scalars(self, method: str, values_per_decile: Iterable[float | None], metric: str = "ar") -> None:
        """A static bar chart of one metric over the visibility deciles (x: % visible), so the
        plot does not depend on the selected time; methods side by side."""
        values = list(values_per_decile)
        if method not in self._methods:
            self._methods.append(method)
        n = max(1, len(self._methods))
        width = 8.0 / n
        # the viewer draws a bar from its abscissa to the right: decile d's bars fill [10d + 1, 10d + 9]
        xs = [10.0 * d + 1.0 + self._methods.index(method) * width for d, v in enumerate(values) if v is not None]
        ys = [float(v) for v in values if v is not None]
        if not ys:
            return
        self._rec.log(
            f"{bp.DECILES}/{metric}/{bp.method_part(method)}",
            rr.BarChart(np.asarray(ys), abscissa=np.asarray(xs), widths=np.full(len(xs), width), color=bp.method_rgb(method)),
            static=True,
        )

    @property
    def n_scenes(self) -> int:
        return self._n_scenes

    def _final_blueprint(self) -> Any:
        return bp.default_blueprint()


def optimize_recording(src: str | os.PathLike[str], dst: str | os.PathLike[str], timeout_s: float = 600.0) -> bool:
    """Compact ``src`` into ``dst`` with ``rerun rrd optimize`` (the viewer loads few large chunks
    much faster than many small ones). Returns False, leaving ``dst`` absent, if that fails."""
    cmd = [sys.executable, "-m", "rerun_cli", "rrd", "optimize", str(src), "-o", str(dst)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        logger.warning("rerun rrd optimize failed (%s); keeping the unoptimised recording", exc)
        Path(dst).unlink(missing_ok=True)
        return False
    if proc.returncode != 0 or not Path(dst).exists():
        logger.warning("rerun rrd optimize exited %s: %s", proc.returncode, proc.stderr.strip()[-500:])
        Path(dst).unlink(missing_ok=True)
        return False
    return True


def place_recording(partial: str | os.PathLike[str], final: str | os.PathLike[str]) -> None:
    """Move a closed recording from ``partial`` to ``final``, compacted (``optimize_recording``)
    where that works; an existing ``final`` (a resumed run's earlier recording) is kept beside it
    as ``<stem>.<time stamp>.rrd``."""
    import time

    partial, final = Path(partial), Path(final)
    if final.exists():
        os.replace(final, final.with_name(f"{final.stem}.{time.strftime('%Y%m%d-%H%M%S')}{final.suffix}"))
    # the logged file has a few small chunks per entity and step; the viewer loads the compacted one faster
    optimized = final.with_name(final.name + ".optimized")
    if optimize_recording(partial, optimized):
        os.replace(optimized, final)
        partial.unlink()
    else:
        os.replace(partial, final)


# -- reading back -------------------------------------------------------------------------------


@dataclass
class RecordingContents:
    """What a ``.rrd`` file holds, as far as the tests need it.

    ``archetypes``: entity path -> archetype names logged there (``Mesh3D``, ``Pinhole``, ...);
    ``components``: entity path -> component names (``Mesh3D:vertex_normals``, ...);
    ``static``: entity paths with static data; ``times``: entity path -> timeline -> the time
    of every temporal row (sequence timelines);
    ``views``: (view class, origin, contents queries) of the blueprint; ``recording_ids``.
    """

    archetypes: dict[str, set[str]]
    components: dict[str, set[str]]
    static: set[str]
    times: dict[str, dict[str, list[int]]]
    views: list[tuple[str, str, list[str]]]
    recording_ids: list[str]
    n_chunks: int


def read_recording(path: str | os.PathLike[str]) -> RecordingContents:
    """Read an ``.rrd`` back with rerun's own reader (the one adapter over rerun's read API)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    archetypes: dict[str, set[str]] = {}
    components: dict[str, set[str]] = {}
    times: dict[str, dict[str, list[int]]] = {}
    static: set[str] = set()
    n_chunks = 0
    for chunk in reader.stream().to_chunks():
        n_chunks += 1
        entity = str(chunk.entity_path)
        if chunk.is_static:
            static.add(entity)
        entity_times = times.setdefault(entity, {})
        rb = chunk.to_record_batch()
        for i, f in enumerate(rb.schema):
            md = f.metadata or {}
            if md.get(b"rerun:kind") == b"index":
                values = rb.column(i).cast("int64").to_pylist()
                entity_times.setdefault(md.get(b"rerun:index_name", f.name.encode()).decode(), []).extend(values)
            if md.get(b"rerun:kind") != b"data":
                continue
            archetype = md.get(b"rerun:archetype", b"").decode().rsplit(".", 1)[-1]
            if archetype:
                archetypes.setdefault(entity, set()).add(archetype)
            components.setdefault(entity, set()).add(md.get(b"rerun:component", f.name.encode()).decode())
    views: dict[str, dict[str, Any]] = {}
    for store in reader.blueprints():
        for chunk in reader.stream(store=store).to_chunks():
            entity = str(chunk.entity_path)
            if not entity.startswith("/view/"):
                continue
            view_id = entity.split("/")[2]
            rb = chunk.to_record_batch()
            for i, f in enumerate(rb.schema):
                if (f.metadata or {}).get(b"rerun:kind") != b"data":
                    continue
                values = [v for v in rb.column(i).to_pylist() if v is not None]
                if not values:
                    continue
                if f.name.endswith("class_identifier"):
                    views.setdefault(view_id, {})["class"] = values[-1][0]
                elif f.name.endswith("space_origin"):
                    views.setdefault(view_id, {})["origin"] = values[-1][0]
                elif f.name.endswith("ViewContents:query"):
                    views.setdefault(view_id, {})["contents"] = list(values[-1])
    return RecordingContents(
        archetypes=archetypes,
        components=components,
        static=static,
        times=times,
        views=[(v.get("class", ""), v.get("origin", "/"), v.get("contents", ["$origin/**"])) for v in views.values()],
        recording_ids=[s.recording_id for s in reader.recordings()],
        n_chunks=n_chunks,
    )


def recorded_entity_paths(path: str | os.PathLike[str]) -> set[str]:
    """Entity paths present in an ``.rrd`` file, read with rerun's own reader."""
    return set(read_recording(path).times)
