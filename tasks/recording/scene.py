"""What the sweep and declutter recordings log of a scene (``tasks.recording.sweep``, ``tasks.recording.declutter``).

The camera (pose, ``Pinhole``, RGB, depth, segmentation), the back-projected RGB-D cloud of the
whole image, the table, object meshes placed per step, and a grasp (a gripper glyph of boxes at
the grasp pose and the pre-grasp -> grasp -> lift line of its TCP). Entity paths are in
``tasks.recording.blueprint``; poses come in the OpenCV camera frame (mm) as everywhere in the
recordings and are logged in the world frame (m, z up).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Self

import numpy as np
import rerun as rr

from tasks.recording import blueprint as bp

__all__ = [
    "CLOUD_MAX_POINTS",
    "GraspPose",
    "InOrder",
    "OrderedRecording",
    "MeshInstances",
    "MutedObjects",
    "SceneObject",
    "TableBox",
    "grasp_waypoints_world_m",
    "library_mesh",
    "log_camera",
    "log_cloud",
    "log_grasp",
    "log_table",
    "prepare_mesh",
    "rgbd_cloud_world_m",
]

logger = logging.getLogger(__name__)

#: The most points of the RGB-D cloud logged per step (a 640 x 480 image is subsampled on a grid).
CLOUD_MAX_POINTS = 20_000
_CLOUD_RADIUS_M = 0.0018
#: far-plane pixels (no surface hit) read ~20 m; anything beyond this is not the table scene
MAX_DEPTH_M = 3.0
_MAX_MESH_FACES = 2500
#: Other objects are context: a coarser mesh than the target's keeps a recording small.
MUTED_MESH_FACES = 600
MUTED_RGBA = (150, 150, 150, 80)
_TABLE_RGBA = (165, 140, 110, 60)


@dataclass(frozen=True)
class SceneObject:
    """One object of the scene at its ground-truth pose (OpenCV camera frame, mm)."""

    name: str
    R_cam_obj: np.ndarray
    t_cam_obj_mm: np.ndarray


@dataclass(frozen=True)
class TableBox:
    """The table: a box centred on the world's z axis whose top is at ``top_z_m``."""

    size_xy_m: tuple[float, float]
    top_z_m: float
    thickness_m: float

    @classmethod
    def from_scene_meta(cls, meta: Mapping[str, Any] | None) -> TableBox | None:
        """From a frame's ``meta["config"]`` (a ``SceneConfig.to_dict()``); None without one."""
        from sim_scenes.render import TableLook

        config = meta.get("config") if isinstance(meta, Mapping) else None
        if not isinstance(config, Mapping) or "table_height_m" not in config or "table_size_xy_m" not in config:
            return None
        sx, sy = (float(v) for v in config["table_size_xy_m"])
        return cls((sx, sy), float(config["table_height_m"]), float(TableLook().thickness_m))


@dataclass(frozen=True)
class GraspPose:
    """An executed grasp: axes ``R_cam_grasp`` (x closing, z approach) and TCP ``t_cam_grasp_mm`` in
    the OpenCV camera frame, pad gap ``opening_mm`` (the grasp actions of the pick environments)."""

    R_cam_grasp: np.ndarray
    t_cam_grasp_mm: np.ndarray
    opening_mm: float

    @classmethod
    def from_action(cls, action: Mapping[str, Any]) -> GraspPose:
        """From a grasp action dict (``R``, ``t_mm``, ``opening_mm``)."""
        return cls(np.asarray(action["R"], dtype=np.float64).reshape(3, 3),
                   np.asarray(action["t_mm"], dtype=np.float64).reshape(3),
                   float(np.asarray(action["opening_mm"], dtype=np.float64).reshape(-1)[0]))

    def T_world_grasp_m(self, T_world_cam_mm: np.ndarray) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R_cam_grasp, self.t_cam_grasp_mm
        T = np.asarray(T_world_cam_mm, dtype=np.float64) @ T
        T[:3, 3] /= 1000.0
        return T


