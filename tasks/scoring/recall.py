"""BOP19 average recall (AR) and the WALDO paper's unbiased average recall (UAR) per visibility decile.

Usable on in-memory data (the gymnasium harness scores one frame per step) and on whole datasets
(``score_dataset`` reads a ``sim_scenes.bop.BopDataset``). Every rule below is BOP19's
(Hodan et al., ECCVW 2020; bop_toolkit ``eval_calc_errors`` / ``eval_calc_scores``) unless
marked as this project's choice:

* Targets: a ground-truth instance is a target when its ``visib_fract`` passes the preset:
  ``"bop19"`` keeps ``visib_fract >= 0.1``; ``"uar"`` (default) keeps every instance with a
  visible pixel (``visib_fract > 0``), because the paper's UAR needs the 0-10 % decile (our choice:
  a fully hidden instance has nothing to estimate from, so it is not a target). A dataset or
  caller may further restrict targets to some objects per image (``ScoringImage.target_obj_ids``).
* Per (image, object) only the ``inst_count`` highest-scoring estimates are evaluated, where
  ``inst_count`` is that object's number of targets in the image (ties keep input order, as
  Python's stable sort does in bop_toolkit). Estimates for objects or images without targets
  are ignored. ``score_poses`` warns once (log and ``PoseScores.warnings``) when some (image,
  object) has more estimates than that, since a wrong higher-scored row then hides a right one.
* Matching, per threshold: estimates in decreasing score order each take the not-yet-matched
  target with the lowest error strictly below the threshold. Non-target instances of the same
  object can never be matched.
* Recall at a threshold = matched targets / all targets, pooled over all objects and images
  (not averaged per object). Targets without any estimate are misses.
* AR_VSD: mean recall over tau in {0.05..0.5} x diameter and thresholds {0.05..0.5} (100
  recalls; delta 15 mm). AR_MSSD: thresholds {0.05..0.5} x diameter. AR_MSPD: errors scaled
  by 640 / image width against {5..50} px (i.e. thresholds {5..50} x width / 640 in pixels). AR = (AR_VSD + AR_MSSD + AR_MSPD) / 3.
* UAR (WALDO paper, Experiments / Metrics): targets are grouped into ten visibility deciles,
  decile ``min(floor(visib_fract * 10), 9)`` (so 0.1 falls in the second decile and 1.0 in the
  last; a 1e-9 tolerance keeps e.g. 0.3 out of decile 2 despite float rounding). Within each
  decile AR_VSD, AR_MSSD and AR_MSPD are computed over that decile's targets only; UAR is the mean
  over non-empty deciles of the mean of the three (equivalently the mean over deciles and
  metrics). Empty deciles are skipped and listed in ``PoseScores.empty_deciles``; under the
  ``"bop19"`` preset the first decile is always empty. Matching is done once over all targets
  of an image, then each target's outcome is counted in its own decile.
* Because recall is pooled and every threshold counts equally, AR equals the mean over targets
  of the per-target ``correctness`` (the fraction of the 120 BOP thresholds its matched estimate
  passes, averaged over the three metrics); ``pose_correctness`` exposes it for one estimate
  (the gym reward).
"""

from __future__ import annotations

import logging
import math
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol, cast

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, QhullError
from tqdm import tqdm

from sim_scenes.types import InstanceGT, ModelInfo
from tasks.errors import TasksError
from tasks.scoring import pose_errors as pe

__all__ = [
    "N_DECILES",
    "PRESETS",
    "ScoringPreset",
    "ScoringModel",
    "ScoringImage",
    "ScoredPose",
    "InstanceScore",
    "DecileScore",
    "PoseScores",
    "PoseCorrectness",
    "DepthRenderer",
    "visibility_decile",
    "mspd_thresholds_px",
    "greedy_match",
    "score_image",
    "score_poses",
    "summarize",
    "pose_correctness",
    "correct_at_thresholds",
    "load_scoring_models",
    "dataset_images",
    "score_dataset",
]

logger = logging.getLogger(__name__)

N_DECILES = 10
_DECILE_EPS = 1e-9  # far below a pixel's share of any image, far above float rounding at the edges
_BEHIND_CAMERA_MM = 1.0  # a projected point closer than this makes the bbox the whole image


@dataclass(frozen=True)
class ScoringPreset:
    """Which ground-truth instances are targets. ``min_visib_fract`` is inclusive unless 0 (then > 0)."""

    name: str
    min_visib_fract: float
    dataset_targets: str  # the sim_scenes.bop targets preset read for this scoring preset

    def is_target(self, visib_fract: float) -> bool:
        if self.min_visib_fract <= 0:
            return visib_fract > 0
        return visib_fract >= self.min_visib_fract


