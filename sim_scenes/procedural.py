"""Procedurally generated shapes for shape diversity in training (never used for evaluation).

Each shape is a closed triangle mesh in the BOP model frame (mm, origin at the 3D bounding-box
centre), either one uniform colour or a procedural print (stripes, checker, Voronoi blobs,
packaging-like labels) as a real UV texture, since the simulator renders textures but not
vertex colours. Symmetries come in the BOP ``models_info`` form and respect the appearance: a
uniformly coloured cylinder keeps its continuous symmetry and its flip; a printed shape has none.

Kinds: box, cylinder, frustum, capsule, ellipsoid, vase (a random profile revolved about z),
torus, superquadric, convex hull of random points, and composites (two primitives fused),
each at tabletop size (largest extent ``size_mm`` drawn in [40, 200] mm by default).

``register_procedural`` writes the meshes (OBJ + PNG, or PLY) and adds them to an
``ObjectLibrary`` as ``split="train"`` objects, so scene generation uses them like any other.
"""

from __future__ import annotations

import logging
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.spatial.distance import pdist

from atomic_files import temp_path_for, write_bytes_atomic
from sim_scenes.errors import MeshError

__all__ = [
    "PROCEDURAL_KINDS",
    "ProceduralShape",
    "make_shape",
    "generate_shapes",
    "write_shapes",
    "register_procedural",
]

logger = logging.getLogger(__name__)

PROCEDURAL_KINDS: tuple[str, ...] = (
    "box",
    "cylinder",
    "frustum",
    "capsule",
    "ellipsoid",
    "vase",
    "torus",
    "superquadric",
    "hull",
    "composite",
)

_FLIP_X = np.diag([1.0, -1.0, -1.0, 1.0])
_FLIP_Y = np.diag([-1.0, 1.0, -1.0, 1.0])
_FLIP_Z = np.diag([-1.0, -1.0, 1.0, 1.0])
_Z_AXIS = (np.array([0.0, 0.0, 1.0]), np.zeros(3))


@dataclass(frozen=True)
class ProceduralShape:
    """One generated object: mesh in mm (BOP model frame, vertex colours) and its symmetries.

    symmetries_discrete: (S, 4, 4) float64, translation in mm, identity excluded.
    symmetries_continuous: BOP ``{axis, offset}`` pairs as (axis (3,), offset_mm (3,)).
    """

    name: str
    kind: str
    mesh_mm: trimesh.Trimesh
    symmetries_discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    symmetries_continuous: tuple[tuple[np.ndarray, np.ndarray], ...] = ()

    @property
    def diameter_mm(self) -> float:
        """Largest distance between two vertices (BOP's diameter)."""
        hull = np.asarray(self.mesh_mm.convex_hull.vertices)
        return float(pdist(hull).max()) if len(hull) > 1 else 0.0


# ----------------------------------------------------------------------------- geometry


def _distinct_dims(rng: np.random.Generator, size_mm: float, min_ratio: float = 0.3) -> np.ndarray:
    """Three extents whose pairwise ratios differ by >= 12 %, so a box has only its 3 flips."""
    for _ in range(100):
        dims = np.sort(rng.uniform(min_ratio, 1.0, size=3))[::-1] * size_mm
        if dims[1] < 0.88 * dims[0] and dims[2] < 0.88 * dims[1]:
            return rng.permutation(dims)
    return np.array([1.0, 0.75, 0.5]) * size_mm


def _superquadric(dims_mm: np.ndarray, e1: float, e2: float, n: int = 28) -> trimesh.Trimesh:
    """Closed superellipsoid with semi-axes dims/2 and shape exponents e1 (latitude), e2 (longitude)."""

    def spow(x: np.ndarray, e: float) -> np.ndarray:
        return np.sign(x) * np.abs(x) ** e

    eta = np.linspace(-math.pi / 2, math.pi / 2, n + 1)[1:-1]
    omega = np.linspace(-math.pi, math.pi, 2 * n, endpoint=False)
    E, W = np.meshgrid(eta, omega, indexing="ij")
    a = dims_mm / 2.0
    x = a[0] * spow(np.cos(E), e1) * spow(np.cos(W), e2)
    y = a[1] * spow(np.cos(E), e1) * spow(np.sin(W), e2)
    z = a[2] * spow(np.sin(E), e1)
    verts = np.concatenate([np.stack([x, y, z], -1).reshape(-1, 3), [[0, 0, -a[2]], [0, 0, a[2]]]])
    rows, cols = E.shape
    faces = []
    for i in range(rows - 1):
        for j in range(cols):
            p, q = i * cols + j, i * cols + (j + 1) % cols
            faces += [[p, q, q + cols], [p, q + cols, p + cols]]
    south, north = rows * cols, rows * cols + 1
    for j in range(cols):
        faces.append([south, (j + 1) % cols, j])
        top = (rows - 1) * cols
        faces.append([north, top + j, top + (j + 1) % cols])
    mesh = trimesh.Trimesh(verts, np.asarray(faces), process=True)
    mesh.fix_normals()
    return mesh


