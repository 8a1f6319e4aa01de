"""Poses from assignments: coarse multi-hypothesis generation (sample correspondence triplets,
SVD per sample, Eq. 3 score, top K) and the dense stage's weighted-SVD pose with its confidence.

All points here are in normalised units (mm / object radius); poses map model points into the
(centred) observation frame: p_obs = R p_model + t.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from waldo.geometry import weighted_procrustes
from waldo.model.layers import dual_softmax

__all__ = ["Hypotheses", "token_probabilities", "best_fitting", "coarse_hypotheses", "eq3_scores", "DensePose", "pose_from_assignment"]


@dataclass(frozen=True)
class Hypotheses:
    """K pose hypotheses, best first: R (K, 3, 3), t (K, 3) float32 tensors, scores (K,) (Eq. 3)."""

    R: torch.Tensor
    t: torch.Tensor
    scores: torch.Tensor


def token_probabilities(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Background probability of each observed point and occlusion probability of each model point.

    logits: (B, 1+No, 1+Nm). Returns (B, No), (B, Nm). The row softmax of observed point i gives
    P(i matches the model-side token) = P(background); the column softmax of model point j gives
    P(j matches the observation-side token) = P(occluded). (The dual-softmax product of Eq. 2 is
    not normalised per point, so the single-direction softmax is used as the probability.)
    """
    p_bg = torch.softmax(logits, dim=2)[:, 1:, 0]
    p_oc = torch.softmax(logits, dim=1)[:, 0, 1:]
    return p_bg, p_oc


