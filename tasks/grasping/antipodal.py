"""``antipodal``: a model-free grasp planner on the observed point cloud (GPD-style, no training).

``AntipodalPlanner().plan(request)`` needs only the depth image, the intrinsics, the camera pose
and the table plane (``tasks.grasping.planners.GraspRequest``); a target mask, when given, confines the
grasps to that object. Steps (camera frame, mm; seeded by ``request.seed`` and ``params.seed``):

1. back-project the depth image (subsampled to ~80k pixels) and estimate each point's normal
   from the depth map (central differences of the organised cloud, pointing at the camera;
   pixels at a depth jump get none). Points within ``table_margin_mm`` of the table plane (or
   below it) are the table; the rest is the *scene cloud* (the obstacles), and the *region* is
   the scene cloud inside the target mask, or all of it without one.
2. seed points are drawn from the region. Each gives candidate grasp frames: approach axes
   around the surface (``-normal``, tilted towards straight down, and straight down) with the
   closing axis turned about each in ``n_rotations`` steps, and, where the normal is nearly
   horizontal (a side face), the closing axis along the normal with the approach straight down
   across it; the TCP goes ``depths_mm`` under the seed along the approach, less on a thin
   object, where the pads must stop above the table.
3. the region points between the pads (|y| < pad half width, |z| < pad half length) that lie
   contiguous with the seed along the closing axis (gaps under ``gap_mm``) are what the fingers
   close on: the frame is centred on them, their extent is the grasp width, which must fit the
   2F-85's stroke (``min_width_mm`` .. ``max_width_mm``, under ``MAX_OPENING_MM`` minus room to
   approach). Antipodality: at each end, the best alignment of an observed normal with the
   outward closing axis, scored 0 outside the friction cone (``atan(friction_coef)``) and 1
   along the axis, averaged over both ends (an end the camera does not see scores 0).
4. candidates whose approach is over ``max_approach_from_down_deg`` from straight down, or whose
   gripper boxes come within ``table_clearance_mm`` of the table are dropped; the rest are
   collision-checked, best first by a preliminary score in batches of ``max_collision_checks``
   (at most four, stopping once ``max_grasps`` are free), against the scene cloud
   with the gripper's boxes swept over the pre-grasp stand-off (``tasks.grasping.candidates``), at
   ``collision_margin_mm`` (required) and ``clearance_mm`` (a bonus).

Score in [0, 1] = 0.4 x antipodality + 0.3 x verticality of the approach + 0.2 x clearance
(clear at ``clearance_mm``) + 0.1 x how much of the pads' length the object fills.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tasks.errors import TasksError
from tasks.grasping.candidates import Grasp, GraspParams, _collision_free, clear_of_table
from tasks.grasping.planners import GraspRequest

__all__ = ["AntipodalParams", "AntipodalPlanner", "depth_normals"]

#: Half sizes of the 2F-85's pad (two ``pad_box`` geoms of the Menagerie model, each 22 x 18.75
#: mm, stacked along the approach axis): what the fingers close on lies within these of the TCP.
_PAD_HALF_WIDTH_MM = 11.0
_PAD_HALF_LENGTH_MM = 18.75
#: Pixels a plan works on: the depth image is subsampled to about this many.
_TARGET_PIXELS = 80_000


@dataclass(frozen=True)
class AntipodalParams:
    """Parameters of the model-free planner (lengths in mm, angles in degrees)."""

    n_seeds: int = 48
    n_rotations: int = 6
    approach_tilts_deg: tuple[float, ...] = (0.0, 90.0)
    depths_mm: tuple[float, ...] = (8.0, 18.0)
    friction_coef: float = 0.4
    min_width_mm: float = 4.0
    #: Widest grasp: the 85 mm opening minus room to approach (as ``GraspParams``).
    max_width_mm: float = 79.0
    opening_margin_mm: float = 16.0
    gap_mm: float = 8.0
    min_points: int = 6
    table_margin_mm: float = 5.0
    table_clearance_mm: float = 4.0
    max_approach_from_down_deg: float = 80.0
    collision_margin_mm: float = 2.0
    clearance_mm: float = 8.0
    max_cloud_points: int = 2000
    max_region_points: int = 1000
    max_collision_checks: int = 128
    max_grasps: int = 20
    seed: int = 0

    def __post_init__(self) -> None:
        from sim_scenes.gripper import MAX_OPENING_MM

        if not 0.0 <= self.min_width_mm < self.max_width_mm <= MAX_OPENING_MM:
            raise TasksError(
                f"AntipodalParams widths min={self.min_width_mm}, max={self.max_width_mm} mm; "
                f"expected 0 <= min < max <= {MAX_OPENING_MM:g} (the 2F-85's opening)"
            )
        if not 0.0 < self.friction_coef < 5.0:
            raise TasksError(f"AntipodalParams.friction_coef={self.friction_coef}; expected a value in (0, 5)")
        for name in ("n_seeds", "n_rotations", "max_grasps", "max_collision_checks", "max_cloud_points"):
            if getattr(self, name) < 1:
                raise TasksError(f"AntipodalParams.{name}={getattr(self, name)}; expected a positive integer")


def depth_normals(points_mm: np.ndarray, valid: np.ndarray, jump_mm: float = 12.0) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (H, W, 3) of an organised cloud (H, W, 3) pointing at the camera, and where they are defined.

    Central differences over one pixel each way; a pixel whose neighbours are missing or more
    than ``jump_mm`` away (a silhouette edge) gets none.
    """
    P = points_mm
    ok = valid.copy()
    ok[0, :] = ok[-1, :] = ok[:, 0] = ok[:, -1] = False
    du = np.zeros_like(P)
    dv = np.zeros_like(P)
    du[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dv[1:-1, :] = P[2:, :] - P[:-2, :]
    ok[:, 1:-1] &= valid[:, 2:] & valid[:, :-2]
    ok[1:-1, :] &= valid[2:, :] & valid[:-2, :]
    ok &= (np.linalg.norm(du, axis=2) < 2 * jump_mm) & (np.linalg.norm(dv, axis=2) < 2 * jump_mm)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=2, keepdims=True)
    ok &= norm[..., 0] > 1e-9
    n = n / np.maximum(norm, 1e-12)
    flip = np.einsum("hwk,hwk->hw", n, P) > 0.0
    n[flip] *= -1.0
    return n, ok