PRESETS: dict[str, ScoringPreset] = {
    "uar": ScoringPreset("uar", 0.0, "all"),
    "bop19": ScoringPreset("bop19", 0.1, "bop19"),
    # Only each image's occlusion target (the instance whose visibility the generator controlled):
    # deciles then hold exactly the requested occlusion levels, not accidental clutter visibilities.
    "occlusion": ScoringPreset("occlusion", 0.0, "occlusion"),
}


def _preset(preset: str | ScoringPreset) -> ScoringPreset:
    if isinstance(preset, ScoringPreset):
        return preset
    if preset not in PRESETS:
        raise TasksError(f"scoring preset {preset!r} is unknown; choose one of {sorted(PRESETS)}")
    return PRESETS[preset]


def visibility_decile(visib_fract: float) -> int:
    """Decile index 0..9 of a visible fraction: ``min(floor(v * 10), 9)`` (0.1 -> 1, 1.0 -> 9).

    The one decile rule of the project: UAR here, mAPD / mARD (``tasks.scoring.detection``), a
    sweep record's ``achieved_decile`` and its summaries, and ``images_per_decile``. ``_DECILE_EPS``
    puts a fraction that float rounding left just below an edge (``1 - 0.9``) into the decile the
    edge opens; raises ``TasksError`` outside [0, 1] or for NaN.
    """
    v = float(visib_fract)
    if not (math.isfinite(v) and 0.0 <= v <= 1.0 + 1e-6):
        raise TasksError(
            f"visib_fract={visib_fract} is outside [0, 1]; check the dataset's scene_gt_info.json"
        )
    return min(int(math.floor(v * N_DECILES + _DECILE_EPS)), N_DECILES - 1)


def mspd_thresholds_px(image_width: int) -> np.ndarray:
    """BOP19 MSPD thresholds (10,) in pixels for an image ``image_width`` pixels wide.

    bop_toolkit multiplies each MSPD error by 640 / width and compares it with 5..50; the same
    test in this image's pixels is error < (5..50) x width / 640.
    """
    return pe.MSPD_THRESHOLDS_PX * (float(image_width) / 640.0)


class DepthRenderer(Protocol):
    """What VSD needs from a renderer (``sim_scenes.mesh_render.MeshRenderer`` provides it)."""

    def render_depth_only(
        self,
        mesh: trimesh.Trimesh,
        K: np.ndarray,
        R_cam_obj: np.ndarray,
        t_cam_obj_mm: np.ndarray,
        width: int,
        height: int,
        roi: tuple[int, int, int, int] | None = None,
    ) -> np.ndarray: ...


@dataclass(frozen=True)
class ScoringModel:
    """An object model prepared for scoring.

    points_mm: (N, 3) model vertices (MSSD / MSPD as in BOP); hull_points_mm: (M, 3) their
    convex-hull vertices (exact for MSSD, used for projected bounding boxes); symmetries:
    (S, 4, 4) BOP-discretised symmetry transforms (t in mm), identity first.
    """

    obj_id: int
    mesh_mm: trimesh.Trimesh
    diameter_mm: float
    symmetries: np.ndarray
    points_mm: np.ndarray
    hull_points_mm: np.ndarray

    @classmethod
    def from_mesh(
        cls,
        mesh_mm: trimesh.Trimesh,
        info: ModelInfo,
        max_sym_disc_step: float = pe.MAX_SYM_DISC_STEP,
    ) -> ScoringModel:
        """Build from a mesh in the BOP model frame (mm) and its ``models_info`` entry."""
        points = np.asarray(mesh_mm.vertices, dtype=np.float64)
        if len(points) < 4 or not np.all(np.isfinite(points)):
            raise TasksError(
                f"model {info.obj_id}: mesh has {len(points)} vertices or non-finite ones; pass a valid mesh"
            )
        if not (math.isfinite(info.diameter_mm) and info.diameter_mm > 0):
            raise TasksError(
                f"model {info.obj_id}: diameter {info.diameter_mm} mm; models_info needs a positive diameter"
            )
        try:
            hull = points[ConvexHull(points).vertices]
        except QhullError:  # flat or degenerate: all points are then needed
            hull = points
        return cls(
            obj_id=int(info.obj_id),
            mesh_mm=mesh_mm,
            diameter_mm=float(info.diameter_mm),
            symmetries=pe.symmetry_transformations(info, max_sym_disc_step),
            points_mm=points,
            hull_points_mm=hull,
        )