def eq3_scores(
    R: torch.Tensor,
    t: torch.Tensor,
    pts_o: torch.Tensor,
    pts_m: torch.Tensor,
    fg_o: torch.Tensor | None = None,
    tree: cKDTree | None = None,
    weights_o: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eq. 3: s = N / sum_i min_j |R p_m_j + t - p_o_i| over the (foreground) observed coarse points.

    R (H, 3, 3), t (H, 3), pts_o (No, 3), pts_m (Nm, 3), fg_o (No,) bool (None = all); ``tree``:
    a prebuilt ``cKDTree`` of ``pts_m`` (built here when None). weights_o (No,) >= 0 or None: a
    weighted Eq. 3, sum_i w_i / sum_i w_i d_i (None: every point alike). Returns (H,).
    (The paper prints R(p_m - t); p_obs = R p_m + t is the pose convention used everywhere here.)
    """
    if fg_o is not None and fg_o.any():
        pts_o = pts_o[fg_o]
        weights_o = None if weights_o is None else weights_o[fg_o]
    # distances are rigid-invariant: move the observed points into the model frame instead and
    # query one k-d tree of the model points (far cheaper than H dense distance matrices)
    in_model = ((pts_o[None] - t[:, None]) @ R).reshape(-1, 3)  # rows of R^T (p - t)
    tree = tree if tree is not None else cKDTree(pts_m.double().numpy())
    # as many query threads as torch may use (1 in sweep workers, which share the cores)
    d, _ = tree.query(in_model.double().numpy(), k=1, workers=torch.get_num_threads())
    d = torch.as_tensor(d, dtype=R.dtype).view(len(R), -1)
    if weights_o is not None:
        w = weights_o.to(d.dtype)
        return w.sum() / (d * w[None]).sum(dim=1).clamp_min(1e-9)
    return pts_o.shape[0] / d.sum(dim=1).clamp_min(1e-9)


def best_fitting(sets: list[Hypotheses], fits: torch.Tensor, k: int) -> tuple[Hypotheses, torch.Tensor]:
    """The ``k`` hypotheses of ``sets`` (pooled in order) with the highest ``fits`` (H,), best
    first, and their fits.

    Hypotheses drawn from different assignments need one scale to be compared on, which their
    own scores (Eq. 3 over each assignment's foreground coarse points) are not: the pipeline
    passes its fit score, Eq. 3 over every observed point against the whole model cloud.
    """
    R = torch.cat([h.R for h in sets]) if sets else None
    if k < 1 or R is None or len(fits) != len(R):
        raise ValueError(
            f"best_fitting: need k >= 1 and one fit per pooled hypothesis (k={k}, {len(sets)} sets, "
            f"{0 if R is None else len(R)} hypotheses, {len(fits)} fits)"
        )
    t = torch.cat([h.t for h in sets])
    scores = torch.cat([h.scores for h in sets])
    order = torch.argsort(fits, descending=True, stable=True)[:k]
    return Hypotheses(R=R[order], t=t[order], scores=scores[order]), fits[order]


def coarse_hypotheses(
    logits: torch.Tensor,
    pts_o: torch.Tensor,
    pts_m: torch.Tensor,
    k: int,
    generator: torch.Generator,
    n_samples: int = 6000,
    n_keep: int = 300,
    power: float = 1.5,
    min_sep_deg: float = 10.0,
    min_sep_t: float = 0.1,
    fg_threshold: float = 0.5,
) -> Hypotheses:
    """Top-K hypotheses from one coarse assignment.

    logits: (1+No, 1+Nm) of one instance; pts_o (No, 3), pts_m (Nm, 3). ``n_samples`` triplets of
    correspondences are drawn in proportion to the dual-softmax assignment ** ``power``; each is
    solved by SVD; the ``n_keep`` with the lowest triplet residual are scored by Eq. 3 on the
    foreground observed points (P(bg) < ``fg_threshold``); the best K that differ by at least
    ``min_sep_deg`` or ``min_sep_t`` from every better one are kept (fewer only if not enough
    distinct ones exist, then the best is repeated).
    """
    S = dual_softmax(logits[None])[0]
    corr = S[1:, 1:].clamp_min(0) ** power
    No, Nm = corr.shape
    flat = corr.reshape(-1)
    if not torch.isfinite(flat).all() or flat.sum() <= 0:
        flat = torch.ones_like(flat)
    draws = torch.multinomial(flat, n_samples * 3, replacement=True, generator=generator).view(n_samples, 3)
    io, im = draws // Nm, draws % Nm
    src = pts_m[im]  # (n, 3, 3)
    dst = pts_o[io]
    R, t = weighted_procrustes(src, dst)
    resid = torch.linalg.norm(src @ R.transpose(1, 2) + t[:, None] - dst, dim=-1).mean(1)
    # degenerate triplets (repeated or collinear points) fit anything: push them to the back
    area = torch.linalg.norm(torch.cross(dst[:, 1] - dst[:, 0], dst[:, 2] - dst[:, 0], dim=-1), dim=-1)
    resid = torch.where(area < 1e-4, torch.full_like(resid, float("inf")), resid)
    keep = torch.argsort(resid)[: min(n_keep, n_samples)]
    R, t = R[keep], t[keep]
    p_bg = torch.softmax(logits, dim=1)[1:, 0]
    scores = eq3_scores(R, t, pts_o, pts_m, p_bg < fg_threshold)
    order = torch.argsort(scores, descending=True)
    R_o, t_o = R[order], t[order]
    # pairwise "too similar" matrix of the ranked candidates, then a greedy pass in numpy
    cos = ((torch.einsum("aij,bij->ab", R_o, R_o) - 1.0) / 2.0).numpy()
    dt = torch.cdist(t_o[None], t_o[None])[0].numpy()
    similar = (cos > np.cos(np.radians(min_sep_deg))) & (dt < min_sep_t)
    chosen: list[int] = []
    for rank in range(len(order)):
        if not chosen or not similar[rank, chosen].any():
            chosen.append(rank)
            if len(chosen) == k:
                break
    while len(chosen) < k:
        chosen.append(chosen[0])
    chosen = order[torch.tensor(chosen)].tolist()
    sel = torch.tensor(chosen)
    return Hypotheses(R=R[sel], t=t[sel], scores=scores[sel])


@dataclass(frozen=True)
class DensePose:
    """Refined poses of a batch of hypotheses: R (B, 3, 3), t (B, 3), confidence (B,) in [0, 1]."""

    R: torch.Tensor
    t: torch.Tensor
    confidence: torch.Tensor
    fg_fraction: torch.Tensor
    inlier_fraction: torch.Tensor


def pose_from_assignment(
    logits: torch.Tensor,
    pts_o: torch.Tensor,
    pts_m: torch.Tensor,
    inlier_threshold: float = 0.1,
    svd_weights: str = "foreground",
    correspondence: str = "mean",
    trim_iters: int = 0,
) -> DensePose:
    """Weighted SVD on the soft dense assignment, and a pose confidence.

    logits: (B, 1+No, 1+Nm); pts_o: (B, No, 3) observed points in the observation frame (NOT
    moved by the hypothesis); pts_m: (B, Nm, 3) model points. Each observed point i whose best
    match is not the token is foreground; its correspondence is the assignment-weighted mean of
    the model points, weighted by its best assignment value. Confidence = foreground fraction x
    inlier fraction (foreground points whose residual under the solved pose is below
    ``inlier_threshold``), as SAM-6D's pose score.

    ``svd_weights``: ``"foreground"`` (as SAM-6D) solves on the foreground points only;
    ``"soft"`` on every observed point weighted by its best assignment value, so a point whose
    mass sits mostly on the token counts little but not nothing. With fewer than 3 foreground
    points (no rotation is determined by them) "foreground" falls back to "soft".

    ``correspondence``: ``"mean"`` (as SAM-6D) takes the assignment-weighted mean of the model
    points, which a mass spread over a curved patch pulls inside the surface; ``"argmax"`` takes
    the best model point itself. ``trim_iters``: re-solves on the points whose residual under the
    last pose is below ``inlier_threshold`` (kept only where at least 3 such points remain), so
    gross mismatches stop pulling the pose.
    """
    S = dual_softmax(logits)
    rows = S[:, 1:, :]  # (B, No, 1+Nm)
    best = rows.argmax(dim=2)
    fg = best > 0
    corr = rows[:, :, 1:]
    if correspondence == "mean":
        mass = corr.sum(dim=2, keepdim=True).clamp_min(1e-12)
        m_hat = (corr / mass) @ pts_m  # (B, No, 3)
    elif correspondence == "argmax":
        m_hat = torch.gather(pts_m, 1, corr.argmax(dim=2)[..., None].expand(-1, -1, 3))
    else:
        raise ValueError(f"correspondence={correspondence!r}; expected 'mean' or 'argmax'")
    best_mass = corr.max(dim=2).values
    soft = best_mass + 1e-6
    if svd_weights == "soft":
        w = soft
    elif svd_weights == "foreground":
        w = best_mass * fg
        # too few foreground points to fix a rotation: a (low-confidence) fit on every point
        few = fg.sum(dim=1) < 3
        if few.any():
            w = torch.where(few[:, None], soft, w)
    else:
        raise ValueError(f"svd_weights={svd_weights!r}; expected 'foreground' or 'soft'")
    def residuals(R_: torch.Tensor, t_: torch.Tensor) -> torch.Tensor:
        return torch.linalg.norm(m_hat @ R_.transpose(1, 2) + t_[:, None] - pts_o, dim=-1)

    R, t = weighted_procrustes(m_hat, pts_o, w)
    resid = residuals(R, t)
    for _ in range(trim_iters):
        inl = resid < inlier_threshold
        enough = ((w > 1e-6) & inl).sum(dim=1) >= 3
        R_in, t_in = weighted_procrustes(m_hat, pts_o, w * inl)
        R = torch.where(enough[:, None, None], R_in, R)
        t = torch.where(enough[:, None], t_in, t)
        resid = residuals(R, t)
    fg_f = fg.float()
    fg_fraction = fg_f.mean(dim=1)
    inlier_fraction = ((resid < inlier_threshold).float() * fg_f).sum(1) / fg_f.sum(1).clamp_min(1.0)
    return DensePose(R=R, t=t, confidence=fg_fraction * inlier_fraction, fg_fraction=fg_fraction, inlier_fraction=inlier_fraction)
