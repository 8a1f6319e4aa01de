"""The training loop: optimiser, checkpoints, exact resume, curves (CSV + PNG) and the run record.

Files in the output folder:

* ``checkpoint.pt`` — everything needed to continue (``torch.save`` of plain data only, read with
  ``weights_only=True``): step, network and optimiser state dicts, torch RNG state, both
  configs, the curve rows and the wall time so far. Written atomically every
  ``checkpoint_every`` steps and at the end, so an interrupted run loses at most the steps since
  the last checkpoint; ``resume=True`` continues from it and reproduces the uninterrupted run
  exactly (the data of step k depends only on (seed, k), see ``waldo.train.data``).
* ``final.pt`` + ``final.json`` — the network in ``waldo.checkpoint`` format, loadable by
  ``waldo-bench estimate --weights``.
* ``curves.csv`` / ``curves.png`` — per-step losses and matching-accuracy proxies.
* ``run.json`` — the run record: configs, seed, steps, wall time, machine, final losses.

The learning rate warms up linearly over ``warmup_steps`` and then stays constant, so a run can
be extended with more steps on resume without changing the steps already taken.

The curves' files are written and plotted by ``waldo.train.curves``; the checkpoint's format, its
save and load, and forks from a parent run by ``waldo.train.state``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

# torch optimisers import torch._dynamo (and with it triton) on first use. Importing triton after
# a Mesa/EGL GL context exists (MuJoCo rendering) segfaults, since both load their own LLVM; so
# import it here, before anything in the process renders (pytest imports this at collection).
import torch._dynamo  # noqa: F401, E402  (order matters, see above)
from tqdm import tqdm

from atomic_files import write_text_atomic
from waldo.checkpoint import save_checkpoint
from waldo.config import WaldoConfig, config_from_dict, config_to_dict
from waldo.errors import ConfigError
from waldo.model.factory import build_network, count_parameters
from waldo.model.network import WaldoNet
from waldo.train.augment import AugmentConfig
from waldo.train.curves import CURVE_COLUMNS, plot_curves, write_curves, write_validation
from waldo.train.data import BatchStream, DataConfig, TrainBatch, TrainingWorld
from waldo.train.loss import BlockLogits, LossBreakdown, LossConfig, multi_block_loss
from waldo.train.samples import TemplateFeatureCache, forward_train
from waldo.train.state import (
    CHECKPOINT_FORMAT,
    EXECUTION_FIELDS,
    PRIOR_KERNEL_PARAMS,
    PRIOR_MODULES,
    dict_diff,
    fork_state,
    load_state,
    save_state,
)
from waldo.train.validation import METRICS_VERSION, ValidationSet, describe_corr, diagnostics_config, evaluate

__all__ = ["TrainConfig", "TrainResult", "COARSE_MODULES", "DENSE_MODULES", "train", "train_step"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """One training run. ``preset`` names the estimator config and the augmentation preset."""

    preset: str = "waldo"
    steps: int = 300
    seed: int = 0
    device: str = "cpu"
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 50
    grad_clip: float = 1.0
    checkpoint_every: int = 50
    workers: int = 1  # data processes (0 = build batches in the training process)
    prefetch: int = 2
    frame_cache: int = 8
    torch_threads: int | None = None  # default: every core (data workers are mostly idle: a step costs far more)
    validate_every: int = 0  # steps between validation diagnostics (0: only at the end, when sets are given)
    # learning-rate multiplier of the registration prior's parameters (``PRIOR_MODULES``: its
    # embedding and its kernel): a graft adds them to a trained network (the embedding
    # zero-initialised), and at the base rate they move too slowly
    prior_lr_mult: float = 1.0
    # train everything but the image backbone, which runs without gradients (and in eval mode, so
    # its batch-norm statistics stay); template feature maps are then computed once per template
    # and cached: a step costs a fraction (the backbone passes dominated it on the CPU)
    freeze_backbone: bool = False
    # "all" (the paper's joint training) or "coarse": only the coarse matcher and its own inputs
    # (``COARSE_MODULES``) learn; the dense stage is neither run nor changed, nor is anything it reads
    # (a coarse-only phase on trained weights: the registration prior reaches only the coarse stage);
    # or "dense": only the dense stage's own modules (``DENSE_MODULES``) learn, on the dense loss alone;
    # the coarse stage still runs (its occlusion probabilities drive the dense sampling), unchanged
    stages: str = "all"
    data: DataConfig = field(default_factory=DataConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    def __post_init__(self) -> None:
        if self.steps < 0 or self.checkpoint_every < 1 or self.warmup_steps < 0 or self.validate_every < 0:
            raise ConfigError("TrainConfig needs steps >= 0, checkpoint_every >= 1, warmup_steps >= 0 and validate_every >= 0")
        if self.stages not in ("all", "coarse", "dense"):
            raise ConfigError(f"TrainConfig stages={self.stages!r}; expected 'all', 'coarse' or 'dense'")
        if not self.prior_lr_mult > 0:
            raise ConfigError(f"TrainConfig prior_lr_mult={self.prior_lr_mult} must be > 0")
        if not self.lr > 0 or self.grad_clip <= 0 or self.weight_decay < 0:
            raise ConfigError(f"TrainConfig lr={self.lr}, grad_clip={self.grad_clip}, weight_decay={self.weight_decay}: must be > 0 (decay >= 0)")
        if self.device not in ("cpu", "cuda"):
            raise ConfigError(f"device={self.device!r}; pass 'cpu' or 'cuda'")

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (nested configs included)."""
        return json.loads(json.dumps(dataclasses.asdict(self), default=list))


