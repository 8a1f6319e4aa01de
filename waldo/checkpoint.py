"""Checkpoints: ``torch.save`` of plain data (state dict + config dict + JSON-able metadata),
read back with ``torch.load(..., weights_only=True)``; the config is also written beside as JSON.

A checkpoint made for another architecture (or a corrupt/missing file) raises ``WeightsError``
naming what differs and what to do.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from atomic_files import atomic_open, write_text_atomic
from waldo.config import WaldoConfig, config_from_dict, config_to_dict
from waldo.errors import WaldoError, WeightsError
from waldo.model.factory import build_network
from waldo.model.network import WaldoNet

__all__ = [
    "FORMAT", "save_checkpoint", "load_checkpoint", "architecture_mismatch", "with_architecture_of", "default_weights_path",
]

FORMAT = "waldo-checkpoint-v1"

#: Config fields that shape the parameters; everything else may differ at inference.
_ARCH_FIELDS = {
    "backbone": ("image_size", "patch_size", "width", "depth", "heads", "feature_blocks", "out_dim", "patch_stem"),
    "matcher": (
        "width", "heads", "ffn_mult", "geo_embed_dim", "coarse_blocks", "dense_blocks", "dense_width", "dense_heads", "sa_radii",
        "token_layout", "descriptor_radii", "registration_prior",
        "prior_kernel",
    ),
}


def with_architecture_of(config: WaldoConfig, saved: WaldoConfig) -> WaldoConfig:
    """``config`` with every parameter-shaping field taken from ``saved`` (a checkpoint's config):
    the network keeps the architecture it was trained with, the inference switches are ``config``'s.
    The token layout is what tells WALDO weights from SAM-6D ones, so a different one is refused."""
    if config.matcher.token_layout != saved.matcher.token_layout:
        raise WeightsError(
            f"these weights have {saved.matcher.token_layout!r} tokens but {config.name!r} uses "
            f"{config.matcher.token_layout!r} ones: they belong to the other method (waldo: separate, sam6d: shared)"
        )
    d, ds = config_to_dict(config), config_to_dict(saved)
    for section, names in _ARCH_FIELDS.items():
        for n in names:
            d[section][n] = ds[section][n]
    return config_from_dict(d)


def default_weights_path(preset_name: str) -> Path:
    """``waldo/weights/<preset>.pt`` inside the package (produced by ``waldo-bench train``)."""
    return Path(__file__).resolve().parent / "weights" / f"{preset_name}.pt"


def architecture_mismatch(a: WaldoConfig, b: WaldoConfig) -> list[str]:
    """Human-readable differences between two configs in the parameter-shaping fields."""
    da, db = config_to_dict(a), config_to_dict(b)
    out = []
    for section, names in _ARCH_FIELDS.items():
        for n in names:
            if da[section][n] != db[section][n]:
                out.append(f"{section}.{n}: {da[section][n]!r} vs {db[section][n]!r}")
    return out


def save_checkpoint(path: str | Path, net: WaldoNet, config: WaldoConfig, meta: dict[str, Any] | None = None) -> Path:
    """Write ``path`` (``.pt``) and ``path.with_suffix('.json')`` (config + meta). ``meta`` must be
    JSON-able (numbers, strings, lists, dicts). Written atomically."""
    path = Path(path)
    meta = dict(meta or {})
    try:
        json.dumps(meta)
    except TypeError as exc:
        raise WaldoError(f"checkpoint meta must be JSON-able: {exc}") from exc
    payload = {"format": FORMAT, "config": config_to_dict(config), "meta": meta, "state_dict": net.state_dict()}
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as fh:
        torch.save(payload, fh)
    write_text_atomic(path.with_suffix(".json"), json.dumps({"format": FORMAT, "config": payload["config"], "meta": meta}, indent=2))
    return path


def load_checkpoint(
    path: str | Path,
    config: WaldoConfig | None = None,
    map_location: str | torch.device = "cpu",
    adopt_architecture: bool = False,
) -> tuple[WaldoNet, WaldoConfig, dict[str, Any]]:
    """Load a network saved by ``save_checkpoint`` (``weights_only=True``: no code is unpickled).

    With ``config``, its parameter-shaping fields must equal the checkpoint's (or, with
    ``adopt_architecture``, are taken from the checkpoint: ``with_architecture_of``); the returned
    config is ``config`` (so inference switches such as K or the sampling mode may differ), else the
    checkpoint's own.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"checkpoint {path} does not exist; train one with `waldo-bench train` or pass another --weights path")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt/unsafe files
        # WeightsError replaces torch's advice to retry with weights_only=False (which runs code);
        # `from None`: a traceback must not show it either
        raise WeightsError(f"checkpoint {path} cannot be read ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise WeightsError(f"{path} is not a {FORMAT} checkpoint; save it with waldo.checkpoint.save_checkpoint")
    try:
        saved = config_from_dict(payload["config"])
    except WaldoError as exc:
        raise WeightsError(f"checkpoint {path} has an invalid config: {exc}") from exc
    if config is not None and adopt_architecture:
        config = with_architecture_of(config, saved)
    if config is not None:
        diff = architecture_mismatch(config, saved)
        if diff:
            raise WeightsError(
                f"checkpoint {path} was made for another architecture ({'; '.join(diff)}); "
                "use the config stored beside it or retrain"
            )
    use = config if config is not None else saved
    net = build_network(use)
    try:
        missing, unexpected = net.load_state_dict(payload["state_dict"], strict=False)
    except RuntimeError as exc:  # shape mismatches
        raise WeightsError(f"checkpoint {path} does not fit the network: {exc}") from exc
    if missing or unexpected:
        raise WeightsError(
            f"checkpoint {path} does not fit the network: missing {list(missing)[:5]}, unexpected {list(unexpected)[:5]}"
        )
    net.eval()
    return net, use, dict(payload.get("meta", {}))
