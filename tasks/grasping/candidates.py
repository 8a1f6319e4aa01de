"""Antipodal grasp candidates per object mesh, and ``grasp_from_pose``: pose estimate -> grasp.

Grasp frame (the same everywhere in the project, see also ``tasks.grasping.pick``): origin at the TCP,
the point midway between the two finger pads; +z the **approach axis** (the gripper moves along
+z towards the object, its fingertips point along +z); +x the **closing axis** (pad to pad);
+y = z x x. Poses of the grasp frame are written ``T_obj_grasp`` (object model frame, mm) or
``R_cam_grasp`` / ``t_cam_grasp_mm`` (OpenCV camera frame, mm).

Candidates (object frame, computed once per shape and cached by its hash and the parameters)
are planned on the object's *collision parts* when it has them (``grasp_shape_mm``): that is
the shape the physics touches, and it can differ from the visual mesh (one convex hull of a
bottle covers its nozzle). A bare mesh is used as it is.

1. sample surface points with outward normals, area-weighted, from a seeded generator
   (points inside another collision part are dropped: no finger can reach them);
2. keep point pairs whose connecting line lies inside both friction cones (antipodal: the
   line makes an angle below ``atan(friction_coef)`` with both inward normals) and whose
   distance fits the gripper (``min_width_mm`` .. ``max_width_mm``);
3. for each kept pair, rotate the approach axis around the closing axis (``n_approach``
   directions) and drop every approach along which the gripper's collision boxes, swept over
   the pre-grasp stand-off, would hit the object's surface.

``grasp_from_pose`` moves the candidates into the camera frame with a pose estimate, drops
those that approach from below or whose gripper boxes come within ``table_clearance_mm`` of
the table plane, and returns the best by a documented score. Given the ground-truth pose it is
the oracle grasp, so a failed pick can be blamed on perception or on the grasp.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import trimesh

from tasks.errors import ActionError, TasksError

__all__ = [
    "MAX_GRAVITY_TORQUE_NM",
    "GraspParams",
    "GraspCandidates",
    "Grasp",
    "PoseLike",
    "mesh_hash",
    "antipodal_candidates",
    "grasp_shape_mm",
    "grasp_from_pose",
    "obstacle_points_from_depth",
    "rank_grasps",
    "clear_of_table",
]

logger = logging.getLogger(__name__)

_CACHE_SIZE = 64
#: Largest gravity torque about the contacts (N m) a 2F-85 grasp holds in simulation: set
#: between the power drill held near its centre (~0.4 N m, lifts) and the frying pan held at
#: its handle (~1 N m, swings out), measured with ``python -m bench.envs --oracle``.
MAX_GRAVITY_TORQUE_NM = 0.6
_CACHE: OrderedDict[tuple[str, GraspParams], GraspCandidates] = OrderedDict()


class PoseLike(Protocol):
    """Anything with an object pose in the camera frame: ``PoseEstimate``, ``InstanceGT``
    (read-only, so frozen dataclasses qualify)."""

    @property
    def R_cam_obj(self) -> np.ndarray: ...

    @property
    def t_cam_obj_mm(self) -> np.ndarray: ...


@dataclass(frozen=True)
class GraspParams:
    """Parameters of candidate generation (lengths in mm, angles in degrees)."""

    n_surface_points: int = 768
    n_collision_points: int = 1024
    friction_coef: float = 0.4
    min_width_mm: float = 4.0
    #: Widest contact distance accepted: the 85 mm opening minus room to approach.
    max_width_mm: float = 79.0
    #: Pads open this much wider than the contact distance at pre-grasp (clamped to 85 mm).
    opening_margin_mm: float = 16.0
    n_approach: int = 12
    #: The TCP may sit this far behind the contact midpoint (towards the palm), so that thin
    #: objects are held near the fingertips and the fingers clear the table.
    tcp_offsets_mm: tuple[float, ...] = (0.0, 8.0, 16.0)
    max_pairs: int = 256
    pregrasp_standoff_mm: float = 100.0
    #: Surface points within this distance outside a gripper box still count as a hit.
    collision_margin_mm: float = 2.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < self.friction_coef < 5.0:
            raise TasksError(f"GraspParams.friction_coef={self.friction_coef}; expected a value in (0, 5)")
        if not 0.0 <= self.min_width_mm < self.max_width_mm <= 85.0:
            raise TasksError(
                f"GraspParams widths min={self.min_width_mm}, max={self.max_width_mm} mm; "
                "expected 0 <= min < max <= 85 (the 2F-85's opening)"
            )
        for name in ("n_surface_points", "n_collision_points", "n_approach", "max_pairs"):
            if getattr(self, name) < 1:
                raise TasksError(f"GraspParams.{name}={getattr(self, name)}; expected a positive integer")


@dataclass(frozen=True)
class GraspCandidates:
    """Collision-checked antipodal grasps of one mesh in its model frame (mm).

    T_obj_grasp: (M, 4, 4) float64 grasp frames, translation in mm. width_mm: (M,) contact
    distance. opening_mm: (M,) pad gap to open to before approaching. quality: (M,) antipodal
    quality in [0, 1] (1 = both normals exactly along the closing axis). contacts_mm: (M, 2, 3)
    the two contact points. tcp_offset_mm: (M,) how far the TCP sits behind the contact midpoint. centre_mm: (3,) the object's centre of mass used for ranking.
    """

    mesh_hash: str
    T_obj_grasp: np.ndarray
    width_mm: np.ndarray
    opening_mm: np.ndarray
    quality: np.ndarray
    contacts_mm: np.ndarray
    tcp_offset_mm: np.ndarray
    centre_mm: np.ndarray
    diameter_mm: float
    n_pairs: int

    def __len__(self) -> int:
        return int(self.width_mm.shape[0])


@dataclass(frozen=True)
class Grasp:
    """One executable grasp in the OpenCV camera frame (mm): the ``OccludedPick-v0`` action.

    R_cam_grasp: (3, 3) grasp frame axes (columns: closing x, y, approach z) in the camera frame.
    t_cam_grasp_mm: (3,) TCP position. opening_mm: pad gap at pre-grasp. width_mm: expected
    contact distance. score: ranking score in [0, 1]. candidate_index: row in the candidates.
    """

    R_cam_grasp: np.ndarray
    t_cam_grasp_mm: np.ndarray
    opening_mm: float
    width_mm: float
    score: float
    candidate_index: int = -1

    def to_action(self) -> dict[str, np.ndarray]:
        """The grasp as an ``OccludedPick-v0`` action dict."""
        return {
            "R": self.R_cam_grasp.astype(np.float32),
            "t_mm": self.t_cam_grasp_mm.astype(np.float32),
            "opening_mm": np.array([self.opening_mm], dtype=np.float32),
        }


def mesh_hash(mesh: trimesh.Trimesh) -> str:
    """Stable content hash of a mesh's vertices (rounded to 1 um) and faces."""
    h = hashlib.sha1()
    h.update(np.round(np.asarray(mesh.vertices, dtype=np.float64), 3).tobytes())
    h.update(np.asarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()


def _sample_surface(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) area-weighted surface points and (n, 3) outward face normals."""
    areas = np.asarray(mesh.area_faces, dtype=np.float64)
    faces = rng.choice(len(areas), size=n, p=areas / areas.sum())
    uv = rng.random((n, 2))
    flip = uv.sum(axis=1) > 1.0
    uv[flip] = 1.0 - uv[flip]
    tri = np.asarray(mesh.triangles, dtype=np.float64)[faces]
    points = tri[:, 0] + uv[:, :1] * (tri[:, 1] - tri[:, 0]) + uv[:, 1:] * (tri[:, 2] - tri[:, 0])
    return points, np.asarray(mesh.face_normals, dtype=np.float64)[faces]


def _sample_parts(
    parts_mm: Sequence[np.ndarray], params: GraspParams, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Surface points/normals, collision cloud, centre of mass and extents of a union of convex parts (mm)."""
    hulls = [trimesh.convex.convex_hull(v) for v in parts_mm]
    union = trimesh.util.concatenate(hulls)
    owner = np.concatenate([np.full(len(h.faces), k) for k, h in enumerate(hulls)])
    # Outward facet planes of every part: p is inside part k when all n.p + d < 0.
    planes = [
        (np.asarray(h.face_normals), -np.einsum("ij,ij->i", h.face_normals, h.triangles[:, 0])) for h in hulls
    ]

    def exposed(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
        keep = np.ones(len(points), dtype=bool)
        for k, (n, d) in enumerate(planes):
            inside = (points @ n.T + d < -0.5).all(axis=1) & (owner[faces] != k)
            keep &= ~inside
        return keep

    def sample(n: int) -> tuple[np.ndarray, np.ndarray]:
        areas = np.asarray(union.area_faces, dtype=np.float64)
        faces = rng.choice(len(areas), size=2 * n, p=areas / areas.sum())
        uv = rng.random((2 * n, 2))
        flip = uv.sum(axis=1) > 1.0
        uv[flip] = 1.0 - uv[flip]
        tri = np.asarray(union.triangles, dtype=np.float64)[faces]
        pts = tri[:, 0] + uv[:, :1] * (tri[:, 1] - tri[:, 0]) + uv[:, 1:] * (tri[:, 2] - tri[:, 0])
        keep = np.nonzero(exposed(pts, faces))[0][:n]
        return pts[keep], np.asarray(union.face_normals, dtype=np.float64)[faces[keep]]

    points, normals = sample(params.n_surface_points)
    cloud, _ = sample(params.n_collision_points)
    volumes = np.array([max(h.volume, 1e-9) for h in hulls])
    centre = (np.array([h.center_mass for h in hulls]) * volumes[:, None]).sum(axis=0) / volumes.sum()
    extents = union.extents
    return points, normals, cloud, centre, np.asarray(extents, dtype=np.float64)


def _part_vertices_mm(part: Any) -> np.ndarray:
    """(V, 3) model-frame vertices (mm) whose convex hull is one ``sim_scenes`` collision part."""
    kind = part.kind
    if kind == "mesh":
        return np.asarray(part.vertices_m, dtype=np.float64) * 1000.0
    size = np.asarray(part.size_m, dtype=np.float64)
    if kind == "box":
        local = trimesh.creation.box(extents=2.0 * size[:3]).vertices
    elif kind == "cylinder":
        local = trimesh.creation.cylinder(radius=size[0], height=2.0 * size[1], sections=32).vertices
    elif kind == "capsule":
        local = trimesh.creation.capsule(radius=size[0], height=2.0 * size[1], count=[16, 16]).vertices
    elif kind == "sphere":
        local = trimesh.creation.icosphere(subdivisions=2, radius=size[0]).vertices
    elif kind == "ellipsoid":
        local = trimesh.creation.icosphere(subdivisions=2, radius=1.0).vertices * size[:3]
    else:
        raise TasksError(f"collision part kind {kind!r} is not supported by grasp planning")
    w, x, y, z = np.asarray(part.quat_wxyz, dtype=np.float64)
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    return (np.asarray(local, dtype=np.float64) @ R.T + np.asarray(part.pos_m, dtype=np.float64)) * 1000.0


def grasp_shape_mm(obj: Any) -> trimesh.Trimesh | tuple[np.ndarray, ...]:
    """What grasps are planned on: an object's convex collision parts (mm) when it has them, else its mesh."""
    if isinstance(obj, trimesh.Trimesh):
        return obj
    parts = getattr(obj, "collision_parts", None)
    if parts:
        return tuple(_part_vertices_mm(p) for p in parts)
    return _as_mesh(obj)


def _antipodal_pairs(
    points: np.ndarray, normals: np.ndarray, params: GraspParams, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (P, 2) with p_i -> p_j inside both friction cones, and their quality (P,)."""
    diff = points[None, :, :] - points[:, None, :]  # [i, j] = p_j - p_i
    dist = np.linalg.norm(diff, axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = diff / dist[:, :, None]
    cos_limit = math.cos(math.atan(params.friction_coef))
    # The finger at i pushes along +d (against n_i); the finger at j pushes along -d (against n_j).
    cos_i = -np.einsum("ijk,ik->ij", d, normals)
    cos_j = np.einsum("ijk,jk->ij", d, normals)
    ok = (
        (cos_i > cos_limit)
        & (cos_j > cos_limit)
        & (dist >= params.min_width_mm)
        & (dist <= params.max_width_mm)
    )
    ok &= np.triu(np.ones_like(ok), k=1)  # each unordered pair once
    i, j = np.nonzero(ok)
    quality = (np.minimum(cos_i[i, j], cos_j[i, j]) - cos_limit) / (1.0 - cos_limit)
    if len(i) > params.max_pairs:
        # Spread the kept pairs over the object, favouring good ones (seeded).
        p = quality + 0.05
        keep = rng.choice(len(i), size=params.max_pairs, replace=False, p=p / p.sum())
        keep.sort()
        i, j, quality = i[keep], j[keep], quality[keep]
    return np.stack([i, j], axis=1), quality


def _perpendicular_basis(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) unit vectors u, v completing each row of ``x`` to a right-handed basis."""
    helper = np.where(np.abs(x[:, 2:3]) < 0.9, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    u = np.cross(helper, x)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(x, u)
    return u, v


def _gripper_boxes_grasp_frame_mm(opening_mm: float, standoff_mm: float) -> np.ndarray:
    """(G, 2, 3) gripper collision boxes in the grasp frame (mm), swept back over the stand-off."""
    from sim_scenes.gripper import gripper_calibration  # mujoco only when planning is used

    cal = gripper_calibration()
    boxes = cal.part_boxes_for_opening(opening_mm) * 1000.0
    boxes[:, :, 2] -= cal.tcp_depth_for_opening(opening_mm) * 1000.0
    boxes[:, 0, 2] -= standoff_mm  # the approach sweeps each box forward over the stand-off
    return boxes


_VOXEL_MM = 2.0


@functools.lru_cache(maxsize=128)
def _swept_occupancy(
    opening_key_mm: float, standoff_mm: float, margin_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """Voxel grid (bool (X, Y, Z), 2 mm cells) of the gripper's swept boxes in the grasp frame, and its origin (mm).

    A cell is set when it overlaps a box grown by ``margin_mm``, so lookups are conservative.
    """
    boxes = _gripper_boxes_grasp_frame_mm(opening_key_mm, standoff_mm)
    boxes = boxes[np.isfinite(boxes).all(axis=(1, 2))]
    lo_all = boxes[:, 0].min(axis=0) - margin_mm - _VOXEL_MM
    hi_all = boxes[:, 1].max(axis=0) + margin_mm + _VOXEL_MM
    shape = np.ceil((hi_all - lo_all) / _VOXEL_MM).astype(int)
    grid = np.zeros(shape, dtype=bool)
    for lo, hi in boxes:
        i0 = np.floor((lo - margin_mm - lo_all) / _VOXEL_MM).astype(int)
        i1 = np.ceil((hi + margin_mm - lo_all) / _VOXEL_MM).astype(int)
        grid[i0[0] : i1[0], i0[1] : i1[1], i0[2] : i1[2]] = True
    return grid, lo_all


def _collision_free(
    frames: np.ndarray,
    opening_mm: np.ndarray,
    offsets_mm: np.ndarray,
    cloud: np.ndarray,
    params: GraspParams,
    chunk: int = 64,
) -> np.ndarray:
    """(M, K) bool: with the TCP ``offsets_mm[k]`` behind frame m's origin, no point of ``cloud`` is in the swept gripper.

    Moving the TCP back by d along the approach axis only adds d to every point's local z,
    so each frame is transformed once and tested at all K offsets.
    """
    free = np.ones((len(frames), len(offsets_mm)), dtype=bool)
    keys = np.round(opening_mm)  # 1 mm steps; the margin covers the rounding
    cloud32 = cloud.astype(np.float32)
    margin = params.collision_margin_mm + 0.5
    for key in np.unique(keys):
        grid, origin = _swept_occupancy(float(key), params.pregrasp_standoff_mm, margin)
        # A border of empty cells lets out-of-grid points be clipped onto it instead of masked.
        padded = np.pad(grid, 1)
        upper = np.array(padded.shape, dtype=np.int32) - 1
        sel = np.nonzero(keys == key)[0]
        for start in range(0, len(sel), chunk):
            rows = sel[start : start + chunk]
            R = frames[rows, :3, :3].astype(np.float32)
            # (C, N, 3) cloud in each grasp frame, (p - o) @ R, in cells and shifted by the border.
            local = np.matmul(cloud32[None], R) - np.matmul(frames[rows, None, :3, 3].astype(np.float32), R)
            cells = (local - origin.astype(np.float32)) / _VOXEL_MM + 1.0
            for k, offset in enumerate(offsets_mm):
                shift = np.array([0.0, 0.0, offset / _VOXEL_MM], dtype=np.float32)
                idx = np.floor(cells + shift).astype(np.int32)
                np.clip(idx, 0, upper, out=idx)
                free[rows, k] = ~padded[idx[..., 0], idx[..., 1], idx[..., 2]].any(axis=1)
    return free


def antipodal_candidates(
    shape_mm: trimesh.Trimesh | Sequence[np.ndarray], params: GraspParams | None = None
) -> GraspCandidates:
    """Collision-checked antipodal grasp candidates of a shape (model frame, mm); cached.

    ``shape_mm`` is a mesh, or the object's convex collision parts as a sequence of (V, 3)
    vertex arrays (the shape the physics sees; surface samples inside another part are
    dropped, as no finger can touch them). The same shape and parameters always give the same
    candidates (seeded by ``params.seed``). A shape that admits no grasp (too wide everywhere,
    too thin) returns an empty set.
    """
    params = params or GraspParams()
    if isinstance(shape_mm, trimesh.Trimesh):
        if len(shape_mm.faces) == 0:
            raise TasksError("antipodal_candidates got an empty mesh; pass a mesh with faces, in mm")
        mesh, equations = shape_mm, None
        key = (mesh_hash(mesh), params)
    else:
        parts = [np.asarray(v, dtype=np.float64).reshape(-1, 3) for v in shape_mm]
        if not parts or any(len(v) < 4 or not np.isfinite(v).all() for v in parts):
            raise TasksError(
                "antipodal_candidates needs a trimesh.Trimesh or convex parts as (V >= 4, 3) finite vertex arrays in mm"
            )
        h = hashlib.sha1()
        for v in parts:
            h.update(np.round(v, 3).tobytes())
        key = ("parts-" + h.hexdigest(), params)
        mesh, equations = None, parts
    cached = _CACHE.get(key)
    if cached is not None:
        _CACHE.move_to_end(key)
        return cached
    rng = np.random.default_rng(params.seed)
    if equations is None:
        assert mesh is not None
        points, normals = _sample_surface(mesh, params.n_surface_points, rng)
        cloud, _ = _sample_surface(mesh, params.n_collision_points, rng)
        cloud = np.concatenate(
            [cloud, np.asarray(mesh.vertices, dtype=np.float64)[:: max(1, len(mesh.vertices) // 512)]]
        )
        centre = np.asarray(mesh.center_mass if mesh.is_watertight else mesh.centroid, dtype=np.float64)
        extents = np.asarray(mesh.extents, dtype=np.float64)
    else:
        points, normals, cloud, centre, extents = _sample_parts(equations, params, rng)
    pairs, quality = _antipodal_pairs(points, normals, params, rng)

    p1, p2 = points[pairs[:, 0]], points[pairs[:, 1]]
    x = p2 - p1
    width = np.linalg.norm(x, axis=1)
    x = x / np.maximum(width[:, None], 1e-12)
    u, v = _perpendicular_basis(x)
    theta = np.arange(params.n_approach) * (2.0 * math.pi / params.n_approach)
    z = (
        np.cos(theta)[None, :, None] * u[:, None, :] + np.sin(theta)[None, :, None] * v[:, None, :]
    )  # (P, A, 3)
    x_rep = np.broadcast_to(x[:, None, :], z.shape)
    n_pairs = len(pairs)
    offsets_mm = np.asarray(params.tcp_offsets_mm, dtype=np.float64)
    n_off = len(offsets_mm)
    # Base frames (pair-major, then approach angle) with the TCP at the contact midpoint.
    base = np.tile(np.eye(4), (n_pairs * params.n_approach, 1, 1))
    base[:, :3, 0] = x_rep.reshape(-1, 3)
    base[:, :3, 1] = np.cross(z, x_rep).reshape(-1, 3)
    base[:, :3, 2] = z.reshape(-1, 3)
    base[:, :3, 3] = np.repeat(0.5 * (p1 + p2), params.n_approach, axis=0)
    base_width = np.repeat(width, params.n_approach)
    base_opening = np.minimum(base_width + params.opening_margin_mm, 85.0)
    if len(base):
        free = _collision_free(base, base_opening, offsets_mm, cloud, params).reshape(-1)
    else:
        free = np.zeros(0, dtype=bool)
    # Candidates: every base frame at every offset (offset fastest), the TCP moved back by it.
    frames = np.repeat(base, n_off, axis=0)
    offsets = np.tile(offsets_mm, len(base))
    frames[:, :3, 3] -= offsets[:, None] * frames[:, :3, 2]
    widths = np.repeat(base_width, n_off)
    openings = np.repeat(base_opening, n_off)
    n_rep = params.n_approach * n_off

    result = GraspCandidates(
        mesh_hash=key[0],
        T_obj_grasp=frames[free],
        width_mm=widths[free],
        opening_mm=openings[free],
        quality=np.repeat(quality, n_rep)[free],
        contacts_mm=np.repeat(np.stack([p1, p2], axis=1), n_rep, axis=0)[free],
        tcp_offset_mm=offsets[free],
        centre_mm=centre,
        diameter_mm=float(np.linalg.norm(extents)),
        n_pairs=n_pairs,
    )
    logger.debug("shape %s: %d antipodal pairs, %d collision-free grasps", key[0][:8], n_pairs, len(result))
    _CACHE[key] = result
    if len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return result


def _as_mesh(obj: Any) -> trimesh.Trimesh:
    """The model-frame mesh (mm) of an ``ObjectAsset``-like object or of a mesh itself."""
    if isinstance(obj, trimesh.Trimesh):
        return obj
    mesh = getattr(obj, "mesh_mm", None)
    if isinstance(mesh, trimesh.Trimesh):
        return mesh
    raise TasksError(
        f"grasp planning needs a trimesh.Trimesh in mm or an object with .mesh_mm (an ObjectAsset), "
        f"got {type(obj).__name__}"
    )


def _check_pose(R: np.ndarray, t_mm: np.ndarray) -> None:
    if R.shape != (3, 3) or t_mm.shape != (3,):
        raise ActionError(f"pose needs R (3, 3) and t_mm (3,), got {R.shape} and {t_mm.shape}")
    if not (np.isfinite(R).all() and np.isfinite(t_mm).all()):
        raise ActionError("pose contains NaN or inf; pass a finite R_cam_obj and t_cam_obj_mm")
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0.0:
        raise ActionError("R_cam_obj is not a rotation (R^T R != I or det < 0); orthonormalise it")


def clear_of_table(
    frames_world_mm: np.ndarray,
    opening_mm: np.ndarray,
    table_z_mm: float,
    clearance_mm: float,
    where: np.ndarray | None = None,
) -> np.ndarray:
    """(M,) bool: at grasp pose m (world frame, z up, mm) every gripper box stays ``clearance_mm``
    above the table top (boxes at the grasp pose, not swept: the stand-off is higher). Rows where
    ``where`` is False are not tested (and come back False)."""
    openings = np.round(np.asarray(opening_mm, dtype=np.float64), 1)
    ok = np.zeros(len(openings), dtype=bool)
    test = np.ones(len(openings), dtype=bool) if where is None else np.asarray(where, dtype=bool)
    for opening in np.unique(openings[test]):
        sel = np.nonzero(test & (openings == opening))[0]
        boxes = _gripper_boxes_grasp_frame_mm(float(opening), 0.0)  # (G, 2, 3)
        corners = np.stack(
            [
                np.stack([boxes[:, a, 0], boxes[:, b, 1], boxes[:, c, 2]], axis=1)
                for a in (0, 1)
                for b in (0, 1)
                for c in (0, 1)
            ],
            axis=1,
        ).reshape(-1, 3)  # (G*8, 3)
        world = frames_world_mm[sel, :3, :3] @ corners.T + frames_world_mm[sel, :3, 3:4]  # (S, 3, G*8)
        ok[sel] = world[:, 2, :].min(axis=1) >= table_z_mm + clearance_mm
    return ok


def rank_grasps(
    candidates: GraspCandidates,
    T_world_obj_mm: np.ndarray,
    table_z_mm: float = 0.0,
    table_clearance_mm: float = 4.0,
    max_approach_from_down_deg: float = 80.0,
    mass_kg: float | None = None,
    max_gravity_torque_nm: float = MAX_GRAVITY_TORQUE_NM,
) -> tuple[np.ndarray, np.ndarray]:
    """Executable candidates for an object at ``T_world_obj_mm`` (world z up), best first.

    Keeps grasps whose approach axis is within ``max_approach_from_down_deg`` of straight down,
    whose gripper boxes at the grasp pose stay ``table_clearance_mm`` above the table and, when
    ``mass_kg`` is given, whose contacts hold the weight with a lever arm small enough that the
    gravity torque m g d (d: horizontal distance from the contact midpoint to the centre of
    mass) stays below ``max_gravity_torque_nm`` -- the pads cannot resist more and the object
    swings out (a frying pan held at its handle).
    Score in [0, 1] = 0.35 x antipodal quality + 0.35 x verticality of the approach (cosine with
    straight down) + 0.2 x closeness of the contacts to the centre of mass (1 at the centre, 0
    at half the diameter or farther) + 0.1 x how centred the contacts are on the pads (1 at no
    TCP offset). Returns (indices into ``candidates``, scores).
    """
    if len(candidates) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    T = np.asarray(T_world_obj_mm, dtype=np.float64)
    frames = T[None] @ candidates.T_obj_grasp  # (M, 4, 4) world grasp frames
    approach_down = -frames[:, 2, 2]
    ok = approach_down >= math.cos(math.radians(max_approach_from_down_deg))
    ok &= clear_of_table(frames, candidates.opening_mm, table_z_mm, table_clearance_mm, ok)
    centre_world = T[:3, :3] @ candidates.centre_mm + T[:3, 3]
    if mass_kg is not None:
        mid_all = frames[:, :3, 3] + candidates.tcp_offset_mm[:, None] * frames[:, :3, 2]
        lever_m = np.linalg.norm((mid_all - centre_world)[:, :2], axis=1) / 1000.0
        ok &= float(mass_kg) * 9.81 * lever_m <= max_gravity_torque_nm
    idx = np.nonzero(ok)[0]
    contact_mid = frames[idx, :3, 3] + candidates.tcp_offset_mm[idx, None] * frames[idx, :3, 2]
    off_centre = np.linalg.norm(contact_mid - centre_world, axis=1)
    closeness = 1.0 - np.minimum(1.0, off_centre / (0.5 * max(candidates.diameter_mm, 1e-6)))
    max_offset = max(float(candidates.tcp_offset_mm.max(initial=0.0)), 1e-6)
    centred = 1.0 - candidates.tcp_offset_mm[idx] / max_offset
    score = 0.35 * candidates.quality[idx] + 0.35 * approach_down[idx] + 0.2 * closeness + 0.1 * centred
    order = np.argsort(-score, kind="stable")
    return idx[order], score[order]


#: Farthest a gripper part gets from the TCP during an approach (stand-off + gripper length), mm.
_GRIPPER_REACH_MM = 320.0


def _clear_of_obstacles(
    candidates: GraspCandidates,
    idx: np.ndarray,
    T_cam_obj: np.ndarray,
    obstacles_cam_mm: np.ndarray,
    max_points: int,
    params: GraspParams | None,
) -> np.ndarray:
    """(len(idx),) bool: candidate ``idx[k]`` keeps its swept gripper clear of every obstacle point."""
    pts = np.asarray(obstacles_cam_mm, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    # Into the object frame, and only what the gripper could reach from any candidate.
    local = (pts - T_cam_obj[:3, 3]) @ T_cam_obj[:3, :3]
    local = local[
        np.linalg.norm(local - candidates.centre_mm, axis=1)
        < 0.5 * candidates.diameter_mm + _GRIPPER_REACH_MM
    ]
    if len(local) == 0:
        return np.ones(len(idx), dtype=bool)
    if len(local) > max_points:
        local = local[np.linspace(0, len(local) - 1, max_points).astype(np.int64)]
    frames = candidates.T_obj_grasp[idx]
    return _collision_free(frames, candidates.opening_mm[idx], np.zeros(1), local, params or GraspParams())[
        :, 0
    ]


def obstacle_points_from_depth(
    depth_m: np.ndarray,
    K: np.ndarray,
    target_mask: np.ndarray,
    T_world_cam_mm: np.ndarray,
    table_z_mm: float,
    mask_margin_px: int = 3,
    table_margin_mm: float = 3.0,
) -> np.ndarray:
    """(N, 3) camera-frame points (mm) of everything but the target and the table top, from a depth image.

    The target's mask is grown by ``mask_margin_px`` so its own silhouette edge is not taken
    for an obstacle; points within ``table_margin_mm`` of the table plane (or below it) are
    dropped, as the table is handled by the clearance test of ``rank_grasps``.
    """
    import cv2

    from sim_scenes.conventions import backproject_depth

    mask = np.asarray(target_mask, dtype=np.uint8)
    if mask_margin_px > 0:
        kernel = np.ones((2 * mask_margin_px + 1, 2 * mask_margin_px + 1), dtype=np.uint8)
        mask = np.asarray(cv2.dilate(mask, kernel), dtype=np.uint8)
    points_mm = backproject_depth(depth_m, K, mask == 0) * 1000.0
    T = np.asarray(T_world_cam_mm, dtype=np.float64)
    z_world = points_mm @ T[2, :3] + T[2, 3]
    return points_mm[z_world > table_z_mm + table_margin_mm]


def grasp_from_pose(
    pose: PoseLike,
    obj: Any,
    T_world_cam_mm: np.ndarray,
    table_z_mm: float = 0.0,
    params: GraspParams | None = None,
    table_clearance_mm: float = 4.0,
    obstacles_cam_mm: np.ndarray | None = None,
    max_obstacle_points: int = 4096,
) -> Grasp | None:
    """The best executable grasp (camera frame, mm) for an object seen at ``pose``, or None.

    ``obstacles_cam_mm``: optional (N, 3) points of everything else in the scene (camera frame,
    mm; e.g. ``obstacle_points_from_depth``): grasps whose gripper, swept over the approach,
    would come within ``params.collision_margin_mm`` of one are dropped (points farther than
    the gripper can reach are ignored; at most ``max_obstacle_points``, evenly subsampled).

    ``pose``: object pose in the OpenCV camera frame (``R_cam_obj``, ``t_cam_obj_mm``): a
    ``PoseEstimate`` or, for the oracle, the ground truth ``InstanceGT``. ``obj``: the object's
    ``ObjectAsset`` (grasps planned on its collision parts) or its model-frame mesh in mm. ``T_world_cam_mm``: (4, 4) camera pose in the
    world (z up, table top at ``table_z_mm``). Returns None when no candidate is executable
    (object too wide for the 85 mm opening, every approach blocked by the table, or every
    grasp too far from the centre of mass for the object's weight, see ``rank_grasps``).
    """
    R = np.asarray(pose.R_cam_obj, dtype=np.float64)
    t = np.asarray(pose.t_cam_obj_mm, dtype=np.float64).reshape(-1)
    _check_pose(R, t)
    candidates = antipodal_candidates(grasp_shape_mm(obj), params)
    T_cam_obj = np.eye(4)
    T_cam_obj[:3, :3] = R
    T_cam_obj[:3, 3] = t
    T_world_cam = np.asarray(T_world_cam_mm, dtype=np.float64)
    mass = getattr(obj, "mass_kg", None)
    idx, scores = rank_grasps(
        candidates,
        T_world_cam @ T_cam_obj,
        table_z_mm,
        table_clearance_mm,
        mass_kg=None if mass is None else float(mass),
    )
    if obstacles_cam_mm is not None and len(idx):
        keep = _clear_of_obstacles(candidates, idx, T_cam_obj, obstacles_cam_mm, max_obstacle_points, params)
        idx, scores = idx[keep], scores[keep]
    if len(idx) == 0:
        return None
    best = int(idx[0])
    T_cam_grasp = T_cam_obj @ candidates.T_obj_grasp[best]
    return Grasp(
        R_cam_grasp=T_cam_grasp[:3, :3].copy(),
        t_cam_grasp_mm=T_cam_grasp[:3, 3].copy(),
        opening_mm=float(candidates.opening_mm[best]),
        width_mm=float(candidates.width_mm[best]),
        score=float(scores[0]),
        candidate_index=best,
    )