def _rotate_towards(a: np.ndarray, b: np.ndarray, angle_rad: float) -> np.ndarray:
    """Unit vectors (N, 3): each ``a`` turned towards ``b`` by ``angle_rad`` (at most onto ``b``)."""
    cos_ab = np.clip(a @ b, -1.0, 1.0)
    full = np.arccos(cos_ab)
    step = np.minimum(full, angle_rad)
    perp = b[None, :] - cos_ab[:, None] * a
    pn = np.linalg.norm(perp, axis=1, keepdims=True)
    perp = np.where(pn > 1e-9, perp / np.maximum(pn, 1e-12), 0.0)
    return np.cos(step)[:, None] * a + np.sin(step)[:, None] * perp


def _basis(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.where(np.abs(z[:, 2:3]) < 0.9, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    u = np.cross(helper, z)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(z, u)


@dataclass
class AntipodalPlanner:
    """Model-free antipodal grasps from the depth image (see the module docstring)."""

    params: AntipodalParams = field(default_factory=AntipodalParams)
    seed: int = 0
    name: str = "antipodal"
    last_reason: str = field(default="", init=False)

    def plan(self, request: GraspRequest) -> list[Grasp]:
        self.last_reason = ""
        p = self.params
        rng = np.random.default_rng([p.seed, self.seed, int(request.seed)])
        depth = np.asarray(request.depth_m, dtype=np.float64)
        H, W = depth.shape
        stride = max(1, int(round(math.sqrt(H * W / _TARGET_PIXELS))))
        d = depth[::stride, ::stride]
        K = np.asarray(request.K, dtype=np.float64)
        rows = np.arange(0, H, stride)[:, None] + 0.5
        cols = np.arange(0, W, stride)[None, :] + 0.5
        valid = np.isfinite(d) & (d > 0)
        z = np.where(valid, d, 0.0) * 1000.0
        P = np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], axis=2)
        normals, has_normal = depth_normals(P, valid)
        T = np.asarray(request.T_world_cam_mm, dtype=np.float64)
        up = T[2, :3]
        height = P @ up + T[2, 3] - float(request.table_z_mm)
        scene = valid & (height > p.table_margin_mm)
        region = scene.copy()
        if request.target_mask is not None:
            mask = np.asarray(request.target_mask, dtype=bool)[::stride, ::stride]
            region &= mask
        if not region.any():
            self.last_reason = ("the target mask holds no depth above the table" if request.target_mask is not None
                                else "no depth above the table: nothing to grasp")
            return []
        cloud = _subsample(P[scene], p.max_cloud_points, rng)
        reg_pts, reg_n, reg_has = P[region], normals[region], has_normal[region]
        keep = _subsample_index(len(reg_pts), p.max_region_points, rng)
        reg_pts, reg_n, reg_has = reg_pts[keep], reg_n[keep], reg_has[keep]
        seeds = np.nonzero(reg_has)[0]
        if len(seeds) == 0:
            self.last_reason = "the observed surface has no usable normals (too few depth pixels)"
            return []
        seeds = rng.choice(seeds, size=min(p.n_seeds, len(seeds)), replace=False)
        blocks = self._candidate_frames(reg_pts[seeds], reg_n[seeds], up, height[region][keep][seeds])
        frames, width, quality, fill = self._fit_closing_region(
            blocks.reshape(-1, 4, 4), reg_pts[seeds], reg_pts, reg_n, reg_has, blocks.shape[1]
        )
        if len(frames) == 0:
            self.last_reason = "no seed has a graspable width (the object is wider than the 2F-85's stroke or too thin)"
            return []
        opening = np.minimum(np.ceil((width + p.opening_margin_mm) / 4.0) * 4.0, 85.0)
        approach_down = -(frames[:, :3, 2] @ up)
        frames_world = T[None] @ frames
        ok = approach_down >= math.cos(math.radians(p.max_approach_from_down_deg))
        ok &= clear_of_table(frames_world, opening, float(request.table_z_mm), p.table_clearance_mm, ok)
        idx = np.nonzero(ok)[0]
        if len(idx) == 0:
            self.last_reason = "every candidate approaches from below or hits the table"
            return []
        pre = 0.5 * quality[idx] + 0.375 * approach_down[idx] + 0.125 * fill[idx]
        idx = idx[np.argsort(-pre, kind="stable")]
        base = GraspParams(collision_margin_mm=p.collision_margin_mm)
        # collision checks in preliminary order, a batch at a time, until enough are free
        free_idx = []
        for start in range(0, min(len(idx), 4 * p.max_collision_checks), p.max_collision_checks):
            batch = idx[start : start + p.max_collision_checks]
            free_idx.append(batch[_collision_free(frames[batch], opening[batch], np.zeros(1), cloud, base)[:, 0]])
            if sum(len(f) for f in free_idx) >= p.max_grasps:
                break
        idx = np.concatenate(free_idx)
        if len(idx) == 0:
            self.last_reason = "every candidate's gripper would hit the observed scene"
            return []
        idx = idx[: 3 * p.max_grasps]  # still in preliminary order: the clearance bonus can reorder these
        roomy = _collision_free(
            frames[idx], opening[idx], np.zeros(1), cloud, GraspParams(collision_margin_mm=p.clearance_mm)
        )[:, 0]
        score = 0.4 * quality[idx] + 0.3 * approach_down[idx] + 0.2 * roomy + 0.1 * fill[idx]
        order = np.argsort(-score, kind="stable")[: p.max_grasps]
        return [
            Grasp(
                R_cam_grasp=frames[i, :3, :3].copy(),
                t_cam_grasp_mm=frames[i, :3, 3].copy(),
                opening_mm=float(opening[i]),
                width_mm=float(width[i]),
                score=float(score[k]),
                candidate_index=int(i),
            )
            for k, i in zip(order, idx[order], strict=True)
        ]

    def _candidate_frames(
        self, seeds: np.ndarray, normals: np.ndarray, up: np.ndarray, heights_mm: np.ndarray
    ) -> np.ndarray:
        """(S, C, 4, 4) grasp frames around each of S seeds (``heights_mm`` above the table), C per
        seed (step 2 of the module docstring)."""
        p = self.params
        down = -up
        axes = []  # (closing x (S, 3), approach a (S, 3)) pairs
        theta = np.arange(p.n_rotations) * (math.pi / p.n_rotations)  # the closing axis is symmetric
        for tilt in p.approach_tilts_deg:
            a = _rotate_towards(-normals, down, math.radians(tilt))
            u, v = _basis(a)
            axes += [(math.cos(th) * u + math.sin(th) * v, a) for th in theta]
        # a side face: close along its normal, approaching straight down across it (an upward
        # normal has no horizontal part: any horizontal closing axis does)
        x = normals - np.outer(normals @ up, up)
        flat = np.linalg.norm(x, axis=1) < 0.5
        x[flat] = _basis(np.broadcast_to(down, x.shape)[flat].copy())[0] if flat.any() else x[flat]
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        axes.append((x, np.broadcast_to(down, x.shape)))
        # a thin object: the TCP stays high enough for the pads to clear the table (it may sit
        # above the seed, the pads then hold the object near their tips)
        deepest = heights_mm - (_PAD_HALF_LENGTH_MM + p.table_clearance_mm + 1.0)
        blocks = []
        for x, a in axes:
            for depth in p.depths_mm:
                F = np.tile(np.eye(4), (len(seeds), 1, 1))
                F[:, :3, 0] = x
                F[:, :3, 1] = np.cross(a, x)
                F[:, :3, 2] = a
                F[:, :3, 3] = seeds + np.minimum(depth, deepest)[:, None] * a
                blocks.append(F)
        return np.stack(blocks, axis=1)

    def _fit_closing_region(
        self,
        frames: np.ndarray,
        seeds: np.ndarray,
        pts: np.ndarray,
        normals: np.ndarray,
        has_normal: np.ndarray,
        per_seed: int,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Frames centred on what the pads would close on, with width, antipodality and pad fill (step 3).

        ``frames`` come seed-major in blocks of ``per_seed`` sharing a seed (``seeds``, (S, 3)), so
        the region points a block can reach are found once per seed.
        """
        p = self.params
        cos_limit = math.cos(math.atan(p.friction_coef))
        reach = math.sqrt(42.5**2 + _PAD_HALF_WIDTH_MM**2 + _PAD_HALF_LENGTH_MM**2) + max(p.depths_mm) + 1.0
        out_f, out_w, out_q, out_fill = [], [], [], []
        for k, seed in enumerate(seeds):
            F = frames[k * per_seed : (k + 1) * per_seed]
            near = np.nonzero(np.linalg.norm(pts - seed, axis=1) < reach)[0]
            if len(near) < p.min_points:
                continue
            R = F[:, :3, :3]
            # (C, N, 3) region points in each frame: (p - o) R, as matmuls (einsum does not use BLAS here)
            local = np.matmul(pts[near][None], R) - np.matmul(F[:, None, :3, 3], R)
            slab = (np.abs(local[..., 1]) < _PAD_HALF_WIDTH_MM) & (np.abs(local[..., 2]) < _PAD_HALF_LENGTH_MM)
            slab &= np.abs(local[..., 0]) < 42.5
            x = np.where(slab, local[..., 0], np.inf)
            order = np.argsort(x, axis=1)
            xs = np.take_along_axis(x, order, axis=1)
            finite = np.isfinite(xs)
            # the run of points contiguous with the seed (x = 0): other objects lie past a gap
            gap = np.zeros_like(finite)
            with np.errstate(invalid="ignore"):  # inf - inf past the slab's points: a gap
                gap[:, 1:] = ~(np.diff(xs, axis=1) <= p.gap_mm)
            group = np.cumsum(gap, axis=1)
            k0 = np.argmin(np.where(finite, np.abs(xs), np.inf), axis=1)
            run = finite & (group == np.take_along_axis(group, k0[:, None], axis=1))
            count = run.sum(axis=1)
            x0 = np.where(run, xs, np.inf).min(axis=1)
            x1 = np.where(run, xs, -np.inf).max(axis=1)
            width = x1 - x0
            ok = (count >= p.min_points) & (width >= p.min_width_mm) & (width <= p.max_width_mm)
            if not ok.any():
                continue
            idx = near[order]  # (C, N) region point per sorted slot
            nx = np.matmul(normals[idx], R[:, :, 0:1])[..., 0]
            valid_n = run & has_normal[idx]
            end = 0.25 * p.gap_mm + 2.0
            q_left = np.where(valid_n & (xs < x0[:, None] + end), -nx, -1.0).max(axis=1)
            q_right = np.where(valid_n & (xs > x1[:, None] - end), nx, -1.0).max(axis=1)
            q = 0.5 * (np.clip((q_left - cos_limit) / (1 - cos_limit), 0, 1) + np.clip((q_right - cos_limit) / (1 - cos_limit), 0, 1))
            zs = np.take_along_axis(local[..., 2], order, axis=1)
            z_ext = np.where(run, zs, -np.inf).max(axis=1) - np.where(run, zs, np.inf).min(axis=1)
            G = F[ok].copy()
            G[:, :3, 3] += G[:, :3, 0] * (0.5 * (x0[ok] + x1[ok]))[:, None]
            out_f.append(G)
            out_w.append(width[ok])
            out_q.append(q[ok])
            out_fill.append(np.minimum(1.0, z_ext[ok] / (2.0 * _PAD_HALF_LENGTH_MM)))
        if not out_f:
            return np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0), np.zeros(0)
        return np.concatenate(out_f), np.concatenate(out_w), np.concatenate(out_q), np.concatenate(out_fill)


def _subsample_index(n: int, limit: int, rng: np.random.Generator) -> np.ndarray:
    if n <= limit:
        return np.arange(n)
    return np.sort(rng.choice(n, size=limit, replace=False))


def _subsample(points: np.ndarray, limit: int, rng: np.random.Generator) -> np.ndarray:
    return points[_subsample_index(len(points), limit, rng)]