def prepare_mesh(vertices: np.ndarray, faces: np.ndarray, max_faces: int = _MAX_MESH_FACES) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, faces, vertex_normals): quadric-decimated to ``max_faces`` (Open3D), without
    unreferenced vertices; the normals are area-weighted face normals."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    # texture seams split vertices (a scanned mesh had 4x as many as positions): merge them so that
    # the simplifier sees one surface and the normals are smooth across seams
    v, inverse = np.unique(np.round(v, 6), axis=0, return_inverse=True)
    f = inverse.reshape(-1)[f]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    if len(f) > max_faces:
        try:
            import open3d as o3d

            mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32)))
            mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=int(max_faces))
            mesh.remove_degenerate_triangles()
            mesh.remove_duplicated_triangles()
            v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles, dtype=np.int64)
        except ImportError as exc:  # open3d needs libusb at import time (README)
            logger.warning("open3d unavailable (%s): logging the full mesh", exc)
    used = np.zeros(len(v), dtype=bool)
    used[f.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    v, f = v[used], remap[f]
    face_n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 x area
    normals = np.zeros_like(v)
    for k in range(3):
        np.add.at(normals, f[:, k], face_n)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, length, out=np.tile([[0.0, 0.0, 1.0]], (len(v), 1)), where=length > 0)
    return v, f, normals


