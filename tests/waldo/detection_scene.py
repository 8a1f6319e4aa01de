"""A small rendered table-top scene for the detector tests: a red can and a blue-green box standing
on a tilted, grey, noise-textured support plane, composited by depth from MeshRenderer renders."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from sim_scenes.bop import ModelEntry
from sim_scenes.types import Frame, InstanceGT, ModelInfo

W, H = 320, 240
K = np.array([[280.0, 0.0, W / 2], [0.0, 280.0, H / 2], [0.0, 0.0, 1.0]])
TILT_DEG = 50.0  # angle between the optical axis and the table


def _coloured(mesh: trimesh.Trimesh, rgb: tuple[int, int, int], seed: int) -> trimesh.Trimesh:
    rng = np.random.default_rng(seed)
    colours = np.clip(np.asarray(rgb)[None] + rng.integers(-12, 13, size=(len(mesh.vertices), 3)), 0, 255)
    mesh.visual.vertex_colors = np.concatenate([colours, np.full((len(colours), 1), 255)], axis=1).astype(np.uint8)
    return mesh


def can_mesh() -> trimesh.Trimesh:
    """A 70 mm wide, 100 mm tall red cylinder, axis along its z."""
    return _coloured(trimesh.creation.cylinder(radius=35.0, height=100.0, sections=48).subdivide(), (200, 30, 30), 1)


def box_mesh() -> trimesh.Trimesh:
    """A 90 x 60 x 40 mm blue-green box."""
    return _coloured(trimesh.creation.box(extents=(90.0, 60.0, 40.0)).subdivide().subdivide(), (30, 150, 170), 2)


def table_normal() -> np.ndarray:
    """Unit normal of the table in the camera frame, pointing towards the camera."""
    a = np.deg2rad(TILT_DEG)
    return np.array([0.0, -np.cos(a), -np.sin(a)])


@dataclass(frozen=True)
class Scene:
    frame: Frame
    models: list[ModelEntry]


def _info(obj_id: int, mesh: trimesh.Trimesh) -> ModelInfo:
    extent = np.asarray(mesh.extents, dtype=np.float64)
    return ModelInfo(obj_id=obj_id, diameter_mm=float(np.linalg.norm(extent)), min_xyz_mm=-extent / 2, size_xyz_mm=extent)


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        return (-1, -1, -1, -1)
    return (int(cols.min()), int(rows.min()), int(np.ptp(cols) + 1), int(np.ptp(rows) + 1))


def table_only(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """RGB and depth (m) of the bare table: nothing stands on it."""
    rng = np.random.default_rng(seed)
    n = table_normal()
    cols, rows = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones_like(cols)], axis=-1)
    t = float(n @ np.array([0.0, 0.0, 600.0])) / (rays @ n)
    depth = np.where(t > 0, t / 1000.0, 0.0).astype(np.float32)
    return np.clip(140 + rng.normal(0, 10, size=(H, W, 3)), 0, 255).astype(np.uint8), depth


def table_scene(renderer, seed: int = 0, box_offset_mm: float = 95.0) -> Scene:
    """Can (obj 1) and box (obj 2) side by side on the table, 600 mm from the camera."""
    rng = np.random.default_rng(seed)
    n = table_normal()
    p0 = np.array([0.0, 0.0, 600.0])
    x_axis = np.array([1.0, 0.0, 0.0])
    y_axis = np.cross(n, x_axis)
    R = np.stack([x_axis, y_axis, n], axis=1)  # object z along the table normal (upright)
    meshes = {1: can_mesh(), 2: box_mesh()}
    heights = {1: 100.0, 2: 40.0}
    offsets = {1: -70.0, 2: box_offset_mm - 70.0}
    # the table: ray-plane intersection per pixel, grey with texture noise
    cols, rows = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones_like(cols)], axis=-1)
    d0 = -float(n @ p0)
    t = -d0 / (rays @ n)
    depth = np.where(t > 0, t / 1000.0, 0.0).astype(np.float32)  # z of the ray point = t (ray z = 1)
    rgb = np.clip(140 + rng.normal(0, 10, size=(H, W, 3)), 0, 255).astype(np.uint8)
    seg = np.full((H, W), -1, dtype=np.int32)
    fulls, poses = {}, {}
    for i, obj_id in enumerate((1, 2)):
        t_obj = p0 + offsets[obj_id] * x_axis + n * heights[obj_id] / 2
        poses[obj_id] = (R, t_obj)
        o_rgb, o_depth, o_mask = renderer.render(meshes[obj_id], K, R, t_obj, W, H)
        fulls[obj_id] = o_mask
        closer = o_mask & (o_depth < depth)
        depth[closer] = o_depth[closer]
        rgb[closer] = o_rgb[closer]
        seg[closer] = i
    instances = []
    for i, obj_id in enumerate((1, 2)):
        visib = seg == i
        full = fulls[obj_id]
        instances.append(InstanceGT(
            obj_id=obj_id, R_cam_obj=poses[obj_id][0], t_cam_obj_mm=poses[obj_id][1], mask_full=full, mask_visib=visib,
            px_count_all=int(full.sum()), px_count_valid=int(full.sum()), px_count_visib=int(visib.sum()),
            visib_fract=float(visib.sum() / max(full.sum(), 1)), bbox_obj=_bbox(full), bbox_visib=_bbox(visib),
        ))
    frame = Frame(rgb=rgb, depth_m=depth, segmentation=seg, K=K, T_world_cam=np.eye(4), instances=tuple(instances),
                  target_index=0)
    models = [ModelEntry(obj_id=o, mesh_mm=meshes[o], info=_info(o, meshes[o])) for o in (1, 2)]
    return Scene(frame=frame, models=models)
