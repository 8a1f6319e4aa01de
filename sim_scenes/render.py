"""The scene renderer: one MuJoCo model holding every library object, drawn with exact masks.

All library objects live in one render model as mocap bodies, so the GL context (and its
uploaded meshes and textures) is created once per renderer, not once per scene; a scene only
moves bodies, hides the absent ones (geom groups) and sets camera, lights and table.

Pixel windows: every render takes a ``PixelWindow`` in the full image's pixel grid and sets
the GL frustum to exactly that window, optionally ``scale`` times coarser. A window may reach
beyond the image: that is how amodal masks include the silhouette outside the image border
(BOP counts those pixels in ``px_count_all``; BOP renders on a 3x canvas, and windows here are
clipped to the same 3x canvas, so the counts agree). A window covering only one object makes
its amodal mask cheap, and a coarse window over the target makes the occlusion search cheap.

Camera: OpenCV intrinsics (fx = fy, any principal point) and ``T_world_cam`` from
``sim_scenes.conventions``. Depth is metric z along the optical axis (float32 metres).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np
from tqdm import tqdm

from sim_scenes.conventions import T_world_cam_to_mujoco_cam, invert_T, project_points
from sim_scenes.errors import SimScenesError, gl_context_error
from sim_scenes.objects import ObjectAsset

__all__ = [
    "PixelWindow",
    "Lighting",
    "TableLook",
    "SceneRenderer",
    "TABLE_TEXTURES",
    "window_of_points",
]

log = logging.getLogger(__name__)

#: Procedural table-top textures available to ``TableLook.texture``.
TABLE_TEXTURES = ("wood", "checker", "noise", "plain")
_NEAR_M = 0.02
_FAR_M = 30.0
_GROUP_SHOWN, _GROUP_STATIC, _GROUP_HIDDEN = 0, 2, 3


@dataclass(frozen=True)
class PixelWindow:
    """A pixel rectangle ``[u0, u0 + width) x [v0, v0 + height)`` of the full image's grid (may exceed it)."""

    u0: int
    v0: int
    width: int
    height: int

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise SimScenesError(f"PixelWindow {self} is empty; width and height must be >= 1")

    @property
    def u1(self) -> int:
        return self.u0 + self.width

    @property
    def v1(self) -> int:
        return self.v0 + self.height

    def clip(self, other: PixelWindow) -> PixelWindow | None:
        """Intersection with ``other`` (None when they do not overlap)."""
        u0, v0 = max(self.u0, other.u0), max(self.v0, other.v0)
        u1, v1 = min(self.u1, other.u1), min(self.v1, other.v1)
        if u1 <= u0 or v1 <= v0:
            return None
        return PixelWindow(u0, v0, u1 - u0, v1 - v0)

    def grown(self, pad: int) -> PixelWindow:
        return PixelWindow(self.u0 - pad, self.v0 - pad, self.width + 2 * pad, self.height + 2 * pad)


def window_of_points(uv: np.ndarray, pad_px: int = 2) -> PixelWindow:
    """Smallest integer window containing the (N, 2) pixel points, grown by ``pad_px``."""
    lo = np.floor(uv.min(axis=0)).astype(int) - pad_px
    hi = np.ceil(uv.max(axis=0)).astype(int) + pad_px
    return PixelWindow(int(lo[0]), int(lo[1]), int(max(hi[0] - lo[0], 1)), int(max(hi[1] - lo[1], 1)))


@dataclass(frozen=True)
class Lighting:
    """Scene lighting. Directions point from the light towards the scene (world frame, unit-less)."""

    key_dir: tuple[float, float, float] = (0.3, 0.2, -1.0)
    key_diffuse: float = 0.7
    fill_dir: tuple[float, float, float] = (-0.5, -0.3, -0.8)
    fill_diffuse: float = 0.25
    ambient: float = 0.3
    headlight: float = 0.15
    shadows: bool = True


@dataclass(frozen=True)
class TableLook:
    """Table top: size (x, y) and height in metres, procedural texture and its RGB tint."""

    size_xy_m: tuple[float, float] = (1.2, 0.8)
    height_m: float = 0.75
    thickness_m: float = 0.04
    texture: str = "wood"
    rgb: tuple[float, float, float] = (0.75, 0.6, 0.45)
    floor_rgb: tuple[float, float, float] = (0.5, 0.5, 0.5)

    def __post_init__(self) -> None:
        if self.texture not in TABLE_TEXTURES:
            raise SimScenesError(f"table texture {self.texture!r} is unknown; pick one of {TABLE_TEXTURES}")
        if min(self.size_xy_m) <= 0.05 or self.height_m < 0 or self.thickness_m <= 0:
            raise SimScenesError(f"table {self.size_xy_m} m at height {self.height_m} m: sizes must be > 0.05 m, height >= 0")


