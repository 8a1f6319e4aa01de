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
* ``bg_auc``: the ROC AUC of the row softmax's token probability, P(background), against the
  observed points' background label (the observation-side token's ranking; 0.5 = no information);
* ``loss_frac``: the block's loss divided by its no-information level (the loss of a block that
  puts 1/2 on the token and spreads the rest evenly: ``2 ln 2 + (ln No + ln Nm) / 2``;
  ``waldo/train/README.md``, "The token plateau").

A network that reads the registration prior (``matcher.registration_prior``) gets its coarse logits
from the prior's Fourier features and kernel as well as from what it learnt, and where the prior is
right the kernel alone makes the arg-max right. So every figure above is also reported with the
prior withheld, ``<metric>_no_prior``: the same samples, the same point draws, each sample's prior
replaced by ``NO_PRIOR``, exactly as the estimator's prior-free coarse pass runs (its features are
zero and its kernel adds nothing). Beside them, per stage:

* ``corr_acc_prior``: ``corr_acc`` again (with the prior), under its own name for tables;
* ``corr_acc_prior_only``: the prior's own correspondences: each observed point of the stage matched to
  the stage's model point nearest to R^T (p - t) under the prior's pose, scored as ``corr_acc``
  (a sample whose prior failed scores 0: the prior implies no correspondence);
* ``prior_found_frac`` (one per set): the share of samples whose prior registered.

The samples' priors are computed when the set is built, with the config it is built with: build
it with ``diagnostics_config`` so they are the presets' recipe, the prior the estimator runs.

Each figure comes with its standard error over samples (``*_se``), so the size of a set can be
chosen for a target precision.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from waldo.config import PipelineConfig, WaldoConfig, preset
from waldo.errors import ConfigError
from waldo.hypotheses import token_probabilities
from waldo.model.network import WaldoNet
from waldo.prior import NO_PRIOR, RegistrationPrior
from waldo.train.augment import AugmentConfig
from waldo.train.data import DataConfig, TrainingWorld, make_batch
from waldo.train.loss import LossConfig, correspondence_labels, matching_loss
from waldo.train.samples import TrainingSample, forward_train

__all__ = [
    "CORR_THRESHOLD", "METRICS", "METRICS_VERSION", "PRIOR_RECIPE_FIELDS", "ValidationSet", "build_validation_set",
    "describe_corr", "diagnostics_config", "evaluate", "no_information_loss", "sample_settings",
]

#: 0.1 x diameter in radius-normalised units.
CORR_THRESHOLD = 0.2

#: Version of the metric definitions (2: ``corr_acc`` leaves the token column out; 3: adds
#: ``occ_bal_acc``, ``occ_auc`` and ``vis_frac``; 4: adds ``bg_auc``, every metric with the prior
#: withheld (``*_no_prior``), ``corr_acc_prior`` / ``corr_acc_prior_only`` and ``prior_found_frac``, and
#: the sets' priors follow the presets' recipe). Rows of an older version are re-evaluated where a run
#: validates the same step again.
METRICS_VERSION = 4

#: The per-block metrics, each also as ``<metric>_no_prior``.
METRICS: tuple[str, ...] = ("corr_acc", "bal_acc", "bg_auc", "occ_bal_acc", "occ_auc", "vis_frac", "loss_frac")

#: The pipeline fields that decide a sample's registration prior (``waldo.matching.observation_prior``).
PRIOR_RECIPE_FIELDS: tuple[str, ...] = ("prior_runs", "prior_registration", "prior_normals", "prior_normal_radius")


def diagnostics_config(run_config: WaldoConfig, preset_name: str) -> WaldoConfig:
    """``run_config`` with the registration prior's recipe of the preset ``preset_name``: the
    network and its sampling as the run has them, the prior as the estimator computes it. A run's
    stored config keeps the recipe it started with (the shipped networks': one "compact" prior),
    which the presets have since left."""
    recipe = preset(preset_name).pipeline
    return run_config.replace(**{f"pipeline.{k}": getattr(recipe, k) for k in PRIOR_RECIPE_FIELDS})