def library_mesh(library: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices_mm, faces) of an object of a ``sim_scenes.objects.ObjectLibrary``: the recorders'
    ``object_mesh`` is ``functools.partial(library_mesh, library)``."""
    mesh = library.get(name).mesh_mm
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def world_pose_m(T_world_cam_mm: np.ndarray, R: np.ndarray, t_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """world_from_object (rotation, translation in m) from a camera-frame pose."""
    T = np.asarray(T_world_cam_mm, dtype=np.float64)
    R_w = T[:3, :3] @ np.asarray(R, dtype=np.float64)
    t_w = (T[:3, :3] @ np.asarray(t_mm, dtype=np.float64).reshape(3) + T[:3, 3]) / 1000.0
    return R_w, t_w


def cam_points_to_world_m(T_world_cam_mm: np.ndarray, pts_cam_mm: np.ndarray) -> np.ndarray:
    T = np.asarray(T_world_cam_mm, dtype=np.float64)
    return (np.asarray(pts_cam_mm, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]) / 1000.0


def _clean_depth_m(depth_m: np.ndarray) -> np.ndarray:
    depth = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    depth[(depth > MAX_DEPTH_M) | (depth < 0)] = 0.0  # 0 = no depth
    return depth


def rgbd_cloud_world_m(rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, T_world_cam_mm: np.ndarray,
                       max_points: int = CLOUD_MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """The whole image back-projected: (N, 3) float32 world points (m) and (N, 3) uint8 colours,
    N <= ``max_points``: the pixels with depth on a regular grid (every k-th row and column, k
    the smallest that fits), so the subsample is the same for the same image."""
    depth = _clean_depth_m(depth_m)
    h, w = depth.shape
    valid = depth > 0
    n_valid = int(valid.sum())
    if n_valid == 0 or max_points < 1:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    stride = max(1, math.ceil(math.sqrt(n_valid / max_points)))
    vs, us = np.mgrid[stride // 2 : h : stride, stride // 2 : w : stride]
    keep = valid[vs, us]
    vs, us = vs[keep], us[keep]
    if len(vs) > max_points:  # the grid's rows do not divide evenly: thin evenly
        sel = np.linspace(0, len(vs) - 1, max_points).round().astype(np.int64)
        vs, us = vs[sel], us[sel]
    z_mm = depth[vs, us] * 1000.0
    K = np.asarray(K, dtype=np.float64)
    x = (us - K[0, 2]) * z_mm / K[0, 0]
    y = (vs - K[1, 2]) * z_mm / K[1, 1]
    pts = cam_points_to_world_m(T_world_cam_mm, np.stack([x, y, z_mm], axis=1))
    colours = np.asarray(rgb, dtype=np.uint8)[vs, us, :3]
    return pts.astype(np.float32), np.ascontiguousarray(colours)


def log_camera(rec: rr.RecordingStream, rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, T_world_cam_mm: np.ndarray,
               segmentation: np.ndarray | None = None, instance_names: Sequence[str] = ()) -> None:
    """Camera pose, ``Pinhole`` (the frustum in the 3D view), RGB (JPEG), depth (uint16 mm) and
    the instance segmentation (instance ``i`` is class ``i + 1``, labelled by ``instance_names``)."""
    T = np.asarray(T_world_cam_mm, dtype=np.float64)
    rec.log(bp.CAMERA, rr.Transform3D(translation=(T[:3, 3] / 1000.0).tolist(), mat3x3=T[:3, :3]))
    rec.log(
        bp.IMAGE,
        rr.Pinhole(
            image_from_camera=np.asarray(K, dtype=np.float64),
            resolution=[int(rgb.shape[1]), int(rgb.shape[0])],
            camera_xyz=rr.ViewCoordinates.RDF,
            image_plane_distance=0.1,
        ),
    )
    if instance_names:
        rec.log(bp.SEGMENTATION, rr.AnnotationContext([(i + 1, name) for i, name in enumerate(instance_names)]))
    # JPEG colour and uint16 millimetre depth keep a recording ~3x smaller than raw arrays
    rec.log(bp.RGB, rr.Image(rgb).compress(jpeg_quality=85))
    depth_mm = np.clip(_clean_depth_m(depth_m) * 1000.0, 0, 65535).astype(np.uint16)
    valid = depth_mm[depth_mm > 0]
    depth_range = None if not len(valid) else (float(np.percentile(valid, 1)), float(np.percentile(valid, 99)) + 1.0)
    rec.log(bp.DEPTH, rr.DepthImage(depth_mm, meter=1000.0, colormap="turbo", depth_range=depth_range))
    if segmentation is not None:
        # background (-1) becomes 0 = unlabelled
        classes = np.asarray(segmentation) + 1
        rec.log(bp.SEGMENTATION, rr.SegmentationImage(classes.astype(np.uint8 if classes.max(initial=0) < 256 else np.uint16)))


def log_cloud(rec: rr.RecordingStream, rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, T_world_cam_mm: np.ndarray,
              max_points: int = CLOUD_MAX_POINTS) -> int:
    """The RGB-D cloud at ``bp.CLOUD`` (outside the pinhole, in the world frame); returns its size."""
    pts, colours = rgbd_cloud_world_m(rgb, depth_m, K, T_world_cam_mm, max_points)
    rec.log(bp.CLOUD, rr.Points3D(pts, colors=colours, radii=_CLOUD_RADIUS_M))
    return len(pts)


def log_table(rec: rr.RecordingStream, table: TableBox | None) -> None:
    """The table as a translucent box (its top 1 mm low, so the cloud's table points stay in front)."""
    if table is None:
        return
    sx, sy = table.size_xy_m
    rec.log(bp.TABLE, rr.Boxes3D(centers=[[0.0, 0.0, table.top_z_m - 0.001 - 0.5 * table.thickness_m]],
                                 half_sizes=[[0.5 * sx, 0.5 * sy, 0.5 * table.thickness_m]],
                                 colors=[_TABLE_RGBA], fill_mode="solid"))


def grasp_waypoints_world_m(T_world_grasp_m: np.ndarray, pregrasp_standoff_m: float | None = None,
                            lift_m: float | None = None) -> np.ndarray:
    """(3, 3): the TCP at the pre-grasp (backed off along the approach axis), at the grasp, and
    lifted straight up, as ``tasks.grasping.pick`` moves it (defaults: ``PickParams``)."""
    from tasks.grasping.pick import PickParams

    params = PickParams()
    standoff = params.pregrasp_standoff_m if pregrasp_standoff_m is None else float(pregrasp_standoff_m)
    lift = params.lift_m if lift_m is None else float(lift_m)
    T = np.asarray(T_world_grasp_m, dtype=np.float64)
    tcp = T[:3, 3]
    return np.stack([tcp - standoff * T[:3, 2], tcp, tcp + [0.0, 0.0, lift]])


def _gripper_boxes_m(opening_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Box centres and half sizes (m) of a 2F-85-like glyph in the grasp frame: two fingers whose
    pads meet the TCP plane, the palm behind them and a stem towards the wrist."""
    gap = max(0.0, float(opening_mm)) / 2000.0
    finger_x = gap + 0.004
    centers = [[-finger_x, 0.0, -0.025], [finger_x, 0.0, -0.025], [0.0, 0.0, -0.075], [0.0, 0.0, -0.1]]
    half = [[0.004, 0.011, 0.045], [0.004, 0.011, 0.045], [finger_x + 0.006, 0.015, 0.005], [0.015, 0.015, 0.02]]
    return np.asarray(centers), np.asarray(half)


def log_grasp(rec: rr.RecordingStream, root: str, grasp: GraspPose, T_world_cam_mm: np.ndarray,
              rgb: tuple[int, int, int], waypoints: bool = True) -> set[str]:
    """The gripper glyph at ``root/grasp`` and (``waypoints``) its TCP line at ``root/grasp_path``;
    returns the entities logged."""
    T = grasp.T_world_grasp_m(T_world_cam_mm)
    entity = f"{root}/{bp.GRASP}"
    centers, half = _gripper_boxes_m(grasp.opening_mm)
    rec.log(entity, rr.Transform3D(translation=T[:3, 3].tolist(), mat3x3=T[:3, :3]))
    rec.log(entity, rr.Boxes3D(centers=centers, half_sizes=half, colors=[(*rgb, 200)], fill_mode="solid"))
    logged = {entity}
    if waypoints:
        path = f"{root}/{bp.GRASP_PATH}"
        rec.log(path, rr.LineStrips3D([grasp_waypoints_world_m(T).astype(np.float32)], colors=[rgb], radii=0.002))
        logged.add(path)
    return logged


class MeshInstances:
    """Meshes logged once (static ``Mesh3D`` with normals) and placed per step with
    ``InstancePoses3D`` (several poses: several copies). A mesh without a pose at a step gets a
    zero-scale pose: rerun has no time-varying visibility for data (``EntityBehavior`` only acts
    in blueprints) and a temporal ``Clear`` cannot clear static data."""

    def __init__(self, rec: rr.RecordingStream, timeline: str) -> None:
        self._rec = rec
        self._timeline = timeline
        self._entities: list[str] = []
        self._first_step: int | None = None
        self._step: int | None = None
        self._placed: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._hide_at = np.zeros(3)

    def __contains__(self, entity: str) -> bool:
        return entity in self._entities

    def begin_step(self, step: int, hide_at_m: np.ndarray) -> None:
        """Start a step; hidden meshes sit (scaled to nothing) at ``hide_at_m`` so the view's bounds stay the scene's."""
        if self._first_step is None:
            self._first_step = step
        self._step = step
        self._placed = {}
        self._hide_at = np.asarray(hide_at_m, dtype=np.float64).reshape(3)

    def ensure(self, entity: str, vertices_m: np.ndarray, faces: np.ndarray, normals: np.ndarray, rgba: tuple) -> None:
        """Log the mesh at ``entity`` once (static), hidden at the steps before this one."""
        if entity in self._entities:
            return
        self._entities.append(entity)
        self._rec.log(entity, rr.Mesh3D(vertex_positions=np.asarray(vertices_m, dtype=np.float32),
                                        triangle_indices=np.asarray(faces, dtype=np.uint32),
                                        vertex_normals=np.asarray(normals, dtype=np.float32),
                                        albedo_factor=rgba), static=True)
        if self._step is not None and self._first_step is not None and self._step > self._first_step:
            # static data shows at every time: hide the mesh at the steps before it first appears
            self._rec.set_time(self._timeline, sequence=self._first_step)
            self._rec.log(entity, rr.InstancePoses3D(translations=[self._hide_at], scales=[[0.0, 0.0, 0.0]]))
            self._rec.set_time(self._timeline, sequence=self._step)

    def place(self, entity: str, R_world: np.ndarray, t_world_m: np.ndarray) -> None:
        self._placed.setdefault(entity, []).append((np.asarray(R_world), np.asarray(t_world_m)))

    def end_step(self) -> None:
        """Log this step's poses of every mesh (a zero-scale one where it was not placed)."""
        for entity in self._entities:
            poses = self._placed.get(entity)
            if poses:
                self._rec.log(entity, rr.InstancePoses3D(translations=[t for _, t in poses], mat3x3=[R for R, _ in poses]))
            else:
                self._rec.log(entity, rr.InstancePoses3D(translations=[self._hide_at], scales=[[0.0, 0.0, 0.0]]))


class MutedObjects:
    """The scene's objects as decimated static meshes in one colour each (default a translucent
    grey), placed per step; meshes come from ``object_mesh(name) -> (vertices_mm, faces)``."""

    def __init__(self, meshes: MeshInstances, object_mesh: Callable[[str], tuple[np.ndarray, np.ndarray]],
                 root: str = bp.OBJECTS, max_faces: int = MUTED_MESH_FACES) -> None:
        self._meshes = meshes
        self._object_mesh = object_mesh
        self._root = root
        self._max_faces = max_faces
        self._prepared: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def entity(self, name: str) -> str:
        return f"{self._root}/{rr.escape_entity_path_part(name)}"

    def place(self, objects: Iterable[SceneObject], T_world_cam_mm: np.ndarray,
              rgba: Callable[[str], tuple] | None = None) -> None:
        """Place ``objects`` for this step (``MeshInstances.end_step`` logs the poses)."""
        for obj in objects:
            entity = self.entity(obj.name)
            if entity not in self._meshes:
                if obj.name not in self._prepared:
                    v_mm, f = self._object_mesh(obj.name)
                    v, faces, n = prepare_mesh(v_mm, f, max_faces=self._max_faces)
                    self._prepared[obj.name] = (v / 1000.0, faces, n)
                self._meshes.ensure(entity, *self._prepared[obj.name], MUTED_RGBA if rgba is None else rgba(obj.name))
            self._meshes.place(entity, *world_pose_m(T_world_cam_mm, obj.R_cam_obj, obj.t_cam_obj_mm))


class InOrder:
    """Holds items submitted in any order and hands them on in the ``expect`` order (workers finish
    out of order; a recording's rows should follow the plan)."""

    def __init__(self, emit: Callable[[int, Any], None]) -> None:
        self._emit = emit
        self._order: list[int] = []
        self._held: dict[int, Any] = {}

    def expect(self, keys: Iterable[int]) -> None:
        self._order = [int(k) for k in keys]

    def submit(self, key: int, item: Any) -> None:
        self._held[int(key)] = item
        while self._order and self._order[0] in self._held:
            k = self._order.pop(0)
            self._emit(k, self._held.pop(k))

    def flush(self) -> None:
        """Hand on what is left (a run stopped early), in key order."""
        for k in sorted(self._held):
            self._emit(k, self._held[k])
        self._held.clear()


class OrderedRecording:
    """What the sweep and declutter recorders share: a recording stream (``_rec``) fed in plan
    order (``_in_order``), whose blueprint goes out with the first logged item or, at the latest,
    on ``close``. Subclasses set the three attributes and say which blueprint is theirs."""

    _rec: Any
    _in_order: InOrder
    _blueprint_sent: bool

    def _final_blueprint(self) -> Any:
        raise NotImplementedError

    def close(self) -> None:
        self._in_order.flush()
        if not self._blueprint_sent:
            self._rec.send_blueprint(self._final_blueprint())
            self._blueprint_sent = True
        self._rec.flush()
        self._rec.disconnect()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
