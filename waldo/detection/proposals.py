"""Class-agnostic instance proposals from one RGB-D image: what stands on the support plane, cut
at depth discontinuities and colour edges.

1. ``fit_support_plane``: RANSAC (seeded) on a grid subsample of the back-projected depth. The
   table is not always the largest plane in view (a floor or wall can be), so the two largest
   near-parallel planes are compared and the one nearer the camera is kept: objects stand on
   the table, and what lies beyond its edge is below it.
2. Foreground: valid pixels more than ``min_height_mm`` above the plane (and closer than
   ``max_depth_m``). Everything on or below the plane is background.
3. ``oversegment``: foreground cut at depth jumps (neighbouring pixels whose depth differs by more
   than ``max(depth_jump_mm, depth_jump_rel * z)``; the farther pixel of the pair is the cut, so
   the nearer surface keeps its outline) gives *components*; each component is cut again at colour
   edges (Canny on the smoothed Lab image) into *segments*; segments under ``min_segment_px`` and
   the cut pixels go to the nearest segment of their component; adjacent segments of similar mean
   colour are merged.
4. ``proposal_masks``: every component, every segment and every pair of adjacent segments of a
   component; the identification (``waldo.detection.identify``) decides which is an object.

Units: depth in metres in, heights and jumps in mm.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import ndimage

from waldo.errors import ObservationError

__all__ = [
    "ProposalSettings",
    "SupportPlane",
    "Segmentation",
    "Proposal",
    "fit_support_plane",
    "foreground_mask",
    "oversegment",
    "proposal_masks",
]


@dataclass(frozen=True)
class ProposalSettings:
    """Thresholds of the proposal stage (lengths in mm unless named otherwise)."""

    plane_inlier_mm: float = 6.0
    ransac_iterations: int = 200
    plane_sample_step_px: int = 4
    min_height_mm: float = 6.0
    max_height_mm: float = 600.0
    max_depth_m: float = 4.0
    depth_jump_mm: float = 8.0
    depth_jump_rel: float = 0.012
    canny_low: float = 40.0
    canny_high: float = 100.0
    colour_merge_delta: float = 12.0  # Lab distance of mean colours under which adjacent segments merge
    min_segment_px: int = 80
    min_component_px: int = 60
    max_pairs_per_component: int = 40
    seed: int = 0


@dataclass(frozen=True)
class SupportPlane:
    """n . p + d = 0 with unit normal ``normal`` pointing towards the camera, ``offset_mm`` = d > 0
    (the camera at the origin is above the plane); ``inlier_fraction`` of the sampled valid pixels."""

    normal: np.ndarray
    offset_mm: float
    inlier_fraction: float

    def height_mm(self, points_mm: np.ndarray) -> np.ndarray:
        """Signed height above the plane of (..., 3) camera-frame points in mm."""
        return points_mm @ self.normal + self.offset_mm


@dataclass(frozen=True)
class Segmentation:
    """labels: (H, W) int32 segment id, -1 = background; component_of: segment id -> component id;
    adjacency: unordered pairs of touching segments of one component (depth-continuous)."""

    labels: np.ndarray
    component_of: np.ndarray
    adjacency: frozenset[tuple[int, int]]
    foreground: np.ndarray
    plane: SupportPlane | None
    points_mm: np.ndarray  # (H, W, 3) camera-frame point map, NaN where depth is invalid
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def n_segments(self) -> int:
        return len(self.component_of)


@dataclass(frozen=True)
class Proposal:
    """One class-agnostic region: the union of ``segments`` (ids into ``Segmentation.labels``)."""

    segments: frozenset[int]
    mask: np.ndarray  # (H, W) bool
    kind: str  # "component" | "segment" | "pair" | "grown"


def point_map_mm(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 camera-frame points in mm (pixel centres at col + 0.5), NaN where depth <= 0."""
    depth = np.asarray(depth_m, dtype=np.float64)
    H, W = depth.shape
    K = np.asarray(K, dtype=np.float64)
    z = np.where(np.isfinite(depth) & (depth > 0), depth * 1000.0, np.nan)
    cols, rows = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    return np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], axis=-1).astype(np.float32)