def sample_settings(config: WaldoConfig) -> tuple[object, ...]:
    """What of ``config`` a validation sample depends on (``waldo.matching.build_training_sample``:
    the crop size, the clouds' sizes and descriptors, the radius filter, the prior and its recipe):
    configs with equal settings build the same samples from the same world and seed, so they can
    share one set."""
    p: PipelineConfig = config.pipeline
    return (
        config.backbone.image_size, config.matcher.descriptor_radii, config.matcher.registration_prior,
        p.observed_points, p.model_points, p.radius_filter_scale, *(getattr(p, k) for k in PRIOR_RECIPE_FIELDS),
    )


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
    world: TrainingWorld, name: str, size: int, seed: int, waldo_cfg: WaldoConfig, data_cfg: DataConfig, chunk: int = 8,
    progress: bool = False,
) -> ValidationSet:
    """``size`` samples of ``world`` without augmentation, a pure function of (world, seed); the
    first ``n`` samples of a larger set are the set of size ``n``. Each sample's prior is computed
    with ``waldo_cfg``'s recipe (``diagnostics_config`` gives the presets')."""
    from tqdm import tqdm

    if size < 1:
        raise ConfigError(f"validation set {name!r}: size must be >= 1, got {size}")
    # every sample keeps its prior and is drawn afresh: the figures stay comparable across runs that
    # withhold it or echo samples in training
    cfg = dataclasses.replace(data_cfg, batch_size=chunk, frames_reuse=1, p_withhold_prior=0.0, echo=1)
    aug = AugmentConfig.preset("none")
    samples, init_R, init_t, syms = [], [], [], []
    with tqdm(total=size, desc=f"validation set {name}", unit="sample", disable=not progress) as bar:
        for step in range(math.ceil(size / chunk)):
            b = make_batch(world, step, seed, waldo_cfg, cfg, aug)
            samples += list(b.samples)
            init_R.append(b.init_R)
            init_t.append(b.init_t)
            syms += list(b.symmetries)
            bar.update(min(chunk, size - bar.n))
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


def _corr_acc(
    match: torch.Tensor, model: torch.Tensor, obs_labels: torch.Tensor, obs_in_model: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,) share of foreground observed points whose matched model point (``match`` (B, No)
    indices into ``model`` (B, Nm, 3)) lies within ``CORR_THRESHOLD`` of the true location, under
    the best symmetric variant (NaN without foreground), and (B,) that variant's index."""
    match_pts = torch.gather(model, 1, match[..., None].expand(-1, -1, 3))  # (B, No, 3)
    fg = obs_labels > 0  # (B, S, No)
    close = (match_pts[:, None] - obs_in_model).norm(dim=-1) < CORR_THRESHOLD
    n_fg = fg.sum(dim=2).float()
    acc_v = (close & fg).sum(dim=2).float() / n_fg.clamp_min(1.0)  # (B, S)
    acc_v = torch.where(n_fg > 0, acc_v, torch.full_like(acc_v, -1.0))
    corr = acc_v.max(dim=1).values  # the best symmetric variant
    return torch.where(corr < 0, torch.full_like(corr, float("nan")), corr), acc_v.argmax(dim=1)


def _per_sample_metrics(
    logits: torch.Tensor, model: torch.Tensor, obs_labels: torch.Tensor, model_labels: torch.Tensor,
    obs_in_model: torch.Tensor, balance: bool, no_info: float,
) -> dict[str, torch.Tensor]:
    """(B,) per-sample ``METRICS`` of one block (corr_acc NaN without foreground), given the
    labels of its point sets (``correspondence_labels``, shared by the blocks of a stage) and the
    stage's no-information loss."""
    loss, _ = matching_loss(logits, obs_labels, model_labels, balance)
    pred = logits[:, 1:, :].argmax(dim=2)  # (B, No) in [0, Nm]; 0 = token
    # the arg-max *model point* (token excluded): the matching quality, apart from the token decision
    # that bal_acc measures (at the token plateau every row's overall arg-max is the token)
    corr, variant = _corr_acc(logits[:, 1:, 1:].argmax(dim=2), model, obs_labels, obs_in_model)
    fg0 = obs_labels[:, 0] > 0  # the GT variant for the fg/bg split (symmetric variants agree on it up to noise)
    bg0 = ~fg0
    rec_fg = ((pred > 0) & fg0).sum(1).float() / fg0.sum(1).clamp_min(1).float()
    rec_bg = ((pred == 0) & bg0).sum(1).float() / bg0.sum(1).clamp_min(1).float()
    has_both = fg0.any(1) & bg0.any(1)
    bal = torch.where(has_both, 0.5 * (rec_fg + rec_bg), torch.where(fg0.any(1), rec_fg, rec_bg))
    p_bg, p_occ = token_probabilities(logits.float())
    # the model points' labels under the symmetric variant the matches fit best (a symmetric
    # object's visible half depends on the variant)
    visible = torch.gather(model_labels, 1, variant[:, None, None].expand(-1, 1, model_labels.shape[2]))[:, 0] > 0
    occ_bal, occ_auc = _occlusion_metrics(logits, ~visible)
    return {
        "corr_acc": corr, "bal_acc": bal, "bg_auc": _roc_auc(p_bg, bg0), "occ_bal_acc": occ_bal, "occ_auc": occ_auc,
        "vis_frac": visible.float().mean(1), "loss_frac": loss / no_info,
    }