def _vase_profile(rng: np.random.Generator, height_mm: float, radius_mm: float) -> np.ndarray:
    """(n, 2) (r, z) profile from the bottom axis point to the top axis point, smooth random radii."""
    n = 12
    z = np.linspace(0.0, height_mm, n)
    knots = rng.uniform(0.35, 1.0, size=4) * radius_mm
    r = np.interp(z, np.linspace(0.0, height_mm, 4), knots)
    return np.concatenate([[[0.0, 0.0]], np.stack([r, z], 1), [[0.0, height_mm]]])


def _shape_mesh(
    kind: str, rng: np.random.Generator, size_mm: float
) -> tuple[trimesh.Trimesh, list[np.ndarray], tuple[tuple[np.ndarray, np.ndarray], ...]]:
    """Mesh (any frame) plus its geometric symmetries about the bbox centre, before colouring."""
    s = size_mm
    if kind == "box":
        return trimesh.creation.box(extents=_distinct_dims(rng, s)), [_FLIP_X, _FLIP_Y, _FLIP_Z], ()
    if kind == "cylinder":
        r = s * rng.uniform(0.15, 0.5)
        h = s if 2 * r < s else 2 * r * rng.uniform(0.3, 0.9)
        return trimesh.creation.cylinder(radius=r, height=h, sections=48), [_FLIP_X], (_Z_AXIS,)
    if kind == "frustum":
        h = s * rng.uniform(0.5, 1.0)
        r0, r1 = s * rng.uniform(0.2, 0.5), s * rng.uniform(0.05, 0.35)
        profile = np.array([[0.0, 0.0], [r0, 0.0], [r1, h], [0.0, h]])
        return trimesh.creation.revolve(profile, sections=48), [], (_Z_AXIS,)
    if kind == "capsule":
        r = s * rng.uniform(0.12, 0.3)
        return trimesh.creation.capsule(height=max(s - 2 * r, 0.2 * s), radius=r, count=[24, 24]), [_FLIP_X], (_Z_AXIS,)
    if kind == "ellipsoid":
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
        mesh.apply_scale(_distinct_dims(rng, s, min_ratio=0.35) / 2.0)
        return mesh, [_FLIP_X, _FLIP_Y, _FLIP_Z], ()
    if kind == "vase":
        profile = _vase_profile(rng, s * rng.uniform(0.6, 1.0), s * rng.uniform(0.15, 0.4))
        return trimesh.creation.revolve(profile, sections=48), [], (_Z_AXIS,)
    if kind == "torus":
        major = s * rng.uniform(0.28, 0.4)
        minor = major * rng.uniform(0.2, 0.45)
        return trimesh.creation.torus(major_radius=major, minor_radius=minor, major_sections=48, minor_sections=16), [_FLIP_X], (_Z_AXIS,)
    if kind == "superquadric":
        dims = _distinct_dims(rng, s, min_ratio=0.35)
        return _superquadric(dims, rng.uniform(0.2, 1.2), rng.uniform(0.2, 1.2)), [_FLIP_X, _FLIP_Y, _FLIP_Z], ()
    if kind == "hull":
        pts = rng.normal(size=(int(rng.integers(8, 25)), 3)) * (_distinct_dims(rng, s, 0.4) / 4.0)
        return trimesh.convex.convex_hull(pts), [], ()
    if kind == "composite":
        base = trimesh.creation.box(extents=_distinct_dims(rng, s * 0.8))
        r = s * rng.uniform(0.08, 0.18)
        part = trimesh.creation.cylinder(radius=r, height=s * rng.uniform(0.3, 0.6), sections=24)
        R = trimesh.transformations.random_rotation_matrix(rng.random(3))
        R[:3, 3] = (rng.uniform(-0.5, 0.5, 3) * base.extents)  # attached somewhere on/in the box
        part.apply_transform(R)
        return trimesh.util.concatenate([base, part]), [], ()
    raise MeshError(f"unknown procedural kind {kind!r}; choose one of {PROCEDURAL_KINDS}")


# ----------------------------------------------------------------------------- colours