@dataclass(frozen=True)
class TrainResult:
    """What a finished (or extended) run produced."""

    out_dir: Path
    steps: int
    wall_s: float
    final: dict[str, float]
    record_path: Path
    weights_path: Path


#: what ``stages="coarse"`` trains: the coarse matcher and its inputs of its own. The point
#: embedding also feeds the dense stage, so it stays frozen with it (training it on the coarse loss
#: alone moved the dense stage's inputs: unseen dense corr 0.59 -> 0.56 in 100 steps).
COARSE_MODULES = (*PRIOR_MODULES, "coarse_in.", "coarse_geo.", "coarse.")
#: what ``stages="dense"`` trains: the dense matcher and its inputs of its own (the point embedding
#: feeds the coarse stage too, so it stays frozen)
DENSE_MODULES = ("dense_in.", "dense_geo.", "position.", "dense.")


def _optimizer(net: WaldoNet, cfg: TrainConfig) -> torch.optim.Optimizer:
    """AdamW; the registration prior's embedding and its kernel (if any) in groups of their own at
    ``prior_lr_mult``, the kernel's without weight decay.
    With ``freeze_backbone`` the backbone's parameters stop requiring grad and are left out."""
    if cfg.freeze_backbone:
        for p in net.backbone.parameters():
            p.requires_grad_(False)
    if cfg.stages != "all":
        own = COARSE_MODULES if cfg.stages == "coarse" else DENSE_MODULES
        for name, p in net.named_parameters():
            if not name.startswith(own):
                p.requires_grad_(False)
    trainable = [(n, p) for n, p in net.named_parameters() if p.requires_grad]
    prior = [p for n, p in trainable if n.startswith("prior_embed.")]
    kernel = [p for n, p in trainable if n.startswith(PRIOR_KERNEL_PARAMS)]
    rest = [p for n, p in trainable if not n.startswith(PRIOR_MODULES)]
    groups: list[dict[str, Any]] = [{"params": rest, "lr_mult": 1.0}]
    if prior:
        groups.append({"params": prior, "lr_mult": cfg.prior_lr_mult})
    if kernel:
        groups.append({"params": kernel, "lr_mult": cfg.prior_lr_mult, "weight_decay": 0.0})
    return torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)


def _lr_at(cfg: TrainConfig, step: int) -> float:
    if cfg.warmup_steps == 0:
        return cfg.lr
    return cfg.lr * min(1.0, (step + 1) / cfg.warmup_steps)


def _resolve_device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was asked for but no CUDA device is available; use --device cpu")
    return torch.device(name)


