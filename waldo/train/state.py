"""A run's training state on disk and the runs made from another's: ``checkpoint.pt``'s format, its
atomic save and checked load, forking a new run from a parent's state (a run's checkpoint or
network-only weights) and grafting the registration prior onto a parent trained without it.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from atomic_files import atomic_open
from waldo.checkpoint import architecture_mismatch
from waldo.config import WaldoConfig, config_from_dict, config_to_dict
from waldo.errors import ConfigError, WeightsError
from waldo.model.factory import build_network
from waldo.train.curves import CURVE_COLUMNS, read_curves

__all__ = [
    "CHECKPOINT_FORMAT",
    "EXECUTION_FIELDS",
    "PRIOR_KERNEL_PARAMS",
    "PRIOR_MODULES",
    "PRIOR_FIELDS",
    "save_state",
    "load_state",
    "dict_diff",
    "fork_state",
    "graft_prior",
]

logger = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "waldo-train-state-v1"

#: TrainConfig fields that change how a run executes, not what its steps compute (batches depend
#: only on (seed, step)), so a run may resume or fork with other values of these.
EXECUTION_FIELDS: frozenset[str] = frozenset(
    {"steps", "workers", "prefetch", "torch_threads", "checkpoint_every", "device", "validate_every"}
)

#: the registration prior's kernel: its per-block gains and its width (two scalars, no weight decay)
PRIOR_KERNEL_PARAMS = ("prior_gain", "prior_log_sigma")
#: the registration prior's parameters: its embedding and its kernel (new in a graft, so they learn
#: at ``prior_lr_mult``)
PRIOR_MODULES = ("prior_embed.", *PRIOR_KERNEL_PARAMS)


def save_state(obj: Any, path: Path) -> None:
    """``torch.save`` of ``obj`` to ``path``, atomically (an interrupted save keeps the last checkpoint)."""
    with atomic_open(path, "wb") as fh:
        torch.save(obj, fh)


def load_state(path: Path) -> dict[str, Any]:
    """A run's ``checkpoint.pt``, checked to be a training state of this format."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated/corrupt files
        raise WeightsError(f"training checkpoint {path} cannot be read ({type(exc).__name__}: {exc}); delete it to restart") from exc
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise WeightsError(f"{path} is not a {CHECKPOINT_FORMAT} training checkpoint; choose another --out")
    return state


def dict_diff(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two nested dicts."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += dict_diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} -> {vb!r}")
    return out


def fork_state(parent: Path, ckpt_path: Path, cfg_dict: dict[str, Any], waldo_cfg: WaldoConfig) -> dict[str, Any]:
    """Copy ``parent``'s training state into ``ckpt_path`` with this run's training config.

    The network must have the parent's architecture; the fork then continues with the parent's
    stored estimator config, as a resume does. Returns what the record keeps about the parent
    (path, step, the training settings that differ).
    """
    if not parent.is_file():
        raise ConfigError(f"--init-from {parent}: no such checkpoint (a run's checkpoint.pt, or shipped weights)")
    state = parent_state(parent, cfg_dict)
    parent_waldo = config_from_dict(state["waldo_config"])
    mismatch = architecture_mismatch(parent_waldo, waldo_cfg)
    grafted: list[str] = []
    added = [k for k in PRIOR_FIELDS if getattr(waldo_cfg.matcher, k) and not getattr(parent_waldo.matcher, k)]
    if added and not architecture_mismatch(parent_waldo.replace(**{f"matcher.{k}": True for k in added}), waldo_cfg):
        state, grafted = graft_prior(state, parent_waldo, waldo_cfg)
        mismatch = []
    if mismatch:
        raise ConfigError(
            f"--init-from {parent}: its network differs in {mismatch}; "
            "a fork continues the same network, so use the parent's preset/config"
        )
    parent_cfg = state["train_config"]
    if parent_cfg.get("seed") != cfg_dict.get("seed"):
        raise ConfigError(f"--init-from {parent}: parent seed {parent_cfg.get('seed')} != --seed {cfg_dict.get('seed')}")
    if int(state["step"]) >= int(cfg_dict["steps"]):
        raise ConfigError(f"--init-from {parent}: the parent is at step {state['step']}; pass --steps above it")
    differs = [d for d in dict_diff(parent_cfg, cfg_dict) if d.split(":")[0].split(".")[0] not in EXECUTION_FIELDS]
    info = {"path": str(parent), "step": int(state["step"]), "differs": differs,
            "optimizer_state": state["optimizer"] is not None}
    if grafted:
        info["grafted"] = grafted
    state["train_config"] = cfg_dict
    state["forked_from"] = info
    save_state(state, ckpt_path)
    logger.info("forked %s at step %d into %s (differs: %s)", parent, info["step"], ckpt_path.parent, differs or "nothing")
    return info