@dataclass
class _Handles:
    body_mocap: dict[str, int] = field(default_factory=dict)  # name -> mocap index
    geoms: dict[str, np.ndarray] = field(default_factory=dict)  # name -> visual geom ids
    table_geom: int = -1
    floor_geom: int = -1
    table_mats: dict[str, int] = field(default_factory=dict)
    camera: int = 0
    key_light: int = 0
    fill_light: int = 1


class SceneRenderer:
    """Renders scenes of library objects with exact per-object masks.

    Create once and reuse (building uploads every mesh and texture to the GL context); close
    with ``close()`` or use as a context manager. Not thread-safe; one per process/worker.

    Args:
        assets: every object a scene may contain (all of a library).
        max_width, max_height: the largest window that will be rendered in one pass (the
            offscreen buffer size); windows larger than that are rendered in tiles.
    """

    def __init__(self, assets: Sequence[ObjectAsset], max_width: int = 1920, max_height: int = 1440) -> None:
        self._gl = None
        self._context: mujoco.MjrContext | None = None
        self._assets = {a.name: a for a in assets}
        self.max_width, self.max_height = int(max_width), int(max_height)
        self.model, self._handles = _build_model(list(assets), self.max_width, self.max_height)
        self.data = mujoco.MjData(self.model)
        try:
            self._gl = mujoco.GLContext(self.max_width, self.max_height)
            self._gl.make_current()
            self._context = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_100)
        except Exception as exc:  # mujoco.FatalError, GLFW/EGL errors: name the backend and the fix
            raise gl_context_error(exc) from exc
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR  # reversed Z: near 1, far 0
        self._scene = mujoco.MjvScene(self.model, maxgeom=max(64, 4 * len(assets) + 16))
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = self._handles.camera
        self._geom_label = np.full(self.model.ngeom, -1, dtype=np.int32)
        self._all_object_geoms = (
            np.concatenate(list(self._handles.geoms.values())) if self._handles.geoms else np.zeros(0, int)
        )
        self._present: list[str] = []
        self._K = np.eye(3)
        self._T_world_cam = np.eye(4)
        self._T_cam_world = np.eye(4)
        self._image_size = (640, 480)
        self._shadows = True
        self.model.geom_group[self._all_object_geoms] = _GROUP_HIDDEN
        # Hidden objects park far below the floor so they never enter light/shadow frusta either.
        self.data.mocap_pos[:] = np.array([0.0, 0.0, -50.0])

    # -- lifetime -------------------------------------------------------------------------------------
    def close(self) -> None:
        """Free the GL context (safe to call twice)."""
        if self._context is not None and self._gl is not None:
            self._gl.make_current()
            self._context.free()
        self._context = None
        if self._gl is not None:
            self._gl.free()
        self._gl = None

    def __enter__(self) -> SceneRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: GL may already be gone
            pass

    # -- scene state ---------------------------------------------------------------------------------
    @property
    def present(self) -> list[str]:
        """Names of the objects in the current scene; segmentation labels index this list."""
        return list(self._present)

    def set_scene(
        self,
        poses_world_obj: Mapping[str, np.ndarray],
        table: TableLook | None = None,
        lighting: Lighting | None = None,
    ) -> None:
        """Show exactly these objects at these (4, 4) poses (translation in metres); hide all others."""
        unknown = [n for n in poses_world_obj if n not in self._handles.body_mocap]
        if unknown:
            raise SimScenesError(f"objects {unknown} are not in this renderer's library; rebuild it after add_mesh")
        self._present = list(poses_world_obj)
        self.data.mocap_pos[:] = np.array([0.0, 0.0, -50.0])
        self._geom_label[:] = -1
        for label, (name, T) in enumerate(poses_world_obj.items()):
            self.set_pose(name, T)
            self._geom_label[self._handles.geoms[name]] = label
        self._show(self._present)
        if table is not None:
            self._set_table(table)
        if lighting is not None:
            self._set_lighting(lighting)
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def set_pose(self, name: str, T_world_obj: np.ndarray, *, update: bool = False) -> None:
        """Move one present object (4, 4 pose, metres). ``update=True`` recomputes kinematics now."""
        i = self._handles.body_mocap[name]
        T = np.asarray(T_world_obj, dtype=np.float64)
        self.data.mocap_pos[i] = T[:3, 3]
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(T[:3, :3]).ravel())
        self.data.mocap_quat[i] = quat
        if update:
            mujoco.mj_kinematics(self.model, self.data)

    def set_camera(self, T_world_cam_m: np.ndarray, K: np.ndarray, width: int, height: int) -> None:
        """OpenCV camera pose (translation in metres), (3, 3) intrinsics with fx == fy, image size."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not math.isclose(K[0, 0], K[1, 1], rel_tol=1e-6) or K[0, 0] <= 0:
            raise SimScenesError(f"K must be (3, 3) with fx == fy > 0 (square pixels), got {K.tolist()}")
        pos, R_world_gl = T_world_cam_to_mujoco_cam(np.asarray(T_world_cam_m, dtype=np.float64))
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R_world_gl).ravel())
        c = self._handles.camera
        self.model.cam_pos[c] = pos
        self.model.cam_quat[c] = quat
        self._K = K
        self._image_size = (int(width), int(height))
        self._T_world_cam = np.asarray(T_world_cam_m, dtype=np.float64)
        self._T_cam_world = invert_T(self._T_world_cam)
        mujoco.mj_camlight(self.model, self.data)

    @property
    def image_window(self) -> PixelWindow:
        return PixelWindow(0, 0, *self._image_size)

    @property
    def canvas_window(self) -> PixelWindow:
        """BOP's 3x canvas around the image: the region in which amodal silhouettes are counted."""
        w, h = self._image_size
        return PixelWindow(-w, -h, 3 * w, 3 * h)

    def project_world(self, points_world_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) and camera-frame depths (N,) of world points (metres)."""
        p = np.asarray(points_world_m, dtype=np.float64)
        T_cam_world = self._T_cam_world
        pc = p @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        z = pc[:, 2]
        safe = pc.copy()
        safe[:, 2] = np.maximum(z, 1e-9)  # callers treat z <= near separately
        return project_points(self._K, safe), z

    def object_window(self, name: str, T_world_obj: np.ndarray, pad_px: int = 2) -> PixelWindow | None:
        """Window around the projected bounding box of an object, clipped to the 3x canvas."""
        corners = self._assets[name].bbox_corners_m
        T = np.asarray(T_world_obj, dtype=np.float64)
        uv, z = self.project_world(corners @ T[:3, :3].T + T[:3, 3])
        if np.any(z <= _NEAR_M):
            return self.canvas_window  # straddles the camera plane: take the whole canvas
        return window_of_points(uv, pad_px).clip(self.canvas_window)

    # -- rendering -------------------------------------------------------------------------------------
    def render_rgbd(self, window: PixelWindow | None = None) -> tuple[np.ndarray, np.ndarray]:
        """RGB (h, w, 3) uint8 and z-depth (h, w) float32 metres (0 where nothing was hit) of a window."""
        window = window or self.image_window
        self._show(self._present, static=True)
        rgb, raw = self._draw(window, 1, segmentation=False)
        depth = np.zeros(raw.shape, dtype=np.float32)
        hit = raw > 0.0  # reversed Z: the far plane and cleared pixels read 0
        depth[hit] = _linearize_depth(raw[hit], _NEAR_M, _FAR_M)
        return rgb, depth

    def render_labels(
        self,
        window: PixelWindow | None = None,
        scale: int = 1,
        only: Sequence[str] | None = None,
        static: bool = True,
    ) -> np.ndarray:
        """(h // scale, w // scale) int32 map of object labels (index into ``present``), -1 elsewhere.

        ``only`` restricts the drawn objects (the amodal mask of one object is ``only=[name]``
        with ``static=False``: no table, floor or other object in front of it).
        """
        window = window or self.image_window
        self._show(self._present if only is None else list(only), static=static)
        rgb, _ = self._draw(window, scale, segmentation=True)
        code = rgb[..., 0].astype(np.int32) | (rgb[..., 1].astype(np.int32) << 8) | (rgb[..., 2].astype(np.int32) << 16)
        ngeom = self._scene.ngeom
        seg_to_label = np.full(ngeom + 1, -1, dtype=np.int32)
        for k in range(ngeom):
            g = self._scene.geoms[k]
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                seg_to_label[g.segid + 1] = self._geom_label[g.objid]
        code = np.clip(code, 0, ngeom)
        return seg_to_label[code]

    def amodal_mask(self, name: str, window: PixelWindow) -> np.ndarray:
        """(h, w) bool full silhouette of one object over ``window`` (tiled if larger than the buffer)."""
        label = self._present.index(name)
        out = np.zeros((window.height, window.width), dtype=bool)
        for tile in _tiles(window, self.max_width, self.max_height):
            labels = self.render_labels(tile, 1, only=[name], static=False)
            out[tile.v0 - window.v0 : tile.v1 - window.v0, tile.u0 - window.u0 : tile.u1 - window.u0] = labels == label
        return out

    # -- internals -------------------------------------------------------------------------------------
    def _show(self, names: Sequence[str], static: bool = True) -> None:
        groups = self.model.geom_group
        groups[self._all_object_geoms] = _GROUP_HIDDEN
        for name in names:
            groups[self._handles.geoms[name]] = _GROUP_SHOWN
        self._option.geomgroup[:] = 0
        self._option.geomgroup[_GROUP_SHOWN] = 1
        self._option.geomgroup[_GROUP_STATIC] = 1 if static else 0

    def _draw(self, window: PixelWindow, scale: int, segmentation: bool) -> tuple[np.ndarray, np.ndarray]:
        if self._context is None or self._gl is None:
            raise SimScenesError("this SceneRenderer is closed; create a new one")
        if scale < 1:
            raise SimScenesError(f"scale={scale}: pass an integer >= 1")
        vw, vh = max(1, window.width // scale), max(1, window.height // scale)
        if vw > self.max_width or vh > self.max_height:
            raise SimScenesError(
                f"window {window.width}x{window.height} (scale {scale}) exceeds the renderer buffer "
                f"{self.max_width}x{self.max_height}; create the SceneRenderer with a larger max_width/max_height"
            )
        self._gl.make_current()
        mujoco.mjv_updateScene(
            self.model, self.data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        # The window edges map to the near plane through K; a coarser viewport keeps the same edges.
        f, cx, cy = self._K[0, 0], self._K[0, 2], self._K[1, 2]
        u0, u1 = window.u0, window.u0 + vw * scale
        v0, v1 = window.v0, window.v0 + vh * scale
        for cam in self._scene.camera:
            cam.frustum_near = _NEAR_M
            cam.frustum_far = _FAR_M
            cam.frustum_center = _NEAR_M * (0.5 * (u0 + u1) - cx) / f
            cam.frustum_width = _NEAR_M * 0.5 * (u1 - u0) / f
            cam.frustum_top = _NEAR_M * (cy - v0) / f
            cam.frustum_bottom = _NEAR_M * (cy - v1) / f
            cam.orthographic = 0
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = segmentation
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = segmentation
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self._shadows and not segmentation
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = not segmentation
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        flags[mujoco.mjtRndFlag.mjRND_FOG] = False
        flags[mujoco.mjtRndFlag.mjRND_HAZE] = False
        rect = mujoco.MjrRect(0, 0, vw, vh)
        mujoco.mjr_render(rect, self._scene, self._context)
        rgb = np.empty((vh, vw, 3), dtype=np.uint8)
        raw = None if segmentation else np.empty((vh, vw), dtype=np.float32)
        mujoco.mjr_readPixels(rgb, raw, rect, self._context)
        rgb = np.flipud(rgb)  # GL rows start at the bottom
        return rgb, (np.flipud(raw) if raw is not None else np.zeros(0, np.float32))

    def _set_table(self, table: TableLook) -> None:
        h = self._handles
        m = self.model
        m.geom_size[h.table_geom] = [0.5 * table.size_xy_m[0], 0.5 * table.size_xy_m[1], 0.5 * table.thickness_m]
        m.geom_pos[h.table_geom] = [0.0, 0.0, table.height_m - 0.5 * table.thickness_m]
        m.geom_matid[h.table_geom] = h.table_mats[table.texture]
        m.mat_rgba[h.table_mats[table.texture]] = [*table.rgb, 1.0]
        floor_mat = m.geom_matid[h.floor_geom]
        m.mat_rgba[floor_mat] = [*table.floor_rgb, 1.0]
        # the geom's bounding radius decides culling: keep it consistent with the new size
        m.geom_rbound[h.table_geom] = float(np.linalg.norm(m.geom_size[h.table_geom]))

    def _set_lighting(self, lighting: Lighting) -> None:
        m = self.model
        for idx, direction, diffuse in (
            (self._handles.key_light, lighting.key_dir, lighting.key_diffuse),
            (self._handles.fill_light, lighting.fill_dir, lighting.fill_diffuse),
        ):
            d = np.asarray(direction, dtype=np.float64)
            d = d / max(float(np.linalg.norm(d)), 1e-9)
            m.light_dir[idx] = d
            m.light_pos[idx] = -3.0 * d + np.array([0.0, 0.0, 0.75])
            m.light_diffuse[idx] = [diffuse] * 3
        m.light_ambient[self._handles.key_light] = [lighting.ambient] * 3
        m.light_ambient[self._handles.fill_light] = [0.0] * 3
        m.vis.headlight.diffuse[:] = [lighting.headlight] * 3
        m.vis.headlight.ambient[:] = [0.0] * 3
        m.light_castshadow[self._handles.key_light] = lighting.shadows
        self._shadows = lighting.shadows


def _tiles(window: PixelWindow, max_w: int, max_h: int) -> list[PixelWindow]:
    tiles = []
    for v0 in range(window.v0, window.v1, max_h):
        for u0 in range(window.u0, window.u1, max_w):
            tiles.append(PixelWindow(u0, v0, min(max_w, window.u1 - u0), min(max_h, window.v1 - v0)))
    return tiles


def _linearize_depth(raw: np.ndarray, near: float, far: float) -> np.ndarray:
    """Metric z from MuJoCo's reversed-Z depth buffer (float32 perspective matrix, float64 inverse)."""
    zfar, znear = np.float32(far), np.float32(near)
    c_coef = -(zfar + znear) / (zfar - znear)
    d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
    c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)
    d_coef = np.float32(-0.5) * d_coef
    return (d_coef / (raw.astype(np.float64) + c_coef)).astype(np.float32)