def train_step(
    net: WaldoNet,
    optimizer: torch.optim.Optimizer,
    batch: TrainBatch,
    waldo_cfg: WaldoConfig,
    cfg: TrainConfig,
    device: torch.device,
    template_cache: TemplateFeatureCache | None = None,
    obs_cache: TemplateFeatureCache | None = None,
) -> LossBreakdown:
    """One optimisation step on ``batch``: forward every block, Eq. 9 loss, clipped AdamW update.
    ``template_cache`` / ``obs_cache``: feature maps of template / observed crops (used when the
    backbone is frozen; observed crops repeat only when samples are echoed)."""
    net.train()
    if cfg.freeze_backbone:
        net.backbone.eval()
    rng = np.random.default_rng([cfg.seed, 7, batch.step])  # point sampling inside the forward
    samples = list(batch.samples)
    out = forward_train(
        net, samples, batch.init_R, batch.init_t, waldo_cfg, rng, device, template_cache, with_dense=cfg.stages != "coarse",
        obs_cache=obs_cache,
    )

    def idx(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, dtype=torch.long, device=device)

    oc, mc, od, md = idx(out.obs_coarse_idx), idx(out.model_coarse_idx), idx(out.obs_dense_idx), idx(out.model_dense_idx)
    # a dense phase learns from the dense loss alone (the coarse blocks have nothing to train)
    blocks = [] if cfg.stages == "dense" else [BlockLogits(lg, oc, mc, "coarse") for lg in out.coarse_logits]
    blocks += [BlockLogits(lg, od, md, "dense") for lg in out.dense_logits]
    obs_pts = torch.as_tensor(np.stack([s.obs.points for s in samples]), dtype=torch.float32, device=device)
    model_pts = torch.as_tensor(np.stack([s.model.points for s in samples]), dtype=torch.float32, device=device)
    R = torch.as_tensor(np.stack([s.R_gt for s in samples]), dtype=torch.float32, device=device)
    t = torch.as_tensor(np.stack([s.t_gt for s in samples]), dtype=torch.float32, device=device)
    sym = torch.as_tensor(batch.symmetries, dtype=torch.float32, device=device)
    loss = multi_block_loss(blocks, obs_pts, model_pts, R, t, cfg.loss, sym)
    for group in optimizer.param_groups:
        group["lr"] = _lr_at(cfg, batch.step) * group.get("lr_mult", 1.0)
    optimizer.zero_grad(set_to_none=True)
    loss.total.backward()
    torch.nn.utils.clip_grad_norm_([p for p in net.parameters() if p.requires_grad], cfg.grad_clip)
    optimizer.step()
    return loss


def _fill_missing(saved: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    """``saved`` with the keys only ``defaults`` has (at any depth) taken from it."""
    out = dict(saved)
    for key, value in defaults.items():
        if key not in out:
            out[key] = value
        elif isinstance(out[key], dict) and isinstance(value, dict):
            out[key] = _fill_missing(out[key], value)
    return out


def _machine() -> dict[str, Any]:
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "torch": str(torch.__version__),
        "torch_threads": torch.get_num_threads(),
    }
    if torch.cuda.is_available():
        info["cuda_device"] = torch.cuda.get_device_name(0)
    return info


def _row(step: int, lr: float, scalars: dict[str, float], batch: TrainBatch, step_s: float, wait_s: float) -> list[float]:
    values = {**scalars, "step": step, "lr": lr, "visib_fract": float(np.mean(batch.visib_fract)), "step_s": step_s, "data_wait_s": wait_s}
    return [float(values.get(name, math.nan)) for name in CURVE_COLUMNS]


def _final_losses(rows: list[list[float]], last: int = 20) -> dict[str, float]:
    if not rows:
        return {}
    tail = np.array(rows[-last:], dtype=np.float64)
    out = {}
    for i, name in enumerate(CURVE_COLUMNS):
        if name not in ("step", "lr"):
            col = tail[:, i][np.isfinite(tail[:, i])]
            out[name] = float(col.mean()) if len(col) else float("nan")  # e.g. no dense loss in a coarse phase
    return out


