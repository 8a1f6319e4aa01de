"""The training objective (paper Sec. 3.3 "Training Objective", Eqs. 5-9).

Labels by nearest neighbour under the ground-truth pose: an observed point whose nearest model
point (after mapping it into the model frame with the GT pose) is closer than ``threshold``
(0.15 in radius-normalised units) gets that model point's index + 1, else 0 = background; a
model point whose nearest observed point is closer than the threshold gets that index + 1,
else 0 = occluded. The loss is a cross-entropy over each observation row of the assignment
scores (against every model column, the occlusion token's column 0 included) plus one over each
model column (against every observation row, the background token's row 0 included), summed
over every coarse and dense block.

Two additions, both switches in ``LossConfig``, address what limited a quick prototype:
* ``balance``: the rows labelled background and the rows labelled foreground each contribute
  half of a sample's row term (same for visible / occluded columns), so training cannot settle on
  "everything is background" when most points of a heavily occluded view are.
* symmetry-aware labels: with the object's symmetry transforms, labels are computed for every
  symmetric variant of the GT pose and each coarse block's loss takes the variant with the lowest
  loss (a "min over symmetric ground truths"), so symmetric shapes do not receive contradictory
  labels. Dense blocks start from the GT pose plus noise and are labelled under the GT pose.

Shapes: B samples, No / Nm points per side, S symmetry variants (identity first). All point
coordinates are in radius-normalised units: camera-frame observation points and model-frame
model points divided by the object radius, translations likewise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from waldo.errors import ConfigError

__all__ = [
    "LossConfig",
    "BlockLogits",
    "BlockLoss",
    "LossBreakdown",
    "correspondence_labels",
    "symmetry_transforms",
    "matching_loss",
    "multi_block_loss",
]


@dataclass(frozen=True)
class LossConfig:
    """Objective settings. ``threshold`` is in radius-normalised units (the paper's 0.15)."""

    threshold: float = 0.15
    balance: bool = True
    symmetry_aware: bool = True
    coarse_weight: float = 1.0
    dense_weight: float = 1.0
    # Weight of a token-free matching term: each foreground row's (column's) cross-entropy over the
    # model points (observed points) alone. The base rate cannot satisfy it, so matching is
    # rewarded from the first step (the token plateau, README). 0 = the paper's loss only.
    match_weight: float = 0.0

    def __post_init__(self) -> None:
        if not self.threshold > 0 or not math.isfinite(self.threshold):
            raise ConfigError(f"LossConfig.threshold={self.threshold}; pass a positive distance in radius units")
        if self.coarse_weight < 0 or self.dense_weight < 0 or self.match_weight < 0:
            raise ConfigError("LossConfig block and match weights must be >= 0")


@dataclass(frozen=True)
class BlockLogits:
    """One transformer block's assignment scores and the points they were computed on.

    logits: (B, No+1, Nm+1) scores before the softmax (the model's A / tau), row 0 = the
    background token, column 0 = the occlusion token (the same token in the shared layout).
    obs_index: (B, No) int64 indices into the full observation cloud; model_index: (B, Nm)
    into the full model cloud. stage: "coarse" or "dense".
    """

    logits: torch.Tensor
    obs_index: torch.Tensor
    model_index: torch.Tensor
    stage: str


@dataclass(frozen=True)
class BlockLoss:
    """Loss and accuracy proxies of one block (scalars as 0-d tensors; metrics detached)."""

    stage: str
    loss: torch.Tensor
    row_acc: torch.Tensor  # argmax of an observation row == its label (token included)
    fg_match_acc: torch.Tensor  # foreground rows whose argmax model point lies within the threshold
    bg_acc: torch.Tensor  # background rows whose argmax is the token
    fg_frac: torch.Tensor  # share of observation rows labelled foreground


@dataclass(frozen=True)
class LossBreakdown:
    """Total training loss and every block's share."""

    total: torch.Tensor
    blocks: tuple[BlockLoss, ...]

    def scalars(self) -> dict[str, float]:
        """Flat float dict for logging: total, coarse/dense sums, last block's accuracies."""
        out: dict[str, float] = {"loss": float(self.total.detach())}
        for stage in ("coarse", "dense"):
            stage_blocks = [b for b in self.blocks if b.stage == stage]
            if not stage_blocks:
                continue
            out[f"loss_{stage}"] = float(sum(float(b.loss.detach()) for b in stage_blocks))
            last = stage_blocks[-1]
            out[f"row_acc_{stage}"] = float(last.row_acc)
            out[f"fg_match_acc_{stage}"] = float(last.fg_match_acc)
            out[f"bg_acc_{stage}"] = float(last.bg_acc)
            out[f"fg_frac_{stage}"] = float(last.fg_frac)
        return out


def _check_points(name: str, x: torch.Tensor) -> None:
    if x.dim() != 3 or x.shape[-1] != 3:
        raise ConfigError(f"{name} must be (B, N, 3), got shape {tuple(x.shape)}")


@torch.no_grad()
def correspondence_labels(
    obs_pts: torch.Tensor,
    model_pts: torch.Tensor,
    R_cam_obj: torch.Tensor,
    t_cam_obj: torch.Tensor,
    threshold: float = 0.15,
    symmetries: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Nearest-neighbour labels under the GT pose (and each symmetric variant of it).

    obs_pts (B, No, 3) camera frame; model_pts (B, Nm, 3) model frame; R_cam_obj (B, 3, 3);
    t_cam_obj (B, 3); symmetries (B, S, 4, 4) model-frame transforms (identity first) or None.
    Returns obs_labels (B, S, No) and model_labels (B, S, Nm) int64 in [0, Nm] / [0, No]
    (0 = background / occluded, j + 1 = matched point j), and obs_in_model (B, S, No, 3): the
    observed points mapped into the model frame by each variant (for the accuracy proxy).
    """
    _check_points("obs_pts", obs_pts)
    _check_points("model_pts", model_pts)
    B = obs_pts.shape[0]
    if symmetries is None:
        symmetries = torch.eye(4, dtype=obs_pts.dtype, device=obs_pts.device).expand(B, 1, 4, 4)
    sym = symmetries.to(obs_pts.dtype)
    # Variant s is the pose T S_s, so observed points map to the model frame by S_s^-1 T^-1.
    p_obj = (obs_pts - t_cam_obj[:, None, :]) @ R_cam_obj  # (B, No, 3) = R^T (p - t)
    S_R = sym[:, :, :3, :3]
    S_t = sym[:, :, :3, 3]
    obs_in_model = (p_obj[:, None] - S_t[:, :, None, :]) @ S_R  # (B, S, No, 3)
    d = torch.cdist(obs_in_model, model_pts[:, None].expand(-1, sym.shape[1], -1, -1))  # (B, S, No, Nm)
    d_obs, nn_obs = d.min(dim=3)
    d_model, nn_model = d.min(dim=2)
    obs_labels = torch.where(d_obs < threshold, nn_obs + 1, torch.zeros_like(nn_obs))
    model_labels = torch.where(d_model < threshold, nn_model + 1, torch.zeros_like(nn_model))
    return obs_labels, model_labels, obs_in_model


def symmetry_transforms(
    discrete_mm: np.ndarray | None,
    continuous: Sequence[tuple[np.ndarray, np.ndarray]],
    radius_mm: float,
    continuous_steps: int = 24,
    max_count: int = 64,
) -> np.ndarray:
    """(S, 4, 4) float32 model-frame symmetry transforms in radius units, identity first.

    ``discrete_mm``: (D, 4, 4) BOP ``symmetries_discrete`` with translation in mm (identity may
    be absent). ``continuous``: BOP ``symmetries_continuous`` as (axis, offset_mm) pairs, each
    discretised into ``continuous_steps`` rotations. All combinations are formed (as the BOP
    toolkit does), then thinned evenly to at most ``max_count``.
    """
    if radius_mm <= 0:
        raise ConfigError(f"radius_mm={radius_mm}; pass the object's positive radius in mm")
    discrete = [np.eye(4)]
    if discrete_mm is not None:
        for T in np.asarray(discrete_mm, dtype=np.float64).reshape(-1, 4, 4):
            if not np.allclose(T, np.eye(4)):
                discrete.append(T)
    cont = [np.eye(4)]
    for axis, offset_mm in continuous[:1]:  # one continuous axis is all a rigid body can have
        axis = np.asarray(axis, dtype=np.float64)
        axis = axis / max(float(np.linalg.norm(axis)), 1e-12)
        offset = np.asarray(offset_mm, dtype=np.float64)
        for k in range(1, continuous_steps):
            R = _axis_angle(axis, 2.0 * math.pi * k / continuous_steps)
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = offset - R @ offset  # rotation about the axis through ``offset``
            cont.append(T)
    out = [c @ d for d in discrete for c in cont]
    if len(out) > max_count:
        keep = np.linspace(0, len(out) - 1, max_count).round().astype(int)
        out = [out[i] for i in np.unique(keep)]
    arr = np.stack(out)
    arr[:, :3, 3] /= radius_mm
    return arr.astype(np.float32)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    x, y, z = axis
    c, s = math.cos(angle), math.sin(angle)
    C = 1 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


def _balanced_ce(log_probs: torch.Tensor, labels: torch.Tensor, balance: bool) -> torch.Tensor:
    """Per-variant CE. log_probs (B, N, C); labels (B, S, N) -> (B, S) mean over points."""
    nll = -torch.gather(log_probs, 2, labels.transpose(1, 2)).transpose(1, 2)  # (B, S, N)
    if not balance:
        return nll.mean(dim=2)
    fg = (labels > 0).to(nll.dtype)
    bg = 1.0 - fg
    n_fg = fg.sum(dim=2)
    n_bg = bg.sum(dim=2)
    fg_term = (nll * fg).sum(dim=2) / n_fg.clamp_min(1.0)
    bg_term = (nll * bg).sum(dim=2) / n_bg.clamp_min(1.0)
    both = (n_fg > 0) & (n_bg > 0)
    return torch.where(both, 0.5 * (fg_term + bg_term), torch.where(n_fg > 0, fg_term, bg_term))


def _token_free_ce(logits: torch.Tensor, obs_labels: torch.Tensor, model_labels: torch.Tensor) -> torch.Tensor:
    """(B, S) mean CE of the foreground rows over model columns only, plus that of the visible
    columns over observed rows only (the token row and column left out)."""
    core = logits[:, 1:, 1:]
    row_lp = F.log_softmax(core, dim=2)  # (B, No, Nm)
    col_lp = F.log_softmax(core, dim=1).transpose(1, 2)  # (B, Nm, No)

    def side(lp: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        fg = (labels > 0).to(lp.dtype)  # (B, S, N)
        idx = (labels - 1).clamp_min(0)
        nll = -torch.gather(lp, 2, idx.transpose(1, 2)).transpose(1, 2)  # (B, S, N)
        return (nll * fg).sum(dim=2) / fg.sum(dim=2).clamp_min(1.0)

    return side(row_lp, obs_labels) + side(col_lp, model_labels)


def matching_loss(
    logits: torch.Tensor,
    obs_labels: torch.Tensor,
    model_labels: torch.Tensor,
    balance: bool = True,
    match_weight: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bidirectional CE (Eq. 5) of one assignment, per sample, minimised over symmetry variants.

    logits (B, No+1, Nm+1); obs_labels (B, S, No) in [0, Nm]; model_labels (B, S, Nm) in [0, No].
    Returns (loss (B,), chosen variant (B,) int64).
    """
    if logits.dim() != 3:
        raise ConfigError(f"logits must be (B, No+1, Nm+1), got shape {tuple(logits.shape)}")
    B, No1, Nm1 = logits.shape
    if obs_labels.shape[-1] != No1 - 1 or model_labels.shape[-1] != Nm1 - 1:
        raise ConfigError(
            f"labels ({tuple(obs_labels.shape)}, {tuple(model_labels.shape)}) do not match logits {tuple(logits.shape)}"
        )
    logits = logits.float()
    row_lp = F.log_softmax(logits[:, 1:, :], dim=2)  # each observed point vs all model columns + token
    col_lp = F.log_softmax(logits[:, :, 1:], dim=1).transpose(1, 2)  # each model point vs all rows + token
    per_variant = _balanced_ce(row_lp, obs_labels, balance) + _balanced_ce(col_lp, model_labels, balance)
    if match_weight > 0:
        per_variant = per_variant + match_weight * _token_free_ce(logits, obs_labels, model_labels)
    loss, variant = per_variant.min(dim=1)
    return loss, variant


@torch.no_grad()
def _block_metrics(
    logits: torch.Tensor, obs_labels: torch.Tensor, obs_in_model: torch.Tensor, model_pts: torch.Tensor, threshold: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Accuracy proxies for the chosen variant: obs_labels (B, No), obs_in_model (B, No, 3)."""
    pred = logits[:, 1:, :].argmax(dim=2)  # (B, No) in [0, Nm]
    row_acc = (pred == obs_labels).float().mean()
    fg = obs_labels > 0
    bg = ~fg
    pred_pts = torch.gather(model_pts, 1, (pred - 1).clamp_min(0)[..., None].expand(-1, -1, 3))
    close = (pred > 0) & ((pred_pts - obs_in_model).norm(dim=2) < threshold)
    nan = torch.tensor(float("nan"))
    fg_acc = close[fg].float().mean() if fg.any() else nan
    bg_acc = (pred[bg] == 0).float().mean() if bg.any() else nan
    return row_acc, fg_acc, bg_acc, fg.float().mean()


def multi_block_loss(
    blocks: Sequence[BlockLogits],
    obs_pts: torch.Tensor,
    model_pts: torch.Tensor,
    R_cam_obj: torch.Tensor,
    t_cam_obj: torch.Tensor,
    cfg: LossConfig,
    symmetries: torch.Tensor | None = None,
) -> LossBreakdown:
    """Eq. 9: the sum over every coarse and dense block of Eq. 5, with labels per block's points.

    obs_pts (B, Po, 3) / model_pts (B, Pm, 3): the full normalised clouds that the blocks'
    indices point into. R_cam_obj (B, 3, 3), t_cam_obj (B, 3) normalised. symmetries (B, S, 4, 4)
    or None; used by the coarse blocks when ``cfg.symmetry_aware`` (the dense stage is fed the
    GT pose plus noise, so it is labelled under the GT pose itself).
    """
    if not blocks:
        raise ConfigError("multi_block_loss got no blocks; the model must return its assignment scores")
    coarse_sym = symmetries if cfg.symmetry_aware else None
    total = obs_pts.new_zeros(())
    out: list[BlockLoss] = []
    label_cache: dict[tuple[int, int, str], tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = {}
    for block in blocks:
        if block.stage not in ("coarse", "dense"):
            raise ConfigError(f"block stage {block.stage!r}; expected 'coarse' or 'dense'")
        # Blocks of one stage share their sampled points: compute labels once per index set.
        key = (id(block.obs_index), id(block.model_index), block.stage)
        if key not in label_cache:
            o = torch.gather(obs_pts, 1, block.obs_index[..., None].expand(-1, -1, 3))
            m = torch.gather(model_pts, 1, block.model_index[..., None].expand(-1, -1, 3))
            # The dense stage starts from the GT pose plus noise, so its right answer is the GT
            # variant itself; only the coarse stage (pose-free) needs the min over symmetries.
            sym = coarse_sym if block.stage == "coarse" else None
            ol, ml, oim = correspondence_labels(o, m, R_cam_obj, t_cam_obj, cfg.threshold, sym)
            label_cache[key] = (ol, ml, oim, m)
        ol, ml, oim, m = label_cache[key]
        loss_b, variant = matching_loss(block.logits, ol, ml, cfg.balance, cfg.match_weight)
        weight = cfg.coarse_weight if block.stage == "coarse" else cfg.dense_weight
        loss = loss_b.mean()
        total = total + weight * loss
        ar = torch.arange(len(variant), device=variant.device)
        metrics = _block_metrics(block.logits.detach(), ol[ar, variant], oim[ar, variant], m, cfg.threshold)
        out.append(BlockLoss(block.stage, loss, *metrics))
    return LossBreakdown(total=total, blocks=tuple(out))
