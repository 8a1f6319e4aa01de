"""Object templates: 42 icosphere views in opposing pairs, rendered through a ``TemplateRenderer``,
and the model point cloud (model frame, mm) with normals, colours and view ids.

``prepare_object_model`` caches its result on disk as a compressed ``.npz`` (never a pickle),
keyed by the mesh's content hash and the template settings, in
``$WALDO_BENCH_CACHE/templates`` (default ``~/.cache/waldo-bench/templates``). A cache folder that
cannot take files is refused before any rendering; an entry that cannot be read (truncated,
corrupt) is rebuilt, with a warning naming it.

Views are ordered in opposing pairs: views ``2i`` and ``2i + 1`` look at the object from
opposite directions (``opposing_pairs``), which the view augmentation uses.
(The paper says "42 templates (24 pairs)"; 42 icosphere views make 21 pairs.)
"""

from __future__ import annotations

import hashlib
import logging
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from atomic_files import cache_folder_problem, default_cache_root, save_npz_atomic
from waldo.errors import ModelError
from waldo.geometry import backproject_pixels, depth_normals
from waldo.sampling import farthest_point_sampling
from waldo.types import ObjectModel, TemplateRenderer, TemplateView

__all__ = [
    "TemplateSettings",
    "icosphere_view_directions",
    "view_poses",
    "opposing_pairs",
    "mesh_content_hash",
    "mesh_diameter_mm",
    "render_templates",
    "model_points_from_templates",
    "prepare_object_model",
    "default_cache_dir",
    "save_object_model",
    "load_object_model",
]

logger = logging.getLogger(__name__)

#: Bump when the cached content changes meaning, so stale caches are not reused.
CACHE_VERSION = "templates-v1"


@dataclass(frozen=True)
class TemplateSettings:
    """How templates are rendered and the model cloud is built.

    image_px: square template size. distance_radii: camera distance in object radii.
    fill: fraction of the half-image the object radius spans. points_per_view: pixels drawn
    per view before farthest-point sampling down to ``n_points``.
    """

    n_views: int = 42
    image_px: int = 128
    distance_radii: float = 3.0
    fill: float = 0.85
    points_per_view: int = 400
    n_points: int = 4096
    seed: int = 0


def icosphere_view_directions() -> np.ndarray:
    """(42, 3) float64 unit directions (object centre -> camera), ordered in opposing pairs."""
    verts = np.asarray(trimesh.creation.icosphere(subdivisions=1).vertices, dtype=np.float64)
    verts /= np.linalg.norm(verts, axis=1, keepdims=True)
    used = np.zeros(len(verts), dtype=bool)
    ordered = []
    for i in range(len(verts)):
        if used[i]:
            continue
        j = int(np.argmin(np.linalg.norm(verts + verts[i], axis=1)))
        used[i] = used[j] = True
        ordered.extend([verts[i], verts[j]])
    return np.asarray(ordered)


def opposing_pairs(n_views: int = 42) -> np.ndarray:
    """(n_views // 2, 2) int64: indices of each opposing view pair."""
    return np.arange(n_views, dtype=np.int64).reshape(-1, 2)


def view_poses(directions: np.ndarray, distance_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera poses looking at the object origin: R_cam_obj (V, 3, 3), t_cam_obj_mm (V, 3)."""
    Rs, ts = [], []
    for d in directions:
        z = -d  # optical axis from camera towards the origin
        up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.95 else np.array([0.0, 1.0, 0.0])
        x = np.cross(up, z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R_obj_cam = np.stack([x, y, z], axis=1)
        R_cam_obj = R_obj_cam.T
        centre_obj = d * distance_mm
        Rs.append(R_cam_obj)
        ts.append(-R_cam_obj @ centre_obj)
    return np.asarray(Rs), np.asarray(ts)


def mesh_content_hash(mesh: trimesh.Trimesh) -> str:
    """sha256 (hex, 16 chars) of the geometry and its colours/texture: the cache key."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    visual = mesh.visual
    kind = getattr(visual, "kind", None)
    h.update(str(kind).encode())
    if kind == "vertex":
        h.update(np.ascontiguousarray(visual.vertex_colors).tobytes())
    elif kind == "face":
        h.update(np.ascontiguousarray(visual.face_colors).tobytes())
    elif kind == "texture":
        uv = getattr(visual, "uv", None)
        if uv is not None:
            h.update(np.ascontiguousarray(uv, dtype=np.float64).tobytes())
        image = getattr(getattr(visual, "material", None), "image", None)
        if image is not None:
            h.update(np.asarray(image).tobytes())
    return h.hexdigest()[:16]


def mesh_diameter_mm(mesh: trimesh.Trimesh) -> float:
    """Largest distance between two vertices (over the convex hull), in the mesh's units (mm)."""
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    try:
        verts = np.asarray(mesh.convex_hull.vertices)
    except Exception:  # degenerate (flat) meshes have no hull; fall back to all vertices
        pass
    if len(verts) > 3000:
        verts = verts[np.random.default_rng(0).choice(len(verts), 3000, replace=False)]
    d2 = ((verts[:, None] - verts[None]) ** 2).sum(-1)
    return float(np.sqrt(d2.max()))


def _progress_default(progress: bool | None) -> bool:
    """``progress``, or when None: on unless ``WALDO_BENCH_NO_PROGRESS`` is set (``--no-progress``
    sets it, and spawned workers inherit it)."""
    if progress is not None:
        return bool(progress)
    return os.environ.get("WALDO_BENCH_NO_PROGRESS", "") in ("", "0")


def render_templates(
    mesh: trimesh.Trimesh,
    renderer: TemplateRenderer,
    diameter_mm: float,
    settings: TemplateSettings,
    progress: bool | None = None,
) -> tuple[TemplateView, ...]:
    """Render the 42 views (RGB, depth, mask) of ``mesh`` (model frame, mm); ``progress`` shows a bar."""
    radius = 0.5 * diameter_mm
    distance = settings.distance_radii * radius
    size = settings.image_px
    f = settings.fill * (size / 2) * distance / radius
    K = np.array([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]])
    directions = icosphere_view_directions()[: settings.n_views]
    Rs, ts = view_poses(directions, distance)
    views = []
    views_iter = tqdm(
        list(zip(Rs, ts, strict=True)), desc="rendering templates", leave=False, unit="view",
        disable=not _progress_default(progress),
    )
    for R, t in views_iter:
        rgb, depth_m, mask = renderer.render(mesh, K, R, t, size, size)
        views.append(
            TemplateView(
                rgb=np.asarray(rgb, dtype=np.uint8),
                depth_m=np.asarray(depth_m, dtype=np.float32),
                mask=np.asarray(mask, dtype=bool),
                K=K.copy(),
                R_cam_obj=R,
                t_cam_obj_mm=t,
            )
        )
    return tuple(views)