#: matcher fields a fork may switch on over its parent (``graft_prior``)
PRIOR_FIELDS = ("registration_prior", "prior_kernel")


def graft_prior(state: dict[str, Any], parent_waldo: WaldoConfig, waldo_cfg: WaldoConfig) -> tuple[dict[str, Any], list[str]]:
    """A parent without (part of) the registration prior, grafted onto this run's network that
    reads it: every parent parameter is kept and the prior's new parameters start at their
    initialisation (the embedding's last layer at zero, so it adds nothing yet; the kernel at
    ``PRIOR_GAIN_INIT`` / ``PRIOR_SIGMA_INIT``), and the optimiser starts afresh. The run continues
    with the parent's estimator config plus the prior's fields (and this run's prior_runs)."""
    d = config_to_dict(parent_waldo)
    for k in PRIOR_FIELDS:
        d["matcher"][k] = bool(d["matcher"].get(k, False) or getattr(waldo_cfg.matcher, k))
    d["pipeline"]["prior_runs"] = waldo_cfg.pipeline.prior_runs
    child_cfg = config_from_dict(d)
    net = build_network(child_cfg, seed=0)
    missing, unexpected = net.load_state_dict(state["model"], strict=False)
    if unexpected or any(not k.startswith(PRIOR_MODULES) for k in missing):
        raise ConfigError(f"cannot graft the registration prior: missing {missing[:5]}, unexpected {unexpected[:5]}")
    state = dict(state, model=net.state_dict(), optimizer=None, waldo_config=d)
    return state, sorted(missing)


def parent_state(parent: Path, cfg_dict: dict[str, Any]) -> dict[str, Any]:
    """A training state from a run's checkpoint.pt, or from network-only weights
    (``waldo.checkpoint`` format, e.g. ``waldo/weights/waldo.pt``): then the optimiser starts
    afresh (AdamW moments rebuild within a few dozen steps) and the step counter continues from
    the weights' recorded steps, so the data stream goes on where the weights' run stopped."""
    try:
        payload = torch.load(parent, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated/corrupt files
        raise WeightsError(f"--init-from {parent} cannot be read ({type(exc).__name__}: {exc})") from exc
    if isinstance(payload, dict) and payload.get("format") == CHECKPOINT_FORMAT:
        return payload
    from waldo.checkpoint import FORMAT as WEIGHTS_FORMAT

    if not isinstance(payload, dict) or payload.get("format") != WEIGHTS_FORMAT:
        raise WeightsError(f"--init-from {parent}: neither a training checkpoint nor waldo weights")
    meta = payload.get("meta", {})
    steps = meta.get("steps")
    if not isinstance(steps, int):
        raise WeightsError(f"--init-from {parent}: the weights record no training steps (meta.steps)")
    return {
        "format": CHECKPOINT_FORMAT,
        "step": steps,
        "model": payload["state_dict"],
        "optimizer": None,
        "torch_rng": torch.get_rng_state(),
        "train_config": meta.get("train_config", cfg_dict),
        "waldo_config": payload["config"],
        "curves": weights_curves(parent, steps),
        "wall_s": float(meta.get("wall_s", 0.0)),
    }


def weights_curves(weights: Path, steps: int) -> list[list[float]]:
    """The curves that came with network-only weights, so a fork's curves show the whole history:
    ``<name>_curves.csv`` beside shipped weights (``waldo/weights/waldo_curves.csv``) or a run's
    ``curves.csv`` beside its ``final.pt``; rows of steps below ``steps`` only. [] when there are
    none, or their columns are not this version's (the fork's curves then start at its first step)."""
    for path in (weights.with_name(f"{weights.stem}_curves.csv"), weights.with_name("curves.csv")):
        if not path.is_file():
            continue
        try:
            curves = read_curves(path)
        except (OSError, ValueError) as exc:
            logger.warning("ignoring %s: %s", path, exc)
            return []
        if tuple(curves) != CURVE_COLUMNS:
            logger.warning("ignoring %s: its columns are not this version's curves columns", path)
            return []
        table = np.stack([curves[n] for n in CURVE_COLUMNS], axis=1)
        return [list(map(float, r)) for r in table if r[0] < steps]
    return []