@dataclass(frozen=True)
class ScoringImage:
    """One test image: intrinsics, the test depth (for VSD) and every ground-truth instance.

    depth_m: (H, W) float32 test depth in metres (0 / NaN = missing). gts: list index = gt_id
    (only obj_id, R_cam_obj, t_cam_obj_mm and visib_fract are used; masks may be empty).
    target_obj_ids: restrict targets to these objects (None: every object in the image).
    """

    scene_id: int
    im_id: int
    K: np.ndarray
    depth_m: np.ndarray
    gts: tuple[InstanceGT, ...]
    target_obj_ids: tuple[int, ...] | None = None

    @property
    def width(self) -> int:
        return int(self.depth_m.shape[1])

    @property
    def height(self) -> int:
        return int(self.depth_m.shape[0])

    @classmethod
    def from_frame(
        cls, frame: Any, scene_id: int = 0, im_id: int = 0, target_obj_ids: Sequence[int] | None = None
    ) -> ScoringImage:
        """From a ``sim_scenes.types.Frame`` (its depth, K and instances)."""
        return cls(
            scene_id=int(scene_id),
            im_id=int(im_id),
            K=np.asarray(frame.K, dtype=np.float64),
            depth_m=np.asarray(frame.depth_m, dtype=np.float32),
            gts=tuple(frame.instances),
            target_obj_ids=None if target_obj_ids is None else tuple(int(o) for o in target_obj_ids),
        )