def _ransac_plane(pts: np.ndarray, inlier_mm: float, iterations: int, rng: np.random.Generator) -> tuple[np.ndarray, float, np.ndarray]:
    best_count, best = -1, (np.array([0.0, 0.0, -1.0]), 0.0)
    n = len(pts)
    picks = rng.integers(0, n, size=(iterations, 3))
    a, b, c = pts[picks[:, 0]], pts[picks[:, 1]], pts[picks[:, 2]]
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-6
    normals, a = normals[ok] / norms[ok, None], a[ok]
    offsets = -np.einsum("ij,ij->i", normals, a)
    # score all hypotheses on a fixed subsample, refine the best on everything
    probe = pts[rng.choice(n, size=min(n, 4000), replace=False)]
    counts = (np.abs(probe @ normals.T + offsets[None]) < inlier_mm).sum(axis=0)
    if len(counts):
        i = int(np.argmax(counts))
        best_count, best = int(counts[i]), (normals[i], float(offsets[i]))
    normal, offset = best
    inliers = np.abs(pts @ normal + offset) < inlier_mm
    if inliers.sum() >= 3:  # least-squares refit on the inliers
        q = pts[inliers]
        centre = q.mean(axis=0)
        _, _, vt = np.linalg.svd(q - centre, full_matrices=False)
        normal = vt[2]
        offset = float(-normal @ centre)
        inliers = np.abs(pts @ normal + offset) < inlier_mm
    if offset < 0:  # orient towards the camera (origin on the positive side)
        normal, offset = -normal, -offset
    del best_count
    return normal, offset, inliers


def fit_support_plane(points_mm: np.ndarray, settings: ProposalSettings) -> SupportPlane | None:
    """The table plane of a (H, W, 3) point map (module docstring), or None without enough depth."""
    step = max(1, settings.plane_sample_step_px)
    sub = points_mm[::step, ::step].reshape(-1, 3)
    sub = sub[np.isfinite(sub).all(axis=1) & (sub[:, 2] < settings.max_depth_m * 1000.0)]
    if len(sub) < 50:
        return None
    rng = np.random.default_rng(settings.seed)
    n1, d1, in1 = _ransac_plane(sub, settings.plane_inlier_mm, settings.ransac_iterations, rng)
    best = (n1, d1, float(in1.mean()))
    rest = sub[~in1]
    if len(rest) >= 50:
        n2, d2, in2 = _ransac_plane(rest, settings.plane_inlier_mm, settings.ransac_iterations, rng)
        parallel = abs(float(n1 @ n2)) > np.cos(np.deg2rad(10.0))
        # a parallel plane nearer the camera holding a good share of the pixels is the table
        if parallel and in2.sum() >= 0.15 * in1.sum() and d2 < d1 - 3 * settings.plane_inlier_mm:
            best = (n2, d2, float(in2.sum() / len(sub)))
    return SupportPlane(normal=np.asarray(best[0], dtype=np.float64), offset_mm=float(best[1]), inlier_fraction=best[2])


def foreground_mask(points_mm: np.ndarray, plane: SupportPlane | None, settings: ProposalSettings) -> np.ndarray:
    """(H, W) bool: valid pixels above the support plane (all valid pixels nearer than
    ``max_depth_m`` when no plane was found)."""
    valid = np.isfinite(points_mm).all(axis=-1) & (points_mm[..., 2] < settings.max_depth_m * 1000.0)
    if plane is None:
        return valid
    with np.errstate(invalid="ignore"):
        h = plane.height_mm(np.nan_to_num(points_mm.astype(np.float64)))
    return valid & (h > settings.min_height_mm) & (h < settings.max_height_mm)