def _prior_only_corr(
    priors: list[RegistrationPrior | None], obs: torch.Tensor, model: torch.Tensor, obs_labels: torch.Tensor,
    obs_in_model: torch.Tensor,
) -> torch.Tensor:
    """(B,) ``corr_acc`` of the correspondences the priors' poses imply: each observed point
    (B, No, 3) matched to the model point (B, Nm, 3) nearest to R^T (p - t). A failed prior
    scores 0 (it implies none), a missing one (a network without a prior) NaN."""
    found = [p is not None and p.found for p in priors]
    R = torch.as_tensor(np.stack([p.R if f and p is not None else np.eye(3) for p, f in zip(priors, found, strict=True)]), dtype=obs.dtype, device=obs.device)
    t = torch.as_tensor(np.stack([p.t if f and p is not None else np.zeros(3) for p, f in zip(priors, found, strict=True)]), dtype=obs.dtype, device=obs.device)
    in_model = (obs - t[:, None]) @ R  # rows of R^T (p - t)
    corr, _ = _corr_acc(torch.cdist(in_model, model).argmin(dim=2), model, obs_labels, obs_in_model)
    failed = torch.as_tensor([p is not None and not p.found for p in priors], device=obs.device)
    missing = torch.as_tensor([p is None for p in priors], device=obs.device)
    corr = torch.where(failed & ~torch.isnan(corr), torch.zeros_like(corr), corr)
    return torch.where(missing, torch.full_like(corr, float("nan")), corr)


def _occlusion_metrics(logits: torch.Tensor, occluded: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,) balanced accuracy and ROC AUC of the model-side occlusion token against ``occluded``
    (B, Nm) bool, NaN where a sample's model points are all visible or all occluded."""
    visible = ~occluded
    col_pred_occ = logits[:, :, 1:].argmax(dim=1) == 0  # (B, Nm): the token row wins the column
    rec_occ = (col_pred_occ & occluded).sum(1).float() / occluded.sum(1).clamp_min(1).float()
    rec_vis = (~col_pred_occ & visible).sum(1).float() / visible.sum(1).clamp_min(1).float()
    _, p_occ = token_probabilities(logits.float())  # (B, Nm): the P(occluded) dynamic sampling reads
    auc = _roc_auc(p_occ, occluded)
    return torch.where(torch.isnan(auc), auc, 0.5 * (rec_occ + rec_vis)), auc