@dataclass(frozen=True)
class ScoredPose:
    """One pose estimate, as a row of a BOP results file (translation in mm, time in s, -1 = unknown)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R_cam_obj: np.ndarray  # (3, 3)
    t_cam_obj_mm: np.ndarray  # (3,)
    time_s: float = -1.0

    @classmethod
    def from_estimate(
        cls, estimate: Any, scene_id: int = 0, im_id: int = 0, time_s: float = -1.0
    ) -> ScoredPose:
        """From a ``waldo.types.PoseEstimate``."""
        return cls(
            scene_id=int(scene_id),
            im_id=int(im_id),
            obj_id=int(estimate.obj_id),
            score=float(estimate.score),
            R_cam_obj=np.asarray(estimate.R_cam_obj, dtype=np.float64),
            t_cam_obj_mm=np.asarray(estimate.t_cam_obj_mm, dtype=np.float64),
            time_s=float(time_s),
        )


@dataclass(frozen=True)
class InstanceScore:
    """Outcome of one target instance at every BOP threshold.

    vsd_correct: (10, 10) bool [tau, threshold]; mssd_correct, mspd_correct: (10,) bool.
    matched: whether any estimate was evaluated against it (False = no estimate, a miss).
    """

    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    visib_fract: float
    vsd_correct: np.ndarray
    mssd_correct: np.ndarray
    mspd_correct: np.ndarray
    has_estimate: bool

    @property
    def decile(self) -> int:
        return visibility_decile(self.visib_fract)

    @property
    def ar_vsd(self) -> float:
        return float(self.vsd_correct.mean())

    @property
    def ar_mssd(self) -> float:
        return float(self.mssd_correct.mean())

    @property
    def ar_mspd(self) -> float:
        return float(self.mspd_correct.mean())

    @property
    def correctness(self) -> float:
        """Mean over the three metrics of the fraction of thresholds passed (this target's share of AR)."""
        return (self.ar_vsd + self.ar_mssd + self.ar_mspd) / 3.0


@dataclass(frozen=True)
class DecileScore:
    """AR within one visibility decile [lo, hi); every value None when the decile has no target."""

    index: int
    lo: float
    hi: float
    count: int
    ar_vsd: float | None
    ar_mssd: float | None
    ar_mspd: float | None
    ar: float | None


@dataclass(frozen=True)
class PoseScores:
    """Scores of a whole evaluation (see the module docstring for every rule).

    recall_vsd: (10, 10) pooled recall [tau, threshold]; recall_mssd, recall_mspd: (10,).
    """

    preset: str
    n_targets: int
    n_estimates: int
    ar: float
    ar_vsd: float
    ar_mssd: float
    ar_mspd: float
    uar: float
    uar_vsd: float
    uar_mssd: float
    uar_mspd: float
    per_decile: tuple[DecileScore, ...]
    empty_deciles: tuple[int, ...]
    recall_vsd: np.ndarray
    recall_mssd: np.ndarray
    recall_mspd: np.ndarray
    instances: tuple[InstanceScore, ...] = field(repr=False, default=())
    #: the estimates BOP's top-N rule kept (``score_poses``); those are the ones scored
    evaluated: tuple[ScoredPose, ...] = field(repr=False, default=())
    #: what the scorer noticed about the estimates (also logged), e.g. estimates the top-N rule ignored
    warnings: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        """JSON-able dict with the keys the ``score`` command writes (``warnings`` only when there are some)."""
        extra: dict[str, Any] = {"warnings": list(self.warnings)} if self.warnings else {}
        return extra | {
            "preset": self.preset,
            "n_targets": self.n_targets,
            "n_estimates": self.n_estimates,
            "ar": self.ar,
            "ar_vsd": self.ar_vsd,
            "ar_mssd": self.ar_mssd,
            "ar_mspd": self.ar_mspd,
            "uar": self.uar,
            "uar_vsd": self.uar_vsd,
            "uar_mssd": self.uar_mssd,
            "uar_mspd": self.uar_mspd,
            "per_decile": [
                {
                    "decile": d.index,
                    "visib_range": [d.lo, d.hi],
                    "count": d.count,
                    "ar_vsd": d.ar_vsd,
                    "ar_mssd": d.ar_mssd,
                    "ar_mspd": d.ar_mspd,
                    "ar": d.ar,
                }
                for d in self.per_decile
            ],
            "empty_deciles": list(self.empty_deciles),
            "recall_vsd": self.recall_vsd.tolist(),
            "recall_mssd": self.recall_mssd.tolist(),
            "recall_mspd": self.recall_mspd.tolist(),
            "vsd_taus": pe.VSD_TAUS.tolist(),
            "correct_thresholds": pe.BOP_CORRECT_THRESHOLDS.tolist(),
        }


@dataclass(frozen=True)
class PoseCorrectness:
    """Errors of one estimate against one ground truth and the fraction of BOP thresholds passed."""

    vsd_errors: np.ndarray  # (10,) one per tau
    mssd_mm: float
    mspd_px: float
    ar_vsd: float
    ar_mssd: float
    ar_mspd: float

    @property
    def correctness(self) -> float:
        """Mean of the three fractions: 1.0 for a perfect pose, 0.0 when no threshold passes."""
        return (self.ar_vsd + self.ar_mssd + self.ar_mspd) / 3.0


# ---------------------------------------------------------------------------------------------
# error computation


def _projected_bbox(
    model: ScoringModel, K: np.ndarray, R: np.ndarray, t_mm: np.ndarray, width: int, height: int
) -> tuple[int, int, int, int] | None:
    """Conservative pixel box (x0, y0, x1, y1) holding the silhouette, clipped; None if off-image."""
    pts = model.hull_points_mm @ R.T + t_mm
    if pts[:, 2].min() < _BEHIND_CAMERA_MM:
        return (0, 0, width, height) if pts[:, 2].max() > 0 else None
    uv = pts[:, :2] / pts[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    x0 = max(int(math.floor(uv[:, 0].min())) - 1, 0)
    y0 = max(int(math.floor(uv[:, 1].min())) - 1, 0)
    x1 = min(int(math.ceil(uv[:, 0].max())) + 1, width)
    y1 = min(int(math.ceil(uv[:, 1].max())) + 1, height)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


@dataclass
class _Render:
    box: tuple[int, int, int, int] | None
    depth_m: np.ndarray | None  # depth inside box


def _render_in_box(
    renderer: DepthRenderer, model: ScoringModel, image: ScoringImage, R: np.ndarray, t_mm: np.ndarray
) -> _Render:
    box = _projected_bbox(model, image.K, R, t_mm, image.width, image.height)
    if box is None:
        return _Render(None, None)
    x0, y0, x1, y1 = box
    depth = renderer.render_depth_only(
        model.mesh_mm, image.K, R, t_mm, image.width, image.height, roi=(x0, y0, x1 - x0, y1 - y0)
    )[0]
    return _Render(box, depth)


def _vsd_pair(est: _Render, gt: _Render, image: ScoringImage, diameter_mm: float) -> np.ndarray:
    """VSD (T,) of one rendered estimate vs one rendered GT, on the union of their boxes."""
    n_taus = len(pe.VSD_TAUS)
    if est.box is None and gt.box is None:
        return np.ones(n_taus)
    boxes = [b for b in (est.box, gt.box) if b is not None]
    if est.box is None or gt.box is None or _disjoint(est.box, gt.box):
        # no common pixel: inter is empty, so every union pixel is a mismatch (error 1)
        return np.ones(n_taus)
    x0 = min(b[0] for b in boxes)
    y0 = min(b[1] for b in boxes)
    x1 = max(b[2] for b in boxes)
    y1 = max(b[3] for b in boxes)
    canvases = []
    for r in (est, gt):
        canvas = np.zeros((y1 - y0, x1 - x0), dtype=np.float32)
        bx0, by0, bx1, by1 = r.box  # type: ignore[misc]
        canvas[by0 - y0 : by1 - y0, bx0 - x0 : bx1 - x0] = r.depth_m
        canvases.append(canvas)
    K_crop = image.K.copy()
    K_crop[0, 2] -= x0
    K_crop[1, 2] -= y0
    test = image.depth_m[y0:y1, x0:x1]
    return pe.vsd(canvases[0], canvases[1], test, K_crop, diameter_mm)


def _disjoint(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1]


def _greedy_match(errors: np.ndarray, threshold: float) -> np.ndarray:
    """BOP greedy matching at one threshold. errors: (E, G), rows in decreasing score order.

    Returns (G,) bool: which GTs got an estimate with error strictly below ``threshold``.
    """
    n_est, n_gt = errors.shape
    matched = np.zeros(n_gt, dtype=bool)
    for e in range(n_est):
        candidates = np.where(~matched & (errors[e] < threshold), errors[e], np.inf)
        if np.isfinite(candidates).any():
            matched[int(np.argmin(candidates))] = True
    return matched


def greedy_match(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """BOP matching, redone for every threshold.

    Args:
        errors: (E, G) errors of E estimates (rows in decreasing score order) against G targets.
        thresholds: (T,) correctness thresholds; an error must be strictly below.

    Returns:
        (G, T) bool: whether target g is matched at threshold t.
    """
    errors = np.asarray(errors, dtype=np.float64)
    thresholds = np.asarray(thresholds, dtype=np.float64)
    n_est, n_gt = errors.shape
    if n_est == 1:  # one estimate: it takes the lowest-error GT (first on ties) if below threshold
        best = int(np.argmin(errors[0]))
        out = np.zeros((n_gt, len(thresholds)), dtype=bool)
        out[best] = errors[0, best] < thresholds
        return out
    return np.stack([_greedy_match(errors, th) for th in thresholds], axis=1)


def _target_mask(image: ScoringImage, preset: ScoringPreset) -> np.ndarray:
    allowed = None if image.target_obj_ids is None else set(image.target_obj_ids)
    return np.array(
        [preset.is_target(g.visib_fract) and (allowed is None or g.obj_id in allowed) for g in image.gts],
        dtype=bool,
    )


def score_image(
    image: ScoringImage,
    estimates: Iterable[ScoredPose],
    models: Mapping[int, ScoringModel],
    renderer: DepthRenderer,
    preset: str | ScoringPreset = "uar",
) -> list[InstanceScore]:
    """Score one image's estimates against its targets (matching per object, per threshold).

    Returns one ``InstanceScore`` per target instance, in gt_id order.
    """
    is_target = _target_mask(image, _preset(preset))
    return _score_top(image, is_target, _top_estimates(image, is_target, estimates), models, renderer)


def _top_estimates(
    image: ScoringImage, is_target: np.ndarray, estimates: Iterable[ScoredPose]
) -> dict[int, tuple[list[ScoredPose], int]]:
    """BOP's top-N rule: per target object, its ``inst_count`` highest-scored estimates (stable
    sort: equal scores keep their input order) and how many it had; other objects are left out."""
    counts: dict[int, int] = defaultdict(int)
    for i in np.flatnonzero(is_target):
        counts[int(image.gts[i].obj_id)] += 1
    by_obj: dict[int, list[ScoredPose]] = defaultdict(list)
    for est in estimates:
        by_obj[int(est.obj_id)].append(est)
    return {
        obj_id: (sorted(by_obj.get(obj_id, []), key=lambda e: -e.score)[:n], len(by_obj.get(obj_id, [])))
        for obj_id, n in sorted(counts.items())
    }


def _score_top(
    image: ScoringImage,
    is_target: np.ndarray,
    top: Mapping[int, tuple[list[ScoredPose], int]],
    models: Mapping[int, ScoringModel],
    renderer: DepthRenderer,
) -> list[InstanceScore]:
    mspd_ths = mspd_thresholds_px(image.width)
    results: dict[int, InstanceScore] = {}
    for obj_id, (ests, _) in top.items():
        if obj_id not in models:
            raise TasksError(
                f"no model for obj_id {obj_id} (scene {image.scene_id}, image {image.im_id}); known: {sorted(models)}"
            )
        model = models[obj_id]
        gt_ids = [i for i, g in enumerate(image.gts) if g.obj_id == obj_id and is_target[i]]
        n_e, n_g = len(ests), len(gt_ids)
        vsd_ok = np.zeros((n_g, len(pe.VSD_TAUS), len(pe.BOP_CORRECT_THRESHOLDS)), dtype=bool)
        mssd_ok = np.zeros((n_g, len(pe.BOP_CORRECT_THRESHOLDS)), dtype=bool)
        mspd_ok = np.zeros((n_g, len(mspd_ths)), dtype=bool)
        if n_e:
            errs_vsd = np.ones((n_e, n_g, len(pe.VSD_TAUS)))
            errs_mssd = np.zeros((n_e, n_g))
            errs_mspd = np.zeros((n_e, n_g))
            gt_renders = [
                _render_in_box(renderer, model, image, image.gts[g].R_cam_obj, image.gts[g].t_cam_obj_mm)
                for g in gt_ids
            ]
            for e, est in enumerate(ests):
                est_render = _render_in_box(renderer, model, image, est.R_cam_obj, est.t_cam_obj_mm)
                for j, g in enumerate(gt_ids):
                    gt = image.gts[g]
                    errs_mssd[e, j] = pe.mssd(
                        est.R_cam_obj,
                        est.t_cam_obj_mm,
                        gt.R_cam_obj,
                        gt.t_cam_obj_mm,
                        model.hull_points_mm,
                        model.symmetries,
                    )
                    errs_mspd[e, j] = pe.mspd(
                        est.R_cam_obj,
                        est.t_cam_obj_mm,
                        gt.R_cam_obj,
                        gt.t_cam_obj_mm,
                        image.K,
                        model.points_mm,
                        model.symmetries,
                    )
                    errs_vsd[e, j] = _vsd_pair(est_render, gt_renders[j], image, model.diameter_mm)
            mssd_ok = greedy_match(errs_mssd, pe.BOP_CORRECT_THRESHOLDS * model.diameter_mm)
            mspd_ok = greedy_match(errs_mspd, mspd_ths)
            for t in range(len(pe.VSD_TAUS)):
                vsd_ok[:, t, :] = greedy_match(errs_vsd[:, :, t], pe.BOP_CORRECT_THRESHOLDS)
        for j, g in enumerate(gt_ids):
            results[g] = InstanceScore(
                scene_id=image.scene_id,
                im_id=image.im_id,
                gt_id=g,
                obj_id=obj_id,
                visib_fract=float(image.gts[g].visib_fract),
                vsd_correct=vsd_ok[j],
                mssd_correct=mssd_ok[j],
                mspd_correct=mspd_ok[j],
                has_estimate=n_e > 0,
            )
    return [results[g] for g in sorted(results)]


def summarize(
    instances: Sequence[InstanceScore], preset: str | ScoringPreset = "uar", n_estimates: int = 0
) -> PoseScores:
    """Pool per-target outcomes into AR, per-decile AR and UAR (raises when there is no target)."""
    preset = _preset(preset)
    if not instances:
        raise TasksError(
            f"no targets to score under preset {preset.name!r}; check the dataset's targets and visib_fract values"
        )
    vsd = np.stack([i.vsd_correct for i in instances]).astype(np.float64)
    mssd = np.stack([i.mssd_correct for i in instances]).astype(np.float64)
    mspd = np.stack([i.mspd_correct for i in instances]).astype(np.float64)
    deciles = np.array([i.decile for i in instances])
    per_decile = []
    for d in range(N_DECILES):
        sel = deciles == d
        count = int(sel.sum())
        if count == 0:
            per_decile.append(DecileScore(d, d / N_DECILES, (d + 1) / N_DECILES, 0, None, None, None, None))
            continue
        a_vsd, a_mssd, a_mspd = float(vsd[sel].mean()), float(mssd[sel].mean()), float(mspd[sel].mean())
        per_decile.append(
            DecileScore(
                d,
                d / N_DECILES,
                (d + 1) / N_DECILES,
                count,
                a_vsd,
                a_mssd,
                a_mspd,
                (a_vsd + a_mssd + a_mspd) / 3,
            )
        )
    full = [d for d in per_decile if d.count > 0]
    # a decile with targets has every AR set (the checker cannot see it through count > 0)
    uar_vsd = float(np.mean([cast(float, d.ar_vsd) for d in full]))
    uar_mssd = float(np.mean([cast(float, d.ar_mssd) for d in full]))
    uar_mspd = float(np.mean([cast(float, d.ar_mspd) for d in full]))
    ar_vsd, ar_mssd, ar_mspd = float(vsd.mean()), float(mssd.mean()), float(mspd.mean())
    return PoseScores(
        preset=preset.name,
        n_targets=len(instances),
        n_estimates=int(n_estimates),
        ar=(ar_vsd + ar_mssd + ar_mspd) / 3.0,
        ar_vsd=ar_vsd,
        ar_mssd=ar_mssd,
        ar_mspd=ar_mspd,
        uar=(uar_vsd + uar_mssd + uar_mspd) / 3.0,
        uar_vsd=uar_vsd,
        uar_mssd=uar_mssd,
        uar_mspd=uar_mspd,
        per_decile=tuple(per_decile),
        empty_deciles=tuple(d.index for d in per_decile if d.count == 0),
        recall_vsd=vsd.mean(axis=0),
        recall_mssd=mssd.mean(axis=0),
        recall_mspd=mspd.mean(axis=0),
        instances=tuple(instances),
    )


def score_poses(
    images: Iterable[ScoringImage],
    estimates: Iterable[ScoredPose],
    models: Mapping[int, ScoringModel],
    renderer: DepthRenderer | None = None,
    preset: str | ScoringPreset = "uar",
    progress: bool = False,
) -> PoseScores:
    """Score estimates over many images (in memory or streamed): AR, per-decile AR and UAR.

    Args:
        images: every test image to score (targets come from their ground truth).
        estimates: all estimates; those for other images or non-target objects are ignored.
        models: obj_id -> ``ScoringModel``.
        renderer: depth renderer for VSD (default: a fresh ``MeshRenderer``, closed afterwards).
        progress: show a tqdm bar over images.
    """
    preset = _preset(preset)
    by_image: dict[tuple[int, int], list[ScoredPose]] = defaultdict(list)
    for est in estimates:
        by_image[(int(est.scene_id), int(est.im_id))].append(est)
    own_renderer = renderer is None
    if renderer is None:
        from sim_scenes.mesh_render import MeshRenderer

        renderer = MeshRenderer()
    instances: list[InstanceScore] = []
    evaluated: list[ScoredPose] = []
    crowded: list[tuple[int, int, int, int, int]] = []  # scene, image, obj_id, estimates, instances
    seen: set[tuple[int, int]] = set()
    n_used = 0
    try:
        for image in tqdm(images, desc="scoring poses", unit="img", disable=not progress):
            key = (image.scene_id, image.im_id)
            seen.add(key)
            ests = by_image.get(key, [])
            is_target = _target_mask(image, preset)
            top = _top_estimates(image, is_target, ests)
            for obj_id, (kept, total) in top.items():
                evaluated.extend(kept)
                if total > len(kept):
                    crowded.append((*key, obj_id, total, len(kept)))
            instances.extend(_score_top(image, is_target, top, models, renderer))
            n_used += len(ests)
    finally:
        if own_renderer:
            renderer.close()  # type: ignore[attr-defined]
    unknown = set(by_image) - seen
    if unknown:
        logger.warning(
            "%d estimate(s) name %d image(s) that are not in the dataset (e.g. scene %d, image %d); they were ignored",
            sum(len(by_image[k]) for k in unknown),
            len(unknown),
            *sorted(unknown)[0],
        )
    warnings = (_crowded_warning(crowded),) if crowded else ()
    for message in warnings:
        logger.warning("%s", message)
    scores = summarize(instances, preset, n_estimates=n_used)
    return replace(scores, evaluated=tuple(evaluated), warnings=warnings)


def _crowded_warning(crowded: Sequence[tuple[int, int, int, int, int]]) -> str:
    """One message for every (image, object) with more estimates than target instances."""
    scene_id, im_id, obj_id, total, kept = crowded[0]
    ignored = sum(c[3] - c[4] for c in crowded)
    return (
        f"{len(crowded)} (scene, image, object) group(s) have more estimates than target instances "
        f"(e.g. scene {scene_id} image {im_id} obj_id {obj_id}: {total} estimates for {kept} instance(s)); "
        f"BOP's top-N rule evaluates only the N highest-scored estimates per image and object (N = its "
        f"instance count), so {ignored} lower-scored estimate(s) were ignored, right or wrong: keep one row "
        "per instance, or give the best estimate the highest score"
    )


def pose_correctness(
    R_est: np.ndarray,
    t_est_mm: np.ndarray,
    gt: InstanceGT,
    model: ScoringModel,
    K: np.ndarray,
    depth_test_m: np.ndarray,
    renderer: DepthRenderer,
) -> PoseCorrectness:
    """Errors of one estimate against one ground truth and the fraction of BOP thresholds it passes.

    ``correctness`` (mean of the three fractions) is what this target contributes to AR when the
    estimate is the one matched to it; the gym environments use it as the reward.
    """
    image = ScoringImage(
        0, 0, np.asarray(K, dtype=np.float64), np.asarray(depth_test_m, dtype=np.float32), (gt,)
    )
    R_e, t_e = np.asarray(R_est, dtype=np.float64), np.asarray(t_est_mm, dtype=np.float64)
    est_render = _render_in_box(renderer, model, image, R_e, t_e)
    gt_render = _render_in_box(renderer, model, image, gt.R_cam_obj, gt.t_cam_obj_mm)
    vsd_errors = _vsd_pair(est_render, gt_render, image, model.diameter_mm)
    mssd_mm = pe.mssd(R_e, t_e, gt.R_cam_obj, gt.t_cam_obj_mm, model.hull_points_mm, model.symmetries)
    mspd_px = pe.mspd(R_e, t_e, gt.R_cam_obj, gt.t_cam_obj_mm, image.K, model.points_mm, model.symmetries)
    vsd_ok, mssd_ok, mspd_ok = correct_at_thresholds(vsd_errors, mssd_mm, mspd_px, model.diameter_mm, image.width)
    return PoseCorrectness(
        vsd_errors=vsd_errors,
        mssd_mm=mssd_mm,
        mspd_px=mspd_px,
        ar_vsd=float(vsd_ok.mean()),
        ar_mssd=float(mssd_ok.mean()),
        ar_mspd=float(mspd_ok.mean()),
    )


def correct_at_thresholds(
    vsd_errors: np.ndarray, mssd_mm: float, mspd_px: float, diameter_mm: float, image_width: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One estimate's pass/fail at every BOP19 threshold (error strictly below it).

    vsd_errors: (10,) one per tau. Returns vsd (10 taus, 10 thresholds), mssd (10,), mspd (10,)
    bool arrays, the rows an ``InstanceScore`` holds when this estimate is matched.
    """
    ths = pe.BOP_CORRECT_THRESHOLDS
    return (
        np.asarray(vsd_errors, dtype=np.float64)[:, None] < ths[None, :],
        mssd_mm < ths * diameter_mm,
        mspd_px < mspd_thresholds_px(image_width),
    )


def load_scoring_models(dataset: Any, obj_ids: Iterable[int] | None = None) -> dict[int, ScoringModel]:
    """``ScoringModel`` per obj_id of a ``sim_scenes.bop.BopDataset`` (all models when obj_ids is None)."""
    infos = dataset.models_info
    wanted = sorted(infos) if obj_ids is None else sorted({int(o) for o in obj_ids})
    missing = [o for o in wanted if o not in infos]
    if missing:
        raise TasksError(
            f"obj_ids {missing} are not in the dataset's models_info.json (known: {sorted(infos)})"
        )
    return {o: ScoringModel.from_mesh(dataset.model_mesh(o), infos[o]) for o in wanted}


def dataset_images(dataset: Any, preset: str | ScoringPreset = "uar") -> list[ScoringImage]:
    """The images of a ``BopDataset`` that hold targets, with ``target_obj_ids`` from its targets file.

    The targets file is the one of ``preset.dataset_targets`` (``test_targets_all.json`` for
    "uar", ``test_targets_bop19.json`` for "bop19"); without one, every image and object is a
    target candidate (the visibility rule still applies). Depth maps load lazily per image in
    ``score_dataset``; here they are read eagerly, so prefer ``score_dataset`` for big sets.
    """
    return list(_iter_dataset_images(dataset, _preset(preset)))


def _dataset_target_objs(
    dataset: Any, preset: ScoringPreset
) -> dict[tuple[int, int], tuple[int, ...]] | None:
    from sim_scenes.errors import BopFormatError

    try:
        targets = dataset.targets(preset.dataset_targets)
    except BopFormatError as exc:
        logger.info(
            "no %s targets file (%s); every image and object is a target candidate",
            preset.dataset_targets,
            exc,
        )
        return None
    by_image: dict[tuple[int, int], set[int]] = defaultdict(set)
    for t in targets:
        by_image[(int(t.scene_id), int(t.im_id))].add(int(t.obj_id))
    return {k: tuple(sorted(v)) for k, v in by_image.items()}


def _iter_dataset_images(dataset: Any, preset: ScoringPreset) -> Iterable[ScoringImage]:
    target_objs = _dataset_target_objs(dataset, preset)
    if target_objs is None:
        keys = [(s, i) for s in dataset.scene_ids() for i in dataset.image_ids(s)]
    else:
        keys = sorted(target_objs)
    for scene_id, im_id in keys:
        K, _ = dataset.camera(scene_id, im_id)
        yield ScoringImage(
            scene_id=scene_id,
            im_id=im_id,
            K=K,
            depth_m=dataset.depth_m(scene_id, im_id),
            gts=tuple(dataset.gt(scene_id, im_id, masks=False)),
            target_obj_ids=None if target_objs is None else target_objs[(scene_id, im_id)],
        )


def score_dataset(
    dataset: Any,
    estimates: Iterable[ScoredPose],
    preset: str | ScoringPreset = "uar",
    renderer: DepthRenderer | None = None,
    progress: bool = True,
) -> PoseScores:
    """AR / UAR of ``estimates`` on a ``sim_scenes.bop.BopDataset`` (images streamed one at a time)."""
    preset = _preset(preset)
    models = load_scoring_models(dataset)
    images = _iter_dataset_images(dataset, preset)
    return score_poses(images, estimates, models, renderer=renderer, preset=preset, progress=progress)