def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) uint8 random saturated-ish colours (HSV sampling)."""
    h = rng.uniform(0.0, 1.0, n)
    s = rng.uniform(0.3, 1.0, n)
    v = rng.uniform(0.35, 1.0, n)
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = np.stack(
        [np.stack(c, -1) for c in ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))], 0
    )  # (6, n, 3)
    rgb = table[i, np.arange(n)]
    return (rgb * 255).round().astype(np.uint8)


_TILE_PX = 128


def _pattern_image(rng: np.random.Generator, pattern: str, size_px: int) -> np.ndarray:
    """(size_px, size_px, 3) uint8 procedural print: stripes, checker, blobs or labels."""
    colours = _palette(rng, 6)
    yy, xx = np.mgrid[:size_px, :size_px] / size_px
    if pattern == "stripes":
        a = rng.uniform(0.0, math.pi)
        period = rng.uniform(0.08, 0.35)
        idx = np.floor((xx * math.cos(a) + yy * math.sin(a)) / period).astype(int) % 3
        return colours[idx]
    if pattern == "checker":
        cell = rng.uniform(0.1, 0.3)
        idx = (np.floor(xx / cell).astype(int) + np.floor(yy / cell).astype(int)) % 2
        return colours[idx]
    if pattern == "blobs":  # Voronoi cells of random sites
        sites = rng.random((7, 2))
        d = (xx[..., None] - sites[:, 0]) ** 2 + (yy[..., None] - sites[:, 1]) ** 2
        return _palette(rng, 7)[np.argmin(d, axis=-1)]
    if pattern == "labels":  # a background with printed rectangles, like packaging
        img = np.repeat(np.repeat(colours[:1][None], size_px, 0), size_px, 1).copy()
        for k in range(int(rng.integers(3, 9))):
            x0, y0 = rng.integers(0, size_px - 8, size=2)
            w, h = rng.integers(6, size_px // 2, size=2)
            img[y0 : y0 + h, x0 : x0 + w] = colours[1 + k % 5]
        return img
    raise MeshError(f"unknown colour pattern {pattern!r}")


def _colour(mesh: trimesh.Trimesh, rng: np.random.Generator, pattern: str) -> trimesh.Trimesh:
    """Uniform vertex colour, or a UV texture by box mapping (one atlas tile per dominant axis).

    The simulator shows textures, not vertex colours, so patterns are real UV textures: each
    face gets its own vertices (seams are allowed) and UVs from its two non-dominant axes.
    """
    if pattern == "uniform":
        colour = _palette(rng, 1)[0]
        rgba = np.tile(np.append(colour, 255), (len(mesh.vertices), 1)).astype(np.uint8)
        mesh.visual = trimesh.visual.ColorVisuals(mesh=mesh, vertex_colors=rgba)
        return mesh
    from PIL import Image

    mesh = mesh.copy()
    mesh.unmerge_vertices()
    lo, size = mesh.bounds[0], float(mesh.extents.max())
    axis = np.argmax(np.abs(mesh.face_normals), axis=1)  # (F,) dominant axis per face
    uv = np.zeros((len(mesh.vertices), 2))
    tiles = [_pattern_image(rng, pattern, _TILE_PX) for _ in range(3)]
    for k in range(3):
        faces = mesh.faces[axis == k].ravel()
        a, b = [c for c in range(3) if c != k]
        coords = (mesh.vertices[faces][:, [a, b]] - lo[[a, b]]) / size  # in [0, 1]
        # keep half a texel inside the tile so linear filtering does not bleed into its neighbour
        margin = 0.5 / _TILE_PX
        coords = margin + coords * (1.0 - 2.0 * margin)
        uv[faces, 0] = (k + coords[:, 0]) / 3.0
        uv[faces, 1] = coords[:, 1]
    atlas = np.ascontiguousarray(np.concatenate(tiles, axis=1))  # (T, 3T, 3)
    material = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(atlas))
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    return mesh


# ----------------------------------------------------------------------------- public


def make_shape(kind: str, rng: np.random.Generator, size_mm: float = 100.0, name: str = "") -> ProceduralShape:
    """One shape of ``kind`` with largest extent about ``size_mm``, coloured and centred (BOP frame)."""
    if kind not in PROCEDURAL_KINDS:
        raise MeshError(f"unknown procedural kind {kind!r}; choose one of {PROCEDURAL_KINDS}")
    if not 5.0 <= size_mm <= 2000.0:
        raise MeshError(f"size_mm={size_mm} is not a plausible object size; pass 5..2000 mm")
    mesh, discrete, continuous = _shape_mesh(kind, rng, size_mm)
    # Model frame: origin at the bounding-box centre (BOP); every generator is symmetric about
    # its own origin except the frustum / vase / composite, which carry no discrete symmetry.
    centre = mesh.bounds.mean(axis=0)
    mesh.apply_translation(-centre)
    offset = -centre  # the continuous axis passes through the old origin
    if continuous:
        continuous = tuple((axis, np.array([offset[0], offset[1], 0.0])) for axis, _ in continuous)
    pattern = str(rng.choice(["uniform", "stripes", "checker", "blobs", "labels"], p=[0.3, 0.15, 0.15, 0.2, 0.2]))
    mesh = _colour(mesh, rng, pattern)
    if pattern != "uniform":  # a print breaks every symmetry of the shape
        discrete, continuous = [], ()
    sym_d = np.stack([np.asarray(T, dtype=np.float64) for T in discrete]) if discrete else np.zeros((0, 4, 4))
    return ProceduralShape(
        name=name or f"proc_{kind}",
        kind=kind,
        mesh_mm=mesh,
        symmetries_discrete=sym_d,
        symmetries_continuous=tuple(continuous),
    )


def generate_shapes(
    count: int,
    rng: np.random.Generator,
    size_range_mm: tuple[float, float] = (40.0, 200.0),
    kinds: tuple[str, ...] = PROCEDURAL_KINDS,
) -> list[ProceduralShape]:
    """``count`` shapes cycling through ``kinds`` (so every kind appears), sizes uniform in the range."""
    if count < 0:
        raise MeshError(f"count={count}; pass a non-negative number of shapes")
    lo, hi = size_range_mm
    if not 5.0 <= lo <= hi <= 2000.0:
        raise MeshError(f"size_range_mm={size_range_mm}; pass (lo, hi) with 5 <= lo <= hi <= 2000 mm")
    unknown = set(kinds) - set(PROCEDURAL_KINDS)
    if unknown or not kinds:
        raise MeshError(f"unknown procedural kinds {sorted(unknown)}; choose from {PROCEDURAL_KINDS}")
    shapes = []
    for i in range(count):
        kind = kinds[i % len(kinds)]
        shapes.append(make_shape(kind, rng, float(rng.uniform(lo, hi)), name=f"proc_{i:03d}_{kind}"))
    return shapes


def write_shapes(shapes: list[ProceduralShape], out_dir: str | Path) -> list[Path]:
    """Write each shape into ``out_dir``; returns the mesh paths (mm).

    Textured shapes become ``<name>/<name>.obj`` with their material and PNG beside it (one
    folder each: trimesh names every material file alike); uniform ones ``<name>.ply`` with
    vertex colours. Files are written under a temporary name and renamed, so a reader never
    sees half a shape.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for shape in shapes:
        if isinstance(shape.mesh_mm.visual, trimesh.visual.TextureVisuals):
            folder = out / shape.name
            path = folder / f"{shape.name}.obj"
            if not path.is_file():
                # a folder of this writer's own (several training runs may share the cache)
                tmp = temp_path_for(folder)
                tmp.mkdir()
                try:
                    shape.mesh_mm.export(tmp / path.name)
                    if folder.exists() and not path.is_file():
                        shutil.rmtree(folder, ignore_errors=True)  # a leftover without its mesh
                    try:
                        tmp.rename(folder)
                    except OSError:
                        if not path.is_file():  # not another writer's complete folder: a real error
                            raise
                finally:
                    shutil.rmtree(tmp, ignore_errors=True)
        else:
            path = out / f"{shape.name}.ply"
            write_bytes_atomic(path, shape.mesh_mm.export(file_type="ply"))
        paths.append(path)
    return paths


def register_procedural(library: Any, count: int, seed: int, out_dir: str | Path) -> list[tuple[Any, ProceduralShape]]:
    """Generate ``count`` shapes (seeded), write them to ``out_dir`` and add them to ``library``.

    Each becomes a ``split="train"`` object via ``library.add_mesh`` (unit mm; one convex hull
    for collisions, a convex decomposition for the torus). The library is told
    ``symmetries="none"`` because the exact symmetries are known here: use each returned
    shape's ``symmetries_*`` for training labels. Returns (asset, shape) pairs.
    """
    shapes = generate_shapes(count, np.random.default_rng(seed))
    paths = write_shapes(shapes, out_dir)
    pairs = []
    for shape, path in zip(shapes, paths, strict=True):
        asset = library.add_mesh(
            path,
            unit="mm",
            name=shape.name,
            split="train",
            collision="coacd" if shape.kind == "torus" else "hull",
            symmetries="none",
        )
        pairs.append((asset, shape))
    logger.info("registered %d procedural training shapes from %s", len(pairs), out_dir)
    return pairs