def _roc_auc(scores: torch.Tensor, positive: torch.Tensor) -> torch.Tensor:
    """(B,) ROC AUC of ``scores`` (B, N) against ``positive`` (B, N) bool, NaN where a sample has
    no positive or no negative. Mann-Whitney: the probability that a positive scores above a
    negative (ties count half)."""
    ranks = _average_ranks(scores)
    n_pos, n_neg = positive.sum(1).double(), (~positive).sum(1).double()
    u = (ranks.double() * positive).sum(1) - n_pos * (n_pos + 1) / 2
    both = (n_pos > 0) & (n_neg > 0)
    return torch.where(both, (u / (n_pos * n_neg).clamp_min(1)).float(), torch.full_like(n_pos, float("nan")).float())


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
    net: WaldoNet,
    vset: ValidationSet,
    waldo_cfg: WaldoConfig,
    loss_cfg: LossConfig,
    device: torch.device | str = "cpu",
    seed: int = 0,
    chunk: int = 4,
    with_dense: bool = True,
    progress: bool = False,
) -> dict[str, float]:
    """Diagnostics of ``net`` on ``vset``: keys ``<stage>_<metric>`` (the stage's last block),
    ``<stage>_b<i>_<metric>`` (every block, 1-based), each ``METRICS`` entry also as
    ``<metric>_no_prior``, per stage ``corr_acc_prior`` and ``corr_acc_prior_only``, and ``*_se``
    standard errors. ``with_dense=False``: the coarse stage only (no ``dense_*`` keys), for probes.

    The prior-withheld pass draws its coarse points from the same generator state as the prior's
    pass, so both score the same points (its dense set is drawn from its own occlusion tokens, as at
    inference). A network that reads no prior runs once, its ``*_no_prior`` figures being its own."""
    from tqdm import tqdm

    was_training = net.training
    net.eval()
    reads_prior = bool(waldo_cfg.matcher.registration_prior)
    rng = np.random.default_rng([seed, 11])
    per: dict[str, list[np.ndarray]] = {}

    def add(key: str, values: torch.Tensor) -> None:
        per.setdefault(key, []).append(values.cpu().numpy())

    try:
        for i in tqdm(range(0, len(vset), chunk), desc=f"diagnostics {vset.name}", unit="chunk", disable=not progress):
            samples = list(vset.samples[i : i + chunk])
            init = (vset.init_R[i : i + chunk], vset.init_t[i : i + chunk])
            passes = [("", samples, rng)]
            if reads_prior:  # the estimator's prior-free coarse pass: every sample reads NO_PRIOR
                passes.append(("_no_prior", [dataclasses.replace(s, prior=NO_PRIOR) for s in samples], copy.deepcopy(rng)))
            obs_all = torch.as_tensor(np.stack([s.obs.points for s in samples]), dtype=torch.float32, device=device)
            model_all = torch.as_tensor(np.stack([s.model.points for s in samples]), dtype=torch.float32, device=device)
            R = torch.as_tensor(np.stack([s.R_gt for s in samples]), dtype=torch.float32, device=device)
            t = torch.as_tensor(np.stack([s.t_gt for s in samples]), dtype=torch.float32, device=device)
            sym = torch.as_tensor(vset.symmetries[i : i + chunk], dtype=torch.float32, device=device)
            for suffix, pass_samples, pass_rng in passes:
                out = forward_train(net, pass_samples, *init, waldo_cfg, pass_rng, device, with_dense=with_dense)
                stages = [("coarse", out.coarse_logits, out.obs_coarse_idx, out.model_coarse_idx)]
                if with_dense:
                    stages.append(("dense", out.dense_logits, out.obs_dense_idx, out.model_dense_idx))
                for stage, logits_list, oi, mi in stages:
                    oi_t = torch.as_tensor(oi, dtype=torch.long, device=device)
                    mi_t = torch.as_tensor(mi, dtype=torch.long, device=device)
                    obs = torch.gather(obs_all, 1, oi_t[..., None].expand(-1, -1, 3))
                    model = torch.gather(model_all, 1, mi_t[..., None].expand(-1, -1, 3))
                    # coarse: pose-free, so symmetry-aware; dense starts from the GT pose (+ noise)
                    variants = sym if (stage == "coarse" and loss_cfg.symmetry_aware) else None
                    no_info = no_information_loss(oi.shape[1], mi.shape[1])
                    labels = correspondence_labels(obs, model, R, t, loss_cfg.threshold, variants)  # the stage's blocks share points
                    for b, logits in enumerate(logits_list, start=1):
                        for k, v in _per_sample_metrics(logits.float(), model, *labels, loss_cfg.balance, no_info).items():
                            add(f"{stage}_b{b}_{k}{suffix}", v)
                    if not suffix:  # the prior's own correspondences on the points the network matched
                        add(f"{stage}_corr_acc_prior_only", _prior_only_corr([s.prior for s in samples], obs, model, labels[0], labels[2]))
            add("prior_found_frac", torch.as_tensor([float(s.prior is not None and s.prior.found) for s in samples]))
    finally:
        net.train(was_training)
    result: dict[str, float] = {"samples": float(len(vset)), "metrics_version": float(METRICS_VERSION)}
    for key, chunks in per.items():
        result[key], result[key + "_se"] = _mean_se(np.concatenate(chunks).astype(np.float64))
    for stage in ("coarse", "dense"):
        last = max((int(k.split("_")[1][1:]) for k in result if k.startswith(f"{stage}_b")), default=0)
        if not last:
            continue
        for metric in METRICS:
            for suffix in ("", "_no_prior"):
                key = f"{stage}_b{last}_{metric}{suffix}"
                if key not in result:  # a network without a prior: withholding it changes nothing
                    key = f"{stage}_b{last}_{metric}"
                for se in ("", "_se"):
                    result[f"{stage}_{metric}{suffix}{se}"] = result[key + se]
        for se in ("", "_se"):
            result[f"{stage}_corr_acc_prior{se}"] = result[f"{stage}_corr_acc{se}"]
    return result


def describe_corr(metrics: dict[str, float], stage: str = "coarse") -> str:
    """One line of a stage's three correspondence accuracies (+- SE) and token AUCs, for logs."""
    def fig(key: str) -> str:
        return f"{metrics.get(key, math.nan):.3f} +- {metrics.get(key + '_se', math.nan):.3f}"

    return (
        f"{stage} corr no prior {fig(f'{stage}_corr_acc_no_prior')}, with prior {fig(f'{stage}_corr_acc_prior')}, "
        f"prior alone {fig(f'{stage}_corr_acc_prior_only')}; occ AUC {metrics.get(f'{stage}_occ_auc', math.nan):.3f} "
        f"({metrics.get(f'{stage}_occ_auc_no_prior', math.nan):.3f} without prior)"
    )
