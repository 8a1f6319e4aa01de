"""Depth-consistency check of pose hypotheses against the observed depth map.

Eq. 3 measures how close the observed points lie to the posed model. It cannot see a pose that
puts model surface where the camera looked *through* empty space, which is how wrong poses of a
sliver-sized visible part fit as well as the right one. This check projects the posed model's
camera-facing surface points into the observed depth map and counts, among the points the
camera could see there, those that agree with it:

* agree: inside the target's mask, depth within ``tolerance_mm`` of the observed depth;
* contradict: in front of the observed surface by more than the tolerance (free space seen
  through the model), at the observed depth but outside the mask (another surface), or
  projected outside the image;
* neutral: behind the observed surface by more than the tolerance (occluded: what the paper's
  occlusion tokens are for, so no evidence either way), or on a pixel without valid depth.
  With ``behind_weights`` (the network's P(visible) of each model point times a weight), an
  occluded point counts as that fraction of a contradiction: the pose hides surface the
  network sees.

The score is agree / (agree + contradict), 0 when nothing can be seen. Camera frame: OpenCV
(x right, y down, z forward), p_cam = R p_model + t, depth in metres as ``Observation.depth_m``.

``PoseFit`` is the score poses are compared by: Eq. 3 times the squared consistency, the one
implementation ``waldo.pipeline`` (the presets' ``fit_score="eq3_depth"``) and ``waldo.rerank``
(the method-agnostic verification stage) share. torch is imported only when it is called.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch
    from scipy.spatial import cKDTree

__all__ = ["PoseFit", "depth_consistency", "consistency_tolerance_mm"]

#: tolerance = max(MIN_TOLERANCE_MM, TOLERANCE_DIAMETER_FRACTION x diameter)
MIN_TOLERANCE_MM = 5.0
TOLERANCE_DIAMETER_FRACTION = 0.05


def consistency_tolerance_mm(diameter_mm: float) -> float:
    """The depth tolerance for an object of this diameter (5 % of it, at least 5 mm)."""
    return max(MIN_TOLERANCE_MM, TOLERANCE_DIAMETER_FRACTION * float(diameter_mm))


def depth_consistency(
    R: np.ndarray,
    t_mm: np.ndarray,
    points_mm: np.ndarray,
    normals: np.ndarray,
    depth_m: np.ndarray,
    K: np.ndarray,
    mask: np.ndarray,
    tolerance_mm: float,
    behind_weights: np.ndarray | None = None,
) -> np.ndarray:
    """Share of the seeable, camera-facing model points that agree with the depth map, per pose.

    R (H, 3, 3), t_mm (H, 3): poses in the camera frame. points_mm / normals (N, 3): model
    surface samples and outward normals in the model frame. depth_m (Hi, Wi) metres (0 or NaN:
    invalid), K (3, 3) OpenCV intrinsics, mask (Hi, Wi) bool: the target's visible mask.
    behind_weights (N,) in [0, 1] or None: how much a point behind the observed surface counts as
    a contradiction (None: not at all, the neutral case). Returns (H,) float64 in [0, 1].
    """
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(t_mm, dtype=np.float64).reshape(-1, 3)
    pts = np.asarray(points_mm, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    depth_m = np.asarray(depth_m)
    mask = np.asarray(mask, dtype=bool)
    h_img, w_img = depth_m.shape
    p = np.einsum("hij,nj->hni", R, pts) + t[:, None]  # (H, N, 3) camera frame
    n = np.einsum("hij,nj->hni", R, nrm)
    facing = (n * -p).sum(axis=2) > 0  # towards the camera at the camera's origin
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(K[0, 0] * p[..., 0] / z + K[0, 2])
        v = np.round(K[1, 1] * p[..., 1] / z + K[1, 2])
    inside = facing & (z > 0) & np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < w_img) & (v >= 0) & (v < h_img)
    ui = np.where(inside, u, 0).astype(np.int64)
    vi = np.where(inside, v, 0).astype(np.int64)
    # only the projected pixels are read and converted (not the whole image, once per call)
    z_obs = np.where(inside, np.nan_to_num(depth_m[vi, ui].astype(np.float64), nan=0.0) * 1000.0, 0.0)
    in_mask = inside & mask[vi, ui]
    valid = inside & (z_obs > 0)
    near = np.abs(z - z_obs) < tolerance_mm
    agree = valid & in_mask & near
    contradict = (valid & (z < z_obs - tolerance_mm)) | (valid & ~in_mask & near) | (facing & ~inside)
    n_agree = agree.sum(axis=1).astype(np.float64)
    n_contradict = contradict.sum(axis=1).astype(np.float64)
    if behind_weights is not None:
        w = np.asarray(behind_weights, dtype=np.float64).reshape(-1)
        if w.shape != (pts.shape[0],) or not (np.isfinite(w).all() and (w >= 0).all() and (w <= 1).all()):
            raise ValueError(f"depth_consistency: behind_weights must be ({pts.shape[0]},) values in [0, 1]; got shape {w.shape}")
        behind = valid & (z > z_obs + tolerance_mm)
        n_contradict = n_contradict + (behind * w[None]).sum(axis=1)
    seen = n_agree + n_contradict
    return np.where(seen > 0, n_agree / np.maximum(seen, 1e-12), 0.0)


class PoseFit:
    """The fit score of poses on one observation: Eq. 3 over every observed point against the
    whole model cloud, times the squared depth consistency (``with_depth``; the presets'
    ``pipeline.fit_score="eq3_depth"``). One implementation, read by ``waldo.pipeline`` (the
    presets' ranking) and ``waldo.rerank`` (the same verification for any method).

    Units: poses map model points into the *normalised* observation frame (p = R p_model + t,
    in units of the object radius, centred on ``centroid_mm``), as ``waldo.pipeline`` holds them;
    ``to_normalised`` converts camera-frame mm poses. obs_points: (No, 3) float32 tensor,
    normalised observation frame. model_points: (Nm, 3) float32 tensor, model frame / radius;
    ``tree``: a cKDTree of ``model_points`` in float64. model_points_mm (Nm, 3) float64 and
    model_normals (Nm, 3): the same cloud in mm for the depth check. depth_m, K, mask: the
    observation (``depth_consistency``); tolerance_mm: ``consistency_tolerance_mm(diameter)``.
    Eq. 3 is N / sum of distances in radius units, so the score is comparable across poses of one
    instance, not across instances. ``obs_weights`` (No,) or None: Eq. 3 weighted per observed
    point (``waldo.hypotheses.eq3_scores``' ``weights_o``).
    """

    def __init__(
        self,
        obs_points: torch.Tensor,
        model_points: torch.Tensor,
        tree: cKDTree,
        model_points_mm: np.ndarray,
        model_normals: np.ndarray,
        centroid_mm: np.ndarray,
        radius_mm: float,
        depth_m: np.ndarray,
        K: np.ndarray,
        mask: np.ndarray,
        tolerance_mm: float,
        with_depth: bool = True,
        behind_weights: np.ndarray | None = None,
        obs_weights: np.ndarray | None = None,
    ) -> None:
        self.obs_points, self.model_points, self.tree = obs_points, model_points, tree
        self.model_points_mm, self.model_normals = model_points_mm, model_normals
        self.centroid_mm, self.radius_mm = centroid_mm, radius_mm
        self.depth_m, self.K, self.mask, self.tolerance_mm = depth_m, K, mask, tolerance_mm
        self.with_depth = with_depth
        self.behind_weights = behind_weights  # depth_consistency's: the occlusion tokens' vote, or None
        self.obs_weights = obs_weights  # (No,) weights of the observed points in Eq. 3 (the background tokens'), or None

    def to_normalised(self, R_cam_obj: np.ndarray, t_cam_obj_mm: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(H, 3, 3), (H, 3) camera-frame poses (mm) as float32 tensors in the normalised frame."""
        import torch

        R = np.asarray(R_cam_obj, dtype=np.float64).reshape(-1, 3, 3)
        t = (np.asarray(t_cam_obj_mm, dtype=np.float64).reshape(-1, 3) - self.centroid_mm) / self.radius_mm
        return torch.as_tensor(R, dtype=torch.float32), torch.as_tensor(t, dtype=torch.float32)

    def consistency(self, R: torch.Tensor, t: torch.Tensor) -> np.ndarray:
        """(H,) depth consistency of the poses (tensors, normalised units)."""
        return depth_consistency(
            R.double().cpu().numpy(), t.double().cpu().numpy() * self.radius_mm + self.centroid_mm,
            self.model_points_mm, self.model_normals, self.depth_m, self.K, self.mask, self.tolerance_mm,
            self.behind_weights,
        )

    def __call__(self, R: torch.Tensor, t: torch.Tensor, consistency: np.ndarray | None = None) -> torch.Tensor:
        """(H,) fit scores of the poses R (H, 3, 3), t (H, 3) (tensors, normalised units); with
        ``with_depth``, Eq. 3 times the squared depth consistency (``consistency`` when the
        caller already has it for these poses)."""
        import torch

        from waldo.hypotheses import eq3_scores

        R_c, t_c = R.float().cpu(), t.float().cpu()
        w = None if self.obs_weights is None else torch.as_tensor(np.asarray(self.obs_weights, dtype=np.float32))
        score = eq3_scores(R_c, t_c, self.obs_points, self.model_points, tree=self.tree, weights_o=w)
        if self.with_depth:
            c = self.consistency(R_c, t_c) if consistency is None else consistency
            score = score * torch.as_tensor(c, dtype=score.dtype) ** 2
        return score
