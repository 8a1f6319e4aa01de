"""Render one object mesh alone at a pose with an OpenCV camera (templates for waldo, depth for VSD).

``MeshRenderer`` implements ``waldo.types.TemplateRenderer`` with MuJoCo offscreen rendering:

* The mesh (BOP model frame, millimetres) is converted to metres and compiled once into a tiny
  MjSpec model (one mocap body carrying the mesh, one camera at the world origin). Compiled
  models are cached by a content hash of the mesh (vertices, faces, UVs, colours, texture), so
  rendering the same object again costs only the draw.
* MuJoCo's ``MjrContext`` holds one model's meshes and textures on the GPU, so a single GL
  context is shared by all cached models and each model keeps its own ``MjrContext`` with an
  offscreen framebuffer grown to the largest image requested so far (this replaces "one
  ``mujoco.Renderer`` per size": ``mujoco.Renderer`` is bound to one model).
* Intrinsics: after MuJoCo builds the scene we overwrite the GL camera frustum from ``K`` (left,
  right, top, bottom at the near plane) and set near/far planes tightly around the object. MuJoCo
  4's frustum takes any principal point and separate horizontal/vertical extents, so off-centre
  ``(cx, cy)`` and ``fx != fy`` render exactly, without a larger canvas or a crop, and so does a
  crop window (``roi``: the same K shifted). Skewed intrinsics raise ``RenderError``.
* Appearance: the mesh's texture through its UVs when trimesh has a ``TextureVisuals`` with an
  image; else face colours, or vertex colours averaged per face (MuJoCo meshes carry no vertex
  colours, so colours are baked into a small texture atlas, one texel per distinct colour); else
  uniform grey. Lighting is a camera headlight without shadows.
* Depth is metric z along the optical axis in metres (0 off the object); the mask is where the
  depth buffer was written, so mask and depth agree pixel for pixel. Pixel centres are at
  ``(col + 0.5, row + 0.5)`` as in ``sim_scenes.conventions.project_points``.

``MUJOCO_GL`` must be set (``egl`` or ``osmesa``) before ``mujoco`` is first imported; this module
defaults it to ``egl``.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import weakref
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import trimesh

os.environ.setdefault("MUJOCO_GL", "egl")  # headless; must precede the first `import mujoco`
import mujoco  # noqa: E402

from sim_scenes.conventions import MM_PER_M, T_world_cam_to_mujoco_cam  # noqa: E402
from sim_scenes.errors import MeshError, RenderError, gl_context_error  # noqa: E402

__all__ = ["MeshRenderer", "mesh_content_hash"]

logger = logging.getLogger(__name__)

_GREY_RGBA = (0.6, 0.6, 0.6, 1.0)
_MAX_ATLAS_SIDE = 2048  # texels per side of a baked colour atlas


def mesh_content_hash(mesh: trimesh.Trimesh) -> str:
    """Hex digest of a mesh's geometry and appearance (vertices, faces, UVs, colours, texture)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    visual = mesh.visual
    image = _texture_image(mesh)
    if image is not None:
        h.update(b"tex")
        h.update(np.ascontiguousarray(visual.uv, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(image).tobytes())
        h.update(str(image.shape).encode())
    elif isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind in ("face", "vertex"):
        h.update(visual.kind.encode())
        colors = visual.face_colors if visual.kind == "face" else visual.vertex_colors
        h.update(np.ascontiguousarray(colors, dtype=np.uint8).tobytes())
    return h.hexdigest()


def _texture_image(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """(h, w, 3) uint8 texture of a UV-textured mesh, or None when it has none."""
    visual = mesh.visual
    if not isinstance(visual, trimesh.visual.TextureVisuals) or visual.uv is None:
        return None
    material = visual.material
    image = getattr(material, "image", None)
    if image is None:
        image = getattr(material, "baseColorTexture", None)
    if image is None or len(visual.uv) != len(mesh.vertices):
        return None
    return np.asarray(image.convert("RGB"), dtype=np.uint8)


def _face_colors_rgb(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """(F, 3) uint8 per-face colours from face or vertex colours (vertex colours averaged), or None."""
    visual = mesh.visual
    if not isinstance(visual, trimesh.visual.ColorVisuals) or visual.kind not in ("face", "vertex"):
        return None
    if visual.kind == "face":
        return np.asarray(visual.face_colors[:, :3], dtype=np.uint8)
    vc = np.asarray(visual.vertex_colors[:, :3], dtype=np.float64)
    return np.round(vc[mesh.faces].mean(axis=1)).astype(np.uint8)


@dataclass
class _CompiledMesh:
    """One mesh's compiled MuJoCo model and its GPU-side context (grown on demand)."""

    model: mujoco.MjModel
    data: mujoco.MjData
    radius_m: float  # max distance of a vertex from the model origin
    scene: mujoco.MjvScene | None = None
    context: mujoco.MjrContext | None = None
    buffer_wh: tuple[int, int] = (0, 0)


def _build_spec(mesh: trimesh.Trimesh) -> mujoco.MjSpec:
    """MjSpec with the mesh (in metres) on a mocap body and an OpenCV-identity camera at the origin."""
    spec = mujoco.MjSpec()
    spec.modelname = "mesh_render"
    vertices_m = np.asarray(mesh.vertices, dtype=np.float64) / MM_PER_M
    faces = np.asarray(mesh.faces, dtype=np.int64)
    mj_mesh = spec.add_mesh()
    mj_mesh.name = "object"
    mj_mesh.uservert = vertices_m.ravel().tolist()
    mj_mesh.userface = faces.ravel().tolist()
    # A visual-only geom: shell inertia never fails on open or thin scans.
    mj_mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL

    body = spec.worldbody.add_body()
    body.name = "object"
    body.mocap = True
    geom = body.add_geom()
    geom.name = "object"
    geom.type = mujoco.mjtGeom.mjGEOM_MESH
    geom.meshname = "object"
    geom.contype = 0
    geom.conaffinity = 0
    geom.rgba = _GREY_RGBA

    texture_rgb, texcoord, facetexcoord = _appearance(mesh)
    if texture_rgb is not None:
        mj_mesh.usertexcoord = texcoord.ravel().tolist()
        mj_mesh.userfacetexcoord = facetexcoord.ravel().tolist()
        tex = spec.add_texture()
        tex.name = "object"
        tex.type = mujoco.mjtTexture.mjTEXTURE_2D
        tex.width = int(texture_rgb.shape[1])
        tex.height = int(texture_rgb.shape[0])
        tex.nchannel = 3
        tex.data = np.ascontiguousarray(texture_rgb).tobytes()
        mat = spec.add_material()
        mat.name = "object"
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "object"
        mat.specular = 0.1
        geom.material = "object"
        geom.rgba = (1.0, 1.0, 1.0, 1.0)

    cam_pos, R_world_gl = T_world_cam_to_mujoco_cam(np.eye(4))
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R_world_gl.ravel())
    cam = spec.worldbody.add_camera()
    cam.name = "cv"
    cam.pos = cam_pos
    cam.quat = quat

    spec.visual.headlight.ambient = (0.35, 0.35, 0.35)
    spec.visual.headlight.diffuse = (0.65, 0.65, 0.65)
    spec.visual.headlight.specular = (0.1, 0.1, 0.1)
    spec.visual.quality.offsamples = 0  # no MSAA: rgb, depth and mask share exact pixel coverage
    spec.visual.quality.shadowsize = 0
    spec.stat.extent = 1.0
    return spec


def _appearance(mesh: trimesh.Trimesh) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """Texture image (h, w, 3) uint8, texcoords (T, 2) and per-face texcoord indices (F, 3).

    Returns ``(None, empty, empty)`` for an untextured, uncoloured mesh.
    """
    faces = np.asarray(mesh.faces, dtype=np.int64)
    image = _texture_image(mesh)
    if image is not None:
        uv = np.asarray(mesh.visual.uv, dtype=np.float64)
        # trimesh/OBJ put v=0 at the image bottom; MuJoCo's texture row 0 is the image top.
        texcoord = np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1)
        return image, texcoord, faces
    face_rgb = _face_colors_rgb(mesh)
    if face_rgb is None:
        return None, np.zeros((0, 2)), np.zeros((0, 3), dtype=np.int64)
    colors, inverse = np.unique(face_rgb, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    side = int(math.ceil(math.sqrt(len(colors))))
    if side > _MAX_ATLAS_SIDE:
        raise MeshError(
            f"mesh has {len(colors)} distinct face colours, more than a {_MAX_ATLAS_SIDE}^2 atlas holds; "
            "quantise the colours or use a UV texture"
        )
    atlas = np.zeros((side, side, 3), dtype=np.uint8)
    rows, cols = np.divmod(np.arange(len(colors)), side)
    atlas[rows, cols] = colors
    # Every corner of a face samples its colour's texel centre: a flat colour per face.
    texcoord = np.stack([(cols + 0.5) / side, (rows + 0.5) / side], axis=1)
    facetexcoord = np.repeat(inverse[:, None], 3, axis=1)
    return atlas, texcoord, facetexcoord


class MeshRenderer:
    """Render one mesh alone with an OpenCV pinhole camera (see the module docstring).

    Not thread-safe; create one per process (a renderer cannot be pickled). Use as a context
    manager or call ``close()`` to free the GL resources.

    Args:
        max_cached_meshes: compiled meshes kept (least recently used are dropped).
    """

    def __init__(self, max_cached_meshes: int = 16) -> None:
        if max_cached_meshes < 1:
            raise RenderError(f"max_cached_meshes={max_cached_meshes}; pass at least 1")
        self._max_cached = int(max_cached_meshes)
        self._cache: OrderedDict[str, _CompiledMesh] = OrderedDict()
        # id(mesh) -> (weakref to mesh, cheap signature, content hash): skips re-hashing textures.
        self._key_memo: dict[int, tuple[weakref.ref, tuple, str]] = {}
        self._gl_context = None
        self._scene_option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = 0

    # ------------------------------------------------------------------ public API
    def render(
        self,
        mesh: trimesh.Trimesh,
        K: np.ndarray,
        R_cam_obj: np.ndarray,
        t_cam_obj_mm: np.ndarray,
        width: int,
        height: int,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render ``mesh`` (model frame, mm) at ``R_cam_obj``/``t_cam_obj_mm`` seen through ``K``.

        Returns (rgb (H, W, 3) uint8 with 0 off the object, depth_m (H, W) float32 z-depth in
        metres with 0 off the object, mask (H, W) bool).
        """
        compiled = self._compiled(mesh)
        R, t_mm = _check_pose(R_cam_obj, t_cam_obj_mm)
        return self._draw(compiled, _check_K(K), R, t_mm, int(width), int(height), want_rgb=True)

    def render_depth_only(
        self,
        mesh: trimesh.Trimesh,
        K: np.ndarray,
        R_cam_obj: np.ndarray,
        t_cam_obj_mm: np.ndarray,
        width: int,
        height: int,
        roi: tuple[int, int, int, int] | None = None,
    ) -> np.ndarray:
        """Depth renders of one mesh at N poses (one depth pass each, no colour).

        Args:
            R_cam_obj: (3, 3) or (N, 3, 3). t_cam_obj_mm: (3,) or (N, 3), millimetres.
            width, height: the full image size ``K`` belongs to.
            roi: optional crop ``(x, y, w, h)`` in pixels of that image; only the crop is
                rendered (cheaper), and pixel (r, c) of the result is image pixel (y + r, x + c).

        Returns:
            (N, h, w) float32 z-depth in metres, 0 off the object ((N, H, W) without ``roi``).
        """
        compiled = self._compiled(mesh)
        K = _check_K(K)
        R_all = np.asarray(R_cam_obj, dtype=np.float64)
        t_all = np.asarray(t_cam_obj_mm, dtype=np.float64)
        if R_all.shape == (3, 3):
            R_all = R_all[None]
        if t_all.shape == (3,):
            t_all = t_all[None]
        if R_all.ndim != 3 or R_all.shape[1:] != (3, 3) or t_all.shape != (len(R_all), 3):
            raise RenderError(
                f"poses must be R (N, 3, 3) with t (N, 3); got R {R_all.shape}, t {t_all.shape}"
            )
        x0, y0, w, h = _check_roi(roi, int(width), int(height))
        K_roi = K.copy()
        K_roi[0, 2] -= x0
        K_roi[1, 2] -= y0
        out = np.zeros((len(R_all), h, w), dtype=np.float32)
        for i in range(len(R_all)):
            R, t_mm = _check_pose(R_all[i], t_all[i])
            out[i] = self._draw(compiled, K_roi, R, t_mm, w, h, want_rgb=False)[1]
        return out

    def close(self) -> None:
        """Free every GL resource; the renderer can be used again afterwards (contexts are rebuilt)."""
        if self._gl_context is None:
            self._cache.clear()
            return
        self._gl_context.make_current()
        for compiled in self._cache.values():
            if compiled.context is not None:
                compiled.context.free()
                compiled.context = None
        self._cache.clear()
        self._key_memo.clear()
        self._gl_context.free()
        self._gl_context = None

    def __enter__(self) -> MeshRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown may have torn down GL already
            pass

    # ------------------------------------------------------------------ internals
    def _mesh_key(self, mesh: trimesh.Trimesh) -> str:
        visual = mesh.visual
        material = getattr(visual, "material", None)
        signature = (
            hash(mesh),
            id(visual),
            id(getattr(material, "image", None)),
            getattr(visual, "kind", None),
        )
        memo = self._key_memo.get(id(mesh))
        if memo is not None and memo[0]() is mesh and memo[1] == signature:
            return memo[2]
        key = mesh_content_hash(mesh)
        self._key_memo[id(mesh)] = (weakref.ref(mesh), signature, key)
        if len(self._key_memo) > 4 * self._max_cached:  # drop entries of meshes gone or forgotten
            self._key_memo = {k: v for k, v in self._key_memo.items() if v[0]() is not None}
        return key

    def _compiled(self, mesh: trimesh.Trimesh) -> _CompiledMesh:
        if not isinstance(mesh, trimesh.Trimesh):
            raise MeshError(
                f"expected a trimesh.Trimesh, got {type(mesh).__name__}; load it with trimesh.load(..., force='mesh')"
            )
        if len(mesh.faces) == 0 or len(mesh.vertices) < 3:
            raise MeshError("mesh is empty (no faces); pass a triangle mesh in millimetres")
        key = self._mesh_key(mesh)
        compiled = self._cache.get(key)
        if compiled is not None:
            self._cache.move_to_end(key)
            return compiled
        spec = _build_spec(mesh)
        try:
            model = spec.compile()
        except ValueError as exc:
            raise MeshError(f"MuJoCo could not compile the mesh ({exc}); check for degenerate faces") from exc
        radius_m = float(np.linalg.norm(np.asarray(mesh.vertices), axis=1).max()) / MM_PER_M
        compiled = _CompiledMesh(model=model, data=mujoco.MjData(model), radius_m=radius_m)
        self._cache[key] = compiled
        while len(self._cache) > self._max_cached:
            _, old = self._cache.popitem(last=False)
            if old.context is not None and self._gl_context is not None:
                self._gl_context.make_current()
                old.context.free()
        return compiled

    def _ensure_context(self, compiled: _CompiledMesh, width: int, height: int) -> mujoco.MjrContext:
        first = self._gl_context is None
        try:
            if first:
                from mujoco.rendering.classic.gl_context import GLContext

                self._gl_context = GLContext(64, 64)  # rendering goes to each model's offscreen FBO
            assert self._gl_context is not None
            self._gl_context.make_current()
        except Exception as exc:  # e.g. an inherited MUJOCO_GL=glfw without a display
            self._gl_context = None
            raise gl_context_error(exc) from exc
        bw, bh = compiled.buffer_wh
        if compiled.context is None or width > bw or height > bh:
            if compiled.context is not None:
                compiled.context.free()
            bw, bh = max(width, bw, 64), max(height, bh, 64)
            compiled.model.vis.global_.offwidth = bw
            compiled.model.vis.global_.offheight = bh
            try:
                compiled.context = mujoco.MjrContext(compiled.model, mujoco.mjtFontScale.mjFONTSCALE_100)
            except mujoco.FatalError as exc:
                raise gl_context_error(exc) from exc
            compiled.context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
            compiled.buffer_wh = (bw, bh)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, compiled.context)
        return compiled.context

    def _draw(
        self,
        compiled: _CompiledMesh,
        K: np.ndarray,
        R: np.ndarray,
        t_mm: np.ndarray,
        width: int,
        height: int,
        want_rgb: bool,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if width < 1 or height < 1:
            raise RenderError(f"image size {width}x{height} is empty; pass width, height >= 1")
        t_m = t_mm / MM_PER_M
        z_far_obj = t_m[2] + compiled.radius_m
        if z_far_obj <= 1e-6:  # entirely behind the camera
            return (
                np.zeros((height, width, 3), np.uint8),
                np.zeros((height, width), np.float32),
                np.zeros((height, width), bool),
            )
        # Tight clip planes keep depth precision; near stays in front of the camera.
        near = max(0.5 * (t_m[2] - compiled.radius_m), 1e-4)
        far = 2.0 * z_far_obj + 0.01

        model, data = compiled.model, compiled.data
        data.mocap_pos[0] = t_m
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R).ravel())
        data.mocap_quat[0] = quat
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)  # camera frame (fixed, but kept in data)

        context = self._ensure_context(compiled, width, height)
        if compiled.scene is None:
            compiled.scene = mujoco.MjvScene(model, maxgeom=16)
        scene = compiled.scene
        mujoco.mjv_updateScene(
            model, data, self._scene_option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, scene
        )
        _set_frustum(scene, K, width, height, near, far)
        scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
        scene.flags[mujoco.mjtRndFlag.mjRND_FOG] = False
        scene.flags[mujoco.mjtRndFlag.mjRND_HAZE] = False
        # A depth-only pass skips lighting and texturing (flat id colours).
        scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = not want_rgb
        scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = not want_rgb

        rect = mujoco.MjrRect(0, 0, width, height)
        mujoco.mjr_render(rect, scene, context)
        raw = np.empty((height, width), dtype=np.float32)
        rgb = np.empty((height, width, 3), dtype=np.uint8) if want_rgb else None
        mujoco.mjr_readPixels(rgb, raw, rect, context)
        raw = np.flipud(raw)  # OpenGL rows start at the bottom
        mask = raw > 0.0  # ZEROFAR reversed-Z: cleared (background) pixels read exactly 0
        depth = np.zeros((height, width), dtype=np.float32)
        depth[mask] = _linearize_depth(raw[mask], near, far)
        if rgb is not None:
            rgb = np.flipud(rgb).copy()
            rgb[~mask] = 0
        else:
            rgb = np.zeros((0, 0, 3), np.uint8)
        return rgb, depth, mask


def _set_frustum(
    scene: mujoco.MjvScene, K: np.ndarray, width: int, height: int, near: float, far: float
) -> None:
    """Overwrite the GL camera frustum so MuJoCo projects exactly as the OpenCV ``K`` does.

    At the near plane (GL camera: x right, y up) the image spans x in [-cx, W - cx] * near / fx and
    y in [-(H - cy), cy] * near / fy. MuJoCo takes the horizontal span as ``frustum_center`` +-
    ``frustum_width`` (a half-width, whatever mjvisualize.h's comment says; checked by the tests).
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for cam in scene.camera:
        cam.frustum_near = near
        cam.frustum_far = far
        cam.frustum_top = near * cy / fy
        cam.frustum_bottom = -near * (height - cy) / fy
        cam.frustum_center = near * (0.5 * width - cx) / fx
        cam.frustum_width = 0.5 * near * width / fx
        cam.orthographic = 0


def _linearize_depth(raw: np.ndarray, near: float, far: float) -> np.ndarray:
    """Metric z from MuJoCo's reversed-Z depth buffer (same arithmetic as ``mujoco.Renderer``)."""
    zfar, znear = np.float32(far), np.float32(near)
    c_coef = -(zfar + znear) / (zfar - znear)
    d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
    c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)
    d_coef = np.float32(-0.5) * d_coef
    return (d_coef / (raw.astype(np.float64) + c_coef)).astype(np.float32)


def _check_K(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise RenderError(f"K must be a finite (3, 3) intrinsics matrix, got shape {K.shape}")
    fx, fy = K[0, 0], K[1, 1]
    if fx <= 0 or fy <= 0:
        raise RenderError(f"K has non-positive focal lengths fx={fx}, fy={fy}; pass pixels, OpenCV layout")
    if abs(K[0, 1]) > 1e-9 or abs(K[1, 0]) > 1e-9 or abs(K[2, 2] - 1.0) > 1e-9:
        raise RenderError(
            f"K must have zero skew and last row (0, 0, 1), got {K.tolist()}; MuJoCo cannot render skew"
        )
    return K


def _check_pose(R: np.ndarray, t_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=np.float64)
    t_mm = np.asarray(t_mm, dtype=np.float64).reshape(-1)
    if R.shape != (3, 3) or t_mm.shape != (3,):
        raise RenderError(f"pose must be R (3, 3) and t (3,) in mm; got {R.shape} and {t_mm.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t_mm))):
        raise RenderError("pose contains NaN or inf; pass a finite rotation and translation (mm)")
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise RenderError(
            "R_cam_obj is not a rotation (R R^T != I or det < 0); orthonormalise it (e.g. via SVD)"
        )
    return R, t_mm


def _check_roi(roi: tuple[int, int, int, int] | None, width: int, height: int) -> tuple[int, int, int, int]:
    if roi is None:
        return 0, 0, width, height
    x0, y0, w, h = (int(v) for v in roi)
    if w < 1 or h < 1:
        raise RenderError(f"roi {roi} is empty; pass (x, y, w, h) with w, h >= 1")
    return x0, y0, w, h
