"""Learning diagnostics on fixed validation sets (issue 12).

A ``ValidationSet`` is a fixed list of training samples (no augmentation) drawn once from a
world: the seen training objects, or the unseen test split (built outside waldo, which never
imports the simulator). ``evaluate`` runs the network over it without gradients and reports, per
block and per stage:

* ``corr_acc``: the share of foreground observed points whose arg-max model point (the token
  column left out) lies within ``0.1 x diameter`` (0.2 in radius units) of the true
  corresponding location, symmetry-aware (the best of the object's symmetric GT poses, per
  sample). A random model point scores about 0.03;
* ``bal_acc``: balanced foreground/background accuracy of the rows (observed points): the mean
  of the foreground recall (arg-max is a model point) and the background recall (arg-max is the
  token);
* ``occ_bal_acc`` / ``occ_auc``: how well the occlusion token separates the model points that are
  occluded (no observed point within the label threshold under the best symmetric variant) from
  the visible ones: the balanced accuracy of the columns' arg-max (token = occluded), and the
  area under the ROC curve of the column softmax's token probability, the P(occluded) that drives
  WALDO's dynamic sampling (0.5 = no information, whatever the share of occluded points);
* ``vis_frac``: the share of the stage's model points that are visible (have an observed point
  of the stage within the label threshold). The dense set is drawn as at inference, so its share
  under dynamic sampling against uniform sampling is what dynamic sampling gains. (Coarse and
  dense shares are not comparable: the stages' observed sets differ in density.)
* ``loss_frac``: the block's loss divided by its no-information level (the loss of a block that
  puts 1/2 on the token and spreads the rest evenly: ``2 ln 2 + (ln No + ln Nm) / 2``;
  ``waldo/train/README.md``, "The token plateau").

Each figure comes with its standard error over samples (``*_se``), so the size of a set can be
chosen for a target precision.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from waldo.augment import AugmentConfig
from waldo.config import WaldoConfig
from waldo.errors import ConfigError
from waldo.hypotheses import token_probabilities
from waldo.matching import TrainingSample, forward_train
from waldo.train.data import DataConfig, TrainingWorld, make_batch
from waldo.train.loss import LossConfig, correspondence_labels, matching_loss

__all__ = ["CORR_THRESHOLD", "METRICS_VERSION", "ValidationSet", "build_validation_set", "evaluate", "no_information_loss"]

#: 0.1 x diameter in radius-normalised units.
CORR_THRESHOLD = 0.2

#: Version of the metric definitions (2: ``corr_acc`` leaves the token column out; 3: adds
#: ``occ_bal_acc``, ``occ_auc`` and ``vis_frac``). Rows of an older version are re-evaluated where a run
#: validates the same step again.
METRICS_VERSION = 3


@dataclass(frozen=True)
class ValidationSet:
    """Fixed samples with their dense-stage starts and symmetries (see ``TrainBatch``)."""

    name: str
    samples: tuple[TrainingSample, ...]
    init_R: np.ndarray  # (N, 3, 3)
    init_t: np.ndarray  # (N, 3)
    symmetries: np.ndarray  # (N, S, 4, 4)

    def __len__(self) -> int:
        return len(self.samples)


def build_validation_set(
    world: TrainingWorld, name: str, size: int, seed: int, waldo_cfg: WaldoConfig, data_cfg: DataConfig, chunk: int = 8
) -> ValidationSet:
    """``size`` samples of ``world`` without augmentation, a pure function of (world, seed)."""
    if size < 1:
        raise ConfigError(f"validation set {name!r}: size must be >= 1, got {size}")
    # every sample keeps its prior: the figures stay comparable across runs that withhold it in training
    cfg = dataclasses.replace(data_cfg, batch_size=chunk, frames_reuse=1, p_withhold_prior=0.0)
    aug = AugmentConfig.preset("none")
    samples, init_R, init_t, syms = [], [], [], []
    for step in range(math.ceil(size / chunk)):
        b = make_batch(world, step, seed, waldo_cfg, cfg, aug)
        samples += list(b.samples)
        init_R.append(b.init_R)
        init_t.append(b.init_t)
        syms += list(b.symmetries)
    S = max(len(s) for s in syms)
    sym = np.tile(np.eye(4, dtype=np.float32), (len(syms), S, 1, 1))
    for i, s in enumerate(syms):
        sym[i, : len(s)] = s
    return ValidationSet(
        name=name,
        samples=tuple(samples[:size]),
        init_R=np.concatenate(init_R)[:size],
        init_t=np.concatenate(init_t)[:size],
        symmetries=sym[:size],
    )


def no_information_loss(n_obs: int, n_model: int) -> float:
    """Balanced bidirectional CE of a block that knows only the base rate (nats)."""
    return 2.0 * math.log(2.0) + 0.5 * (math.log(n_obs) + math.log(n_model))


def _per_sample_metrics(
    logits: torch.Tensor, model: torch.Tensor, obs_labels: torch.Tensor, model_labels: torch.Tensor,
    obs_in_model: torch.Tensor, balance: bool,
) -> dict[str, torch.Tensor]:
    """(B,) per-sample loss, corr_acc (NaN without foreground) and bal_acc of one block, given the
    labels of its point sets (``correspondence_labels``, shared by the blocks of a stage)."""
    loss, _ = matching_loss(logits, obs_labels, model_labels, balance)
    pred = logits[:, 1:, :].argmax(dim=2)  # (B, No) in [0, Nm]; 0 = token
    # the arg-max *model point* (token excluded): the matching quality, apart from the token decision
    # that bal_acc measures (at the token plateau every row's overall arg-max is the token)
    match = logits[:, 1:, 1:].argmax(dim=2)  # (B, No) in [0, Nm)
    match_pts = torch.gather(model, 1, match[..., None].expand(-1, -1, 3))  # (B, No, 3)
    fg = obs_labels > 0  # (B, S, No)
    close = (match_pts[:, None] - obs_in_model).norm(dim=-1) < CORR_THRESHOLD
    n_fg = fg.sum(dim=2).float()
    acc_v = (close & fg).sum(dim=2).float() / n_fg.clamp_min(1.0)  # (B, S)
    acc_v = torch.where(n_fg > 0, acc_v, torch.full_like(acc_v, -1.0))
    corr = acc_v.max(dim=1).values  # the best symmetric variant
    corr = torch.where(corr < 0, torch.full_like(corr, float("nan")), corr)
    fg0 = fg[:, 0]  # the GT variant for the fg/bg split (symmetric variants agree on it up to noise)
    bg0 = ~fg0
    rec_fg = ((pred > 0) & fg0).sum(1).float() / fg0.sum(1).clamp_min(1).float()
    rec_bg = ((pred == 0) & bg0).sum(1).float() / bg0.sum(1).clamp_min(1).float()
    has_both = fg0.any(1) & bg0.any(1)
    bal = torch.where(has_both, 0.5 * (rec_fg + rec_bg), torch.where(fg0.any(1), rec_fg, rec_bg))
    # the model points' labels under the symmetric variant the matches fit best (a symmetric
    # object's visible half depends on the variant)
    variant = acc_v.argmax(dim=1)
    visible = torch.gather(model_labels, 1, variant[:, None, None].expand(-1, 1, model_labels.shape[2]))[:, 0] > 0
    occ_bal, occ_auc = _occlusion_metrics(logits, ~visible)
    return {
        "loss": loss, "corr_acc": corr, "bal_acc": bal, "occ_bal_acc": occ_bal, "occ_auc": occ_auc,
        "vis_frac": visible.float().mean(1),
    }


def _occlusion_metrics(logits: torch.Tensor, occluded: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,) balanced accuracy and ROC AUC of the model-side occlusion token against ``occluded``
    (B, Nm) bool, NaN where a sample's model points are all visible or all occluded."""
    visible = ~occluded
    col_pred_occ = logits[:, :, 1:].argmax(dim=1) == 0  # (B, Nm): the token row wins the column
    rec_occ = (col_pred_occ & occluded).sum(1).float() / occluded.sum(1).clamp_min(1).float()
    rec_vis = (~col_pred_occ & visible).sum(1).float() / visible.sum(1).clamp_min(1).float()
    _, p_occ = token_probabilities(logits.float())  # (B, Nm): the P(occluded) dynamic sampling reads
    # Mann-Whitney: the probability that an occluded point scores above a visible one (ties count half)
    ranks = _average_ranks(p_occ)
    n_occ, n_vis = occluded.sum(1).double(), visible.sum(1).double()
    u = (ranks.double() * occluded).sum(1) - n_occ * (n_occ + 1) / 2
    both = (n_occ > 0) & (n_vis > 0)
    nan = torch.full_like(rec_occ, float("nan"))
    auc = torch.where(both, (u / (n_occ * n_vis).clamp_min(1)).float(), nan)
    return torch.where(both, 0.5 * (rec_occ + rec_vis), nan), auc