def model_points_from_templates(
    templates: tuple[TemplateView, ...], n_points: int, points_per_view: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Model-frame cloud from the templates' visible surfaces.

    Returns points_mm (N, 3) float32, normals (N, 3) float32 (outward: towards the viewing
    camera), point_rgb (N, 3) uint8, point_view (N,) int16, with N = n_points (farthest-point
    sampled from ``points_per_view`` random pixels of each view).
    """
    pts, nrm, col, vid = [], [], [], []
    for v, view in enumerate(templates):
        valid = view.mask & np.isfinite(view.depth_m) & (view.depth_m > 0)
        rows, cols = np.nonzero(valid)
        if len(rows) == 0:
            continue
        if len(rows) > points_per_view:
            pick = rng.choice(len(rows), size=points_per_view, replace=False)
            rows, cols = rows[pick], cols[pick]
        p_cam = backproject_pixels(view.depth_m, view.K, rows, cols)
        n_cam = depth_normals(view.depth_m, view.K, valid)[rows, cols].astype(np.float64)
        R, t = view.R_cam_obj, view.t_cam_obj_mm
        pts.append((p_cam - t) @ R)  # R^T (p - t), row-vector form
        nrm.append(n_cam @ R)
        col.append(view.rgb[rows, cols])
        vid.append(np.full(len(rows), v, dtype=np.int16))
    if not pts:
        raise ModelError("no template shows the object: the renderer returned empty masks; check the mesh units (mm) and renderer")
    points = np.concatenate(pts)
    idx = farthest_point_sampling(points, n_points, rng)
    return (
        points[idx].astype(np.float32),
        np.concatenate(nrm)[idx].astype(np.float32),
        np.concatenate(col)[idx].astype(np.uint8),
        np.concatenate(vid)[idx],
    )


def default_cache_dir() -> Path:
    """``$WALDO_BENCH_CACHE/templates`` or ``~/.cache/waldo-bench/templates``."""
    return default_cache_root() / "templates"


def _settings_key(settings: TemplateSettings) -> str:
    raw = f"{CACHE_VERSION}|{settings}".encode()
    return hashlib.sha256(raw).hexdigest()[:8]


def save_object_model(model: ObjectModel, path: Path) -> None:
    """Write ``model`` to a compressed ``.npz`` (plain arrays only; loaded with allow_pickle=False)."""
    t = model.templates
    arrays = {
        "obj_id": np.int64(model.obj_id),
        "vertices_mm": model.vertices_mm,
        "faces": model.faces,
        "diameter_mm": np.float64(model.diameter_mm),
        "points_mm": model.points_mm,
        "normals": model.normals,
        "point_rgb": model.point_rgb,
        "point_view": model.point_view,
        "mesh_hash": np.str_(model.mesh_hash),
        "name": np.str_(model.name),
        "n_templates": np.int64(len(t)),
    }
    if t:
        arrays.update(
            t_rgb=np.stack([v.rgb for v in t]),
            t_depth_m=np.stack([v.depth_m for v in t]),
            t_mask=np.stack([v.mask for v in t]),
            t_K=np.stack([v.K for v in t]),
            t_R=np.stack([v.R_cam_obj for v in t]),
            t_t_mm=np.stack([v.t_cam_obj_mm for v in t]),
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    # a temporary name of this process's own, renamed into place: concurrent writers of one entry
    # (two sweep workers preparing the same object) never share a file, readers never see half of one
    save_npz_atomic(path, compressed=True, **arrays)


def load_object_model(path: Path) -> ObjectModel:
    """Read a model written by ``save_object_model``; a corrupt file raises ``ModelError``."""
    try:
        with np.load(path, allow_pickle=False) as z:
            n = int(z["n_templates"])
            # Read each stacked array once: every z[key] access decompresses the whole array, and
            # views of per-view copies kept 42 full copies alive (~230 MB per object instead of 5.5).
            t = {k: z[k] for k in ("t_rgb", "t_depth_m", "t_mask", "t_K", "t_R", "t_t_mm")} if n else {}
            templates = tuple(
                TemplateView(
                    rgb=t["t_rgb"][i], depth_m=t["t_depth_m"][i], mask=t["t_mask"][i],
                    K=t["t_K"][i], R_cam_obj=t["t_R"][i], t_cam_obj_mm=t["t_t_mm"][i],
                )
                for i in range(n)
            )
            return ObjectModel(
                obj_id=int(z["obj_id"]), vertices_mm=z["vertices_mm"], faces=z["faces"],
                diameter_mm=float(z["diameter_mm"]), points_mm=z["points_mm"], normals=z["normals"],
                point_rgb=z["point_rgb"], point_view=z["point_view"], templates=templates,
                mesh_hash=str(z["mesh_hash"]), name=str(z["name"]),
            )
    except (zipfile.BadZipFile, EOFError, OSError, KeyError, ValueError) as exc:  # truncated: BadZipFile / EOFError
        raise ModelError(f"cached object model {path} is unreadable ({type(exc).__name__}: {exc}); delete it to rebuild") from exc


def prepare_object_model(
    mesh_mm: trimesh.Trimesh,
    obj_id: int,
    renderer: TemplateRenderer,
    diameter_mm: float | None = None,
    name: str = "",
    settings: TemplateSettings | None = None,
    cache_dir: Path | str | None = None,
    use_cache: bool = True,
    progress: bool | None = None,
) -> ObjectModel:
    """Templates + model cloud for ``mesh_mm`` (BOP model frame, mm), from the disk cache if present.

    ``diameter_mm`` defaults to the mesh's vertex diameter. The cache file is
    ``<cache_dir>/<mesh hash>_<settings hash>.npz``; pass ``use_cache=False`` to bypass it.
    ``progress``: the rendering bar (None: on unless ``WALDO_BENCH_NO_PROGRESS`` is set).
    """
    settings = settings or TemplateSettings()
    if len(mesh_mm.vertices) == 0 or len(mesh_mm.faces) == 0:
        raise ModelError(f"object {obj_id}: the mesh is empty; pass a mesh with vertices and faces")
    mesh_hash = mesh_content_hash(mesh_mm)
    diameter = float(diameter_mm) if diameter_mm is not None else mesh_diameter_mm(mesh_mm)
    if not np.isfinite(diameter) or diameter <= 0:
        raise ModelError(f"object {obj_id}: diameter {diameter} mm is not positive")
    if diameter < 5.0:
        logger.warning("object %s has diameter %.3f: is the mesh in metres? waldo expects mm", obj_id, diameter)
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = folder / f"{mesh_hash}_{_settings_key(settings)}_{int(round(diameter * 1000))}.npz"
    if use_cache:
        # before the rendering, which a cache that cannot take the result would waste
        problem = cache_folder_problem(folder, None if cache_dir is None else "cache_dir")
        if problem is not None:
            raise ModelError(f"object {obj_id}: its templates cannot be cached: {problem}")
    if use_cache and path.is_file():
        try:
            cached = load_object_model(path)
        except ModelError as exc:  # a truncated or corrupt entry: rebuilt and rewritten below
            cause = exc.__cause__ or exc
            logger.warning("template cache entry %s is unreadable (%s: %s); rebuilding it", path, type(cause).__name__, cause)
        else:
            if cached.obj_id == obj_id:
                return cached
            return ObjectModel(**{**cached.__dict__, "obj_id": obj_id, "name": name or cached.name})
    templates = render_templates(mesh_mm, renderer, diameter, settings, progress=progress)
    rng = np.random.default_rng(settings.seed)
    points, normals, rgb, view = model_points_from_templates(templates, settings.n_points, settings.points_per_view, rng)
    model = ObjectModel(
        obj_id=obj_id,
        vertices_mm=np.asarray(mesh_mm.vertices, dtype=np.float64),
        faces=np.asarray(mesh_mm.faces, dtype=np.int64),
        diameter_mm=diameter,
        points_mm=points,
        normals=normals,
        point_rgb=rgb,
        point_view=view,
        templates=templates,
        mesh_hash=mesh_hash,
        name=name,
    )
    if use_cache:
        save_object_model(model, path)
    return model