def train(
    world_factory: Callable[[], TrainingWorld],
    out_dir: str | Path,
    cfg: TrainConfig,
    waldo_cfg: WaldoConfig,
    resume: bool = False,
    progress: bool = True,
    extra_record: dict[str, Any] | None = None,
    init_from: str | Path | None = None,
    validation: Callable[[WaldoConfig], Sequence[ValidationSet]] | None = None,
) -> TrainResult:
    """Train ``waldo_cfg``'s network on batches from ``world_factory`` for ``cfg.steps`` steps in total.

    With ``resume`` the run continues from ``out_dir/checkpoint.pt``: the training settings must
    match (``steps`` may grow; ``EXECUTION_FIELDS`` such as threads and workers may change); the
    estimator config stored in the checkpoint is used (with a warning if ``waldo_cfg`` differs,
    e.g. after a preset changed in the code). Without ``resume``, an existing checkpoint is
    refused so that no run is overwritten by accident.

    ``init_from``: fork a new run from another run's training checkpoint: network, optimiser,
    RNG, step counter and curves are taken over, so the fork continues the same data stream
    (step k still depends only on (seed, k)) under *other* training settings, e.g. other
    augmentations for an ablation that shares the first steps. The network architecture and seed
    must match the parent's (its stored estimator config is then used, as on resume); the parent
    may also be network-only weights (fresh optimiser). The record names the parent and what differs.

    ``validation``: builds the fixed validation sets (``waldo.train.validation``), called once with
    the run's estimator config carrying the presets' prior recipe (``diagnostics_config``: the
    samples' priors are the estimator's, whatever recipe the run trains with);
    every ``cfg.validate_every`` steps and at the end each set is evaluated, the rows go to
    ``validation.csv`` (and the curves PNG), and the last evaluation into the record's
    ``validation`` (by set name, e.g. ``validation.unseen.coarse_corr_acc``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    device = _resolve_device(cfg.device)
    threads = cfg.torch_threads or (os.cpu_count() or 1)
    torch.set_num_threads(threads)
    torch.manual_seed(cfg.seed)
    net = build_network(waldo_cfg, seed=cfg.seed).to(device)
    optimizer = _optimizer(net, cfg)
    start, rows, wall_before = 0, [], 0.0
    val_rows: list[dict[str, Any]] = []
    cfg_dict, waldo_dict = cfg.to_dict(), config_to_dict(waldo_cfg)
    fork_info: dict[str, Any] | None = None
    if init_from is not None and not ckpt_path.exists():
        fork_info = fork_state(Path(init_from), ckpt_path, cfg_dict, waldo_cfg)
        resume = True
    if ckpt_path.exists():
        if not resume:
            raise ConfigError(f"{ckpt_path} exists; pass --resume to continue that run or choose another --out")
        state = load_state(ckpt_path)
        # settings added since the run started are at their defaults, which keep the old behaviour
        saved_full = _fill_missing(state["train_config"], TrainConfig().to_dict())
        saved_cfg = {k: v for k, v in saved_full.items() if k not in EXECUTION_FIELDS}
        now_cfg = {k: v for k, v in cfg_dict.items() if k not in EXECUTION_FIELDS}
        if saved_cfg != now_cfg:
            detail = ", ".join(dict_diff(saved_cfg, now_cfg))  # "field: the run's value -> this command's"
            raise ConfigError(
                f"{ckpt_path} was made with other training settings ({detail}); "
                "resume with the same settings or choose another --out"
            )
        if state["waldo_config"] != waldo_dict:
            # The estimator's presets evolve with the code; a run continues with the config it
            # started with (stored in the checkpoint), so its steps stay consistent.
            saved_waldo = config_from_dict(state["waldo_config"])
            changed = dict_diff(state["waldo_config"], waldo_dict)
            logger.warning("resuming with the run's own estimator config; the requested one differs in %s", changed)
            waldo_cfg, waldo_dict = saved_waldo, state["waldo_config"]
            net = build_network(waldo_cfg, seed=cfg.seed).to(device)
            optimizer = _optimizer(net, cfg)
        net.load_state_dict(state["model"])
        if state["optimizer"] is not None:  # None: forked from network-only weights
            optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        start, rows, wall_before = int(state["step"]), [list(r) for r in state["curves"]], float(state["wall_s"])
        val_rows = [dict(r) for r in state.get("validation", [])]
        fork_info = fork_info or state.get("forked_from")
        logger.info("resuming %s from step %d", out, start)
    elif resume:
        logger.info("no checkpoint in %s: starting from step 0", out)
    logger.info("network: %d parameters; %d torch threads, %d data workers", count_parameters(net), threads, cfg.workers)

    template_cache = TemplateFeatureCache() if cfg.freeze_backbone else None
    # an echoed base's observed crop serves `echo` consecutive steps (a chunk and the next in flight)
    obs_cache = TemplateFeatureCache(2 * cfg.data.batch_size) if cfg.freeze_backbone and cfg.data.echo > 1 else None
    t0 = time.perf_counter()

    def wall() -> float:
        return wall_before + time.perf_counter() - t0

    def save(step: int) -> None:
        state = {
            "format": CHECKPOINT_FORMAT,
            "step": step,
            "model": net.state_dict(),
            "optimizer": optimizer.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "train_config": cfg_dict,
            "waldo_config": waldo_dict,
            "curves": rows,
            "validation": val_rows,
            "wall_s": wall(),
        }
        if fork_info is not None:
            state["forked_from"] = fork_info
        save_state(state, ckpt_path)
        write_curves(out / "curves.csv", rows)
        if val_rows:
            write_validation(out / "validation.csv", val_rows)
        if rows:
            plot_curves(out / "curves.csv", out / "curves.png", title=f"{cfg.preset}: step {step}")

    val_sets: list[ValidationSet] = []
    if validation is not None:
        t_val = time.perf_counter()
        val_sets = list(validation(diagnostics_config(waldo_cfg, cfg.preset)))
        logger.info("validation sets %s built in %.0f s", {v.name: len(v) for v in val_sets}, time.perf_counter() - t_val)

    def validated(step: int) -> bool:
        return any(r["step"] == step and r.get("metrics_version", 1) == METRICS_VERSION for r in val_rows)

    def validate(step: int) -> None:
        if validated(step):
            return
        for vset in val_sets:
            t_val = time.perf_counter()
            metrics = evaluate(net, vset, waldo_cfg, cfg.loss, device, seed=cfg.seed)
            # an older metric version of the same evaluation is replaced, not kept twice
            val_rows[:] = [r for r in val_rows if not (r["step"] == step and r["set"] == vset.name)]
            val_rows.append({"step": step, "set": vset.name, **metrics, "eval_s": time.perf_counter() - t_val})
            logger.info(
                "step %d validation %s: %s; loss/no-info %.3f; dense corr %.3f", step, vset.name,
                describe_corr(metrics), metrics.get("coarse_loss_frac", math.nan), metrics.get("dense_corr_acc", math.nan),
            )

    if val_sets and start == 0 and not val_rows:
        validate(0)  # the untrained network: the reference every curve starts from
    if start < cfg.steps:
        with BatchStream(
            world_factory, cfg.seed, waldo_cfg, cfg.data, cfg.augment, start_step=start,
            workers=cfg.workers, prefetch=cfg.prefetch, frame_cache=cfg.frame_cache,
        ) as stream:
            bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, desc=f"train {cfg.preset}", unit="step", disable=not progress)
            for step in bar:
                t_wait = time.perf_counter()
                batch = stream.next()
                t_step = time.perf_counter()
                loss = train_step(net, optimizer, batch, waldo_cfg, cfg, device, template_cache, obs_cache)
                scalars = loss.scalars()
                done = time.perf_counter()
                rows.append(_row(step, _lr_at(cfg, step), scalars, batch, done - t_step, t_step - t_wait))
                bar.set_postfix(loss=f"{scalars['loss']:.3f}", acc=f"{scalars.get('fg_match_acc_coarse', math.nan):.2f}")
                if val_sets and cfg.validate_every and (step + 1) % cfg.validate_every == 0:
                    validate(step + 1)
                if (step + 1) % cfg.checkpoint_every == 0 or step + 1 == cfg.steps:
                    if val_sets and step + 1 == cfg.steps:
                        validate(step + 1)
                    save(step + 1)
    elif not ckpt_path.exists():
        save(0)
    steps_done = int(rows[-1][0]) + 1 if rows else 0
    if val_sets and not validated(steps_done):  # e.g. a resume that only finalises a run
        validate(steps_done)
        save(steps_done)
    final = _final_losses(rows)
    busy_s = sum(r[CURVE_COLUMNS.index("step_s")] + r[CURVE_COLUMNS.index("data_wait_s")] for r in rows)
    record = {
        "preset": cfg.preset,
        "seed": cfg.seed,
        "steps": steps_done,
        "wall_s": wall(),
        "steps_per_s": len(rows) / busy_s if busy_s > 0 else 0.0,
        "parameters": count_parameters(net),
        "machine": _machine(),
        "device": str(device),
        "final_losses_last20": final,
        "train_config": cfg_dict,
        "waldo_config": waldo_dict,
        **({"forked_from": fork_info} if fork_info is not None else {}),
        **(extra_record or {}),
    }
    if val_rows:
        last_step = max(r["step"] for r in val_rows)
        record["validation"] = {
            r["set"]: {k: v for k, v in r.items() if k not in ("set",)} for r in val_rows if r["step"] == last_step
        }
    weights = save_checkpoint(out / "final.pt", net.cpu(), waldo_cfg, meta=record)
    record_path = out / "run.json"
    write_text_atomic(record_path, json.dumps(record, indent=2, default=float))
    return TrainResult(out_dir=out, steps=int(record["steps"]), wall_s=float(record["wall_s"]), final=final, record_path=record_path, weights_path=weights)