def _depth_cuts(z_mm: np.ndarray, settings: ProposalSettings) -> np.ndarray:
    """(H, W) bool: the farther pixel of every 4-neighbour pair with a depth jump."""
    z = np.where(np.isfinite(z_mm), z_mm, 1e9)
    cuts = np.zeros(z.shape, dtype=bool)
    for axis in (0, 1):
        a = z[:-1, :] if axis == 0 else z[:, :-1]
        b = z[1:, :] if axis == 0 else z[:, 1:]
        jump = np.abs(a - b) > np.maximum(settings.depth_jump_mm, settings.depth_jump_rel * np.minimum(a, b))
        far_a, far_b = jump & (a > b), jump & (b >= a)
        if axis == 0:
            cuts[:-1, :] |= far_a
            cuts[1:, :] |= far_b
        else:
            cuts[:, :-1] |= far_a
            cuts[:, 1:] |= far_b
    return cuts


def _fill_from_nearest(labels: np.ndarray, region: np.ndarray) -> np.ndarray:
    """Give every pixel of ``region`` without a label (-1) the label of its nearest labelled pixel
    of the same region."""
    unlabelled = region & (labels < 0)
    if not unlabelled.any() or not (labels >= 0).any():
        return labels
    _, (ri, ci) = ndimage.distance_transform_edt(labels < 0, return_indices=True)
    out = labels.copy()
    out[unlabelled] = labels[ri[unlabelled], ci[unlabelled]]
    return out


def _merge_similar(labels: np.ndarray, lab: np.ndarray, component_of: list[int], delta: float) -> np.ndarray:
    """Merge adjacent segments of one component whose mean Lab colours differ by less than delta
    (union-find, most similar pair first)."""
    n = int(labels.max()) + 1
    if n <= 1:
        return labels
    flat = labels.ravel()
    ok = flat >= 0
    counts = np.bincount(flat[ok], minlength=n).astype(np.float64)
    means = np.stack([np.bincount(flat[ok], weights=lab.reshape(-1, 3)[ok, c], minlength=n) for c in range(3)], axis=1).astype(np.float64)
    means /= np.maximum(counts, 1)[:, None]
    pairs = _adjacent_pairs(labels)
    cand = sorted(
        (float(np.linalg.norm(means[a] - means[b])), a, b) for a, b in pairs if component_of[a] == component_of[b]
    )
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for dist, a, b in cand:
        if dist >= delta:
            break
        ra, rb = find(a), find(b)
        if ra != rb:
            # compare the current merged means, not the originals
            if np.linalg.norm(means[ra] - means[rb]) < delta:
                total = counts[ra] + counts[rb]
                means[ra] = (means[ra] * counts[ra] + means[rb] * counts[rb]) / total
                counts[ra] = total
                parent[rb] = ra
    roots = np.array([find(i) for i in range(n)])
    _, remap = np.unique(roots, return_inverse=True)
    return np.where(labels >= 0, remap[np.maximum(labels, 0)], -1).astype(np.int32)