def _average_ranks(x: torch.Tensor) -> torch.Tensor:
    """(B, N) 1-based ranks along dim 1, ties given their average rank."""
    sorted_x, order = torch.sort(x, dim=1)
    n = x.shape[1]
    pos = torch.arange(1, n + 1, dtype=torch.float64, device=x.device).expand_as(sorted_x)
    # the first and last position of each run of equal values, by cumulative max / min
    new_run = torch.ones_like(sorted_x, dtype=torch.bool)
    new_run[:, 1:] = sorted_x[:, 1:] != sorted_x[:, :-1]
    start = torch.where(new_run, pos, torch.zeros_like(pos)).cummax(dim=1).values
    end_run = torch.ones_like(new_run)
    end_run[:, :-1] = new_run[:, 1:]
    end = torch.where(end_run, pos, torch.full_like(pos, float(n + 1))).flip(1).cummin(dim=1).values.flip(1)
    ranks = torch.empty_like(pos)
    ranks.scatter_(1, order, 0.5 * (start + end))
    return ranks


def _mean_se(x: np.ndarray) -> tuple[float, float]:
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return math.nan, math.nan
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else math.nan


@torch.no_grad()
def evaluate(
    net: torch.nn.Module,
    vset: ValidationSet,
    waldo_cfg: WaldoConfig,
    loss_cfg: LossConfig,
    device: torch.device | str = "cpu",
    seed: int = 0,
    chunk: int = 4,
    with_dense: bool = True,
) -> dict[str, float]:
    """Diagnostics of ``net`` on ``vset``: keys ``<stage>_<metric>`` (the stage's last block),
    ``<stage>_b<i>_<metric>`` (every block, 1-based) and ``*_se`` standard errors.
    ``with_dense=False``: the coarse stage only (no ``dense_*`` keys), for probes."""
    was_training = net.training
    net.eval()
    rng = np.random.default_rng([seed, 11])
    per: dict[str, list[np.ndarray]] = {}
    sizes: dict[str, tuple[int, int]] = {}
    try:
        for i in range(0, len(vset), chunk):
            samples = list(vset.samples[i : i + chunk])
            out = forward_train(
                net, samples, vset.init_R[i : i + chunk], vset.init_t[i : i + chunk], waldo_cfg, rng, device, with_dense=with_dense
            )
            obs_all = torch.as_tensor(np.stack([s.obs.points for s in samples]), dtype=torch.float32, device=device)
            model_all = torch.as_tensor(np.stack([s.model.points for s in samples]), dtype=torch.float32, device=device)
            R = torch.as_tensor(np.stack([s.R_gt for s in samples]), dtype=torch.float32, device=device)
            t = torch.as_tensor(np.stack([s.t_gt for s in samples]), dtype=torch.float32, device=device)
            sym = torch.as_tensor(vset.symmetries[i : i + chunk], dtype=torch.float32, device=device)
            stages = [("coarse", out.coarse_logits, out.obs_coarse_idx, out.model_coarse_idx)]
            if with_dense:
                stages.append(("dense", out.dense_logits, out.obs_dense_idx, out.model_dense_idx))
            for stage, logits_list, oi, mi in stages:
                oi_t = torch.as_tensor(oi, dtype=torch.long, device=device)
                mi_t = torch.as_tensor(mi, dtype=torch.long, device=device)
                obs = torch.gather(obs_all, 1, oi_t[..., None].expand(-1, -1, 3))
                model = torch.gather(model_all, 1, mi_t[..., None].expand(-1, -1, 3))
                # coarse: pose-free, so symmetry-aware; dense starts from the GT pose (+ noise)
                s = sym if (stage == "coarse" and loss_cfg.symmetry_aware) else None
                sizes[stage] = (oi.shape[1], mi.shape[1])
                labels = correspondence_labels(obs, model, R, t, loss_cfg.threshold, s)  # the stage's blocks share points
                for b, logits in enumerate(logits_list, start=1):
                    for k, v in _per_sample_metrics(logits.float(), model, *labels, loss_cfg.balance).items():
                        per.setdefault(f"{stage}_b{b}_{k}", []).append(v.cpu().numpy())
    finally:
        net.train(was_training)
    result: dict[str, float] = {"samples": float(len(vset)), "metrics_version": float(METRICS_VERSION)}
    for key, chunks in per.items():
        values = np.concatenate(chunks).astype(np.float64)
        stage = key.split("_")[0]
        if key.endswith("_loss"):
            values = values / no_information_loss(*sizes[stage])
            key = key[: -len("_loss")] + "_loss_frac"
        mean, se = _mean_se(values)
        result[key], result[key + "_se"] = mean, se
    for stage in ("coarse", "dense"):
        last = max((int(k.split("_")[1][1:]) for k in result if k.startswith(f"{stage}_b")), default=0)
        for metric in ("corr_acc", "bal_acc", "occ_bal_acc", "occ_auc", "vis_frac", "loss_frac"):
            if last:
                result[f"{stage}_{metric}"] = result[f"{stage}_b{last}_{metric}"]
                result[f"{stage}_{metric}_se"] = result[f"{stage}_b{last}_{metric}_se"]
    return result