def _table_texture(kind: str, size: int = 256) -> np.ndarray:
    """(size, size, 3) uint8 greyscale-ish texture, tinted by the material colour at run time."""
    rng = np.random.default_rng(12345)  # fixed: textures are part of the renderer, not of a scene
    y, x = np.mgrid[0:size, 0:size].astype(np.float64) / size
    if kind == "wood":
        grain = np.sin(2 * np.pi * (12 * y + 0.6 * np.sin(2 * np.pi * 1.5 * x) + 0.3 * rng.random((1, size))))
        value = 0.78 + 0.12 * grain + 0.05 * rng.standard_normal((size, size))
    elif kind == "checker":
        value = np.where(((x * 8).astype(int) + (y * 8).astype(int)) % 2 == 0, 0.95, 0.6)
    elif kind == "noise":
        coarse = rng.random((16, 16))
        value = 0.65 + 0.3 * np.kron(coarse, np.ones((size // 16, size // 16))) + 0.05 * rng.standard_normal((size, size))
    else:
        value = np.full((size, size), 0.9)
    grey = (np.clip(value, 0, 1) * 255).astype(np.uint8)
    return np.ascontiguousarray(np.repeat(grey[:, :, None], 3, axis=2))


def _add_texture(spec: mujoco.MjSpec, name: str, image: np.ndarray) -> None:
    tex = spec.add_texture()
    tex.name = name
    tex.type = mujoco.mjtTexture.mjTEXTURE_2D
    tex.width = int(image.shape[1])
    tex.height = int(image.shape[0])
    tex.nchannel = 3
    tex.data = np.ascontiguousarray(image).tobytes()


def _build_model(assets: list[ObjectAsset], max_w: int, max_h: int) -> tuple[mujoco.MjModel, _Handles]:
    spec = mujoco.MjSpec()
    spec.modelname = "waldo_scene_render"
    spec.visual.global_.offwidth = max_w
    spec.visual.global_.offheight = max_h
    spec.visual.quality.shadowsize = 1024
    spec.visual.quality.offsamples = 0  # no MSAA: RGB, depth and masks share pixel coverage
    spec.visual.map.znear = _NEAR_M
    spec.visual.map.zfar = _FAR_M
    spec.stat.extent = 1.0
    spec.stat.center = [0.0, 0.0, 0.75]
    handles = _Handles()

    sky = spec.add_texture()
    sky.name = "sky"
    sky.type = mujoco.mjtTexture.mjTEXTURE_SKYBOX
    sky.builtin = mujoco.mjtBuiltin.mjBUILTIN_GRADIENT
    sky.rgb1 = [0.85, 0.87, 0.9]
    sky.rgb2 = [0.55, 0.58, 0.62]
    sky.width = 64
    sky.height = 64

    for kind in TABLE_TEXTURES:
        _add_texture(spec, f"table_{kind}", _table_texture(kind))
        mat = spec.add_material()
        mat.name = f"table_{kind}"
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"table_{kind}"
        mat.texrepeat = [2.0, 2.0]
        mat.specular = 0.15
        mat.shininess = 0.2
    _add_texture(spec, "floor", _table_texture("noise", 128))
    floor_mat = spec.add_material()
    floor_mat.name = "floor"
    floor_mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "floor"
    floor_mat.texrepeat = [6.0, 6.0]

    world = spec.worldbody
    floor = world.add_geom()
    floor.name = "floor"
    floor.type = mujoco.mjtGeom.mjGEOM_PLANE
    floor.size = [8.0, 8.0, 0.1]
    floor.material = "floor"
    floor.group = _GROUP_STATIC
    table = world.add_geom()
    table.name = "table"
    table.type = mujoco.mjtGeom.mjGEOM_BOX
    table.size = [0.6, 0.4, 0.02]
    table.pos = [0.0, 0.0, 0.73]
    table.material = "table_wood"
    table.group = _GROUP_STATIC

    for name in ("key", "fill"):
        light = world.add_light()
        light.name = name
        light.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
        light.dir = [0.3, 0.2, -1.0]
        light.pos = [0.0, 0.0, 3.0]
        light.castshadow = name == "key"
    cam = world.add_camera()
    cam.name = "cv"
    cam.fovy = 45.0

    # WALDO_BENCH_NO_PROGRESS=1 (set by `waldo-bench ... --no-progress`, inherited by workers) hides it
    quiet = os.environ.get("WALDO_BENCH_NO_PROGRESS", "") not in ("", "0")
    for asset in tqdm(assets, desc="render model", unit="obj", disable=quiet or len(assets) < 10):
        rm = asset.render_mesh
        mesh = spec.add_mesh()
        mesh.name = f"{asset.name}_mesh"
        mesh.uservert = rm.vertices_m.astype(np.float64).ravel().tolist()
        mesh.userface = rm.faces.ravel().tolist()
        mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL  # visual only: open scans are fine
        mat = spec.add_material()
        mat.name = f"{asset.name}_mat"
        mat.specular = 0.2
        mat.shininess = 0.3
        if rm.texture_rgb is not None and rm.texcoords is not None and rm.face_texcoords is not None:
            mesh.usertexcoord = rm.texcoords.astype(np.float64).ravel().tolist()
            mesh.userfacetexcoord = rm.face_texcoords.ravel().tolist()
            _add_texture(spec, f"{asset.name}_tex", rm.texture_rgb)
            mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"{asset.name}_tex"
            mat.rgba = [1.0, 1.0, 1.0, 1.0]
        else:
            mat.rgba = [float(c) for c in rm.rgba[:3]] + [1.0]
        body = world.add_body()
        body.name = f"obj_{asset.name}"
        body.mocap = True
        body.pos = [0.0, 0.0, -50.0]
        geom = body.add_geom()
        geom.name = f"{asset.name}_vis"
        geom.type = mujoco.mjtGeom.mjGEOM_MESH
        geom.meshname = mesh.name
        geom.material = mat.name
        geom.contype = 0
        geom.conaffinity = 0
        geom.group = _GROUP_HIDDEN

    model = spec.compile()
    for asset in assets:  # read handles by name, never by index arithmetic
        handles.body_mocap[asset.name] = int(model.body_mocapid[model.body(f"obj_{asset.name}").id])
        handles.geoms[asset.name] = np.array([model.geom(f"{asset.name}_vis").id])
    handles.table_geom = model.geom("table").id
    handles.floor_geom = model.geom("floor").id
    handles.table_mats = {k: model.material(f"table_{k}").id for k in TABLE_TEXTURES}
    handles.camera = model.camera("cv").id
    handles.key_light = model.light("key").id
    handles.fill_light = model.light("fill").id
    return model, handles