def _adjacent_pairs(labels: np.ndarray) -> set[tuple[int, int]]:
    pairs: set[tuple[int, int]] = set()
    for a, b in ((labels[:-1, :], labels[1:, :]), (labels[:, :-1], labels[:, 1:])):
        touch = (a != b) & (a >= 0) & (b >= 0)
        if touch.any():
            lo = np.minimum(a[touch], b[touch]).astype(np.int64)
            hi = np.maximum(a[touch], b[touch]).astype(np.int64)
            for key in np.unique(lo * 1_000_000 + hi):
                pairs.add((int(key // 1_000_000), int(key % 1_000_000)))
    return pairs


def oversegment(rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, settings: ProposalSettings | None = None) -> Segmentation:
    """Components and segments of the foreground of one RGB-D image (module docstring)."""
    import time

    settings = settings or ProposalSettings()
    rgb = np.asarray(rgb)
    depth_m = np.asarray(depth_m)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[:2] != depth_m.shape:
        raise ObservationError(
            f"rgb {rgb.shape} and depth {depth_m.shape} must be (H, W, 3) and (H, W) of one image; pass matching arrays"
        )
    t0 = time.perf_counter()
    points = point_map_mm(depth_m, K)
    plane = fit_support_plane(points, settings)
    fg = foreground_mask(points, plane, settings)
    t1 = time.perf_counter()

    cuts = _depth_cuts(points[..., 2], settings)
    n_comp, comp = cv2.connectedComponents((fg & ~cuts).astype(np.uint8), connectivity=4)
    comp = comp.astype(np.int32) - 1  # background 0 -> -1
    if n_comp > 1:
        small = np.bincount(comp[comp >= 0], minlength=n_comp - 1) < settings.min_component_px
        comp = np.where((comp >= 0) & ~small[np.maximum(comp, 0)], comp, -1)
    # cut pixels of the foreground join the nearest component (they are the far side of an edge)
    comp = np.where(fg, _fill_from_nearest(comp, fg & cuts), -1)
    t2 = time.perf_counter()

    lab = cv2.cvtColor(cv2.GaussianBlur(rgb, (5, 5), 0), cv2.COLOR_RGB2LAB)
    edges = np.zeros(fg.shape, dtype=bool)
    for c in range(3):
        edges |= cv2.Canny(lab[..., c], settings.canny_low, settings.canny_high, L2gradient=True) > 0
    labels = np.full(fg.shape, -1, dtype=np.int32)
    component_of: list[int] = []
    next_id = 0
    for cid in np.unique(comp[comp >= 0]):
        region = comp == cid
        n_seg, seg = cv2.connectedComponents((region & ~edges).astype(np.uint8), connectivity=4)
        seg_sizes = np.bincount(seg[region], minlength=n_seg)
        keep = [s for s in range(1, n_seg) if seg_sizes[s] >= settings.min_segment_px]
        local = np.full(fg.shape, -1, dtype=np.int32)
        if not keep:
            local[region] = 0
            keep = [0]
        else:
            for j, s in enumerate(keep):
                local[seg == s] = j
            local = _fill_from_nearest(local, region)
            local[~region] = -1
        labels[region] = local[region] + next_id
        component_of.extend([int(cid)] * len(keep))
        next_id += len(keep)
    labels = _merge_similar(labels, lab.astype(np.float64), component_of, settings.colour_merge_delta)
    n = int(labels.max()) + 1
    comp_of = np.full(n, -1, dtype=np.int64)
    ok = labels >= 0
    comp_of[labels[ok]] = comp[ok]
    adjacency = frozenset((a, b) for a, b in _adjacent_pairs(labels) if comp_of[a] == comp_of[b])
    t3 = time.perf_counter()
    return Segmentation(
        labels=labels, component_of=comp_of, adjacency=adjacency, foreground=fg, plane=plane, points_mm=points,
        timings_s={"plane": t1 - t0, "components": t2 - t1, "segments": t3 - t2},
    )


def proposal_masks(seg: Segmentation, settings: ProposalSettings | None = None) -> list[Proposal]:
    """Every component, every segment of a multi-segment component, and every adjacent pair of
    segments of a component with at least three segments (at most ``max_pairs_per_component`` per
    component, largest pairs first)."""
    settings = settings or ProposalSettings()
    labels = seg.labels
    out: list[Proposal] = []
    seg_px = np.bincount(labels[labels >= 0], minlength=seg.n_segments)
    by_comp: dict[int, list[int]] = {}
    for s, c in enumerate(seg.component_of):
        by_comp.setdefault(int(c), []).append(s)
    for c, members in by_comp.items():
        comp_mask = np.isin(labels, members)
        out.append(Proposal(frozenset(members), comp_mask, "component"))
        if len(members) == 1:
            continue
        for s in members:
            out.append(Proposal(frozenset([s]), labels == s, "segment"))
        if len(members) < 3:
            continue
        pairs = sorted(
            ((a, b) for a, b in seg.adjacency if seg.component_of[a] == c),
            key=lambda p: -(seg_px[p[0]] + seg_px[p[1]]),
        )[: settings.max_pairs_per_component]
        for a, b in pairs:
            out.append(Proposal(frozenset([a, b]), (labels == a) | (labels == b), "pair"))
    return out
