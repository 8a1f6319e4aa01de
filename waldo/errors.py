"""Errors raised by waldo on bad input; each names the problem and the fix."""

from __future__ import annotations

import re

__all__ = ["WaldoError", "ObservationError", "ModelError", "WeightsError", "ConfigError", "without_unsafe_load_advice"]

_TORCH_HINT_START = "Weights only load failed"
_TORCH_HINT_END = re.compile(r"https://pytorch\.org/docs/\S*?torch\.load\.html\.?")


def without_unsafe_load_advice(message: str) -> str:
    """``message`` with PyTorch's ``weights_only`` failure text replaced by the project's own words.

    PyTorch's text advises re-running ``torch.load`` with ``weights_only=False``, which executes
    whatever code the file pickles; for a file that is not a checkpoint that is never the fix.
    """
    start = message.find(_TORCH_HINT_START)
    if start < 0:
        return message
    end_match = _TORCH_HINT_END.search(message, start)
    end = end_match.end() if end_match else len(message)
    torch_text = message[start:end]
    found = re.search(r"Unsupported global: GLOBAL (\S+)", torch_text)
    if found:
        detail = f"it holds pickled Python objects ({found.group(1)}), which are never loaded because loading them runs code"
    else:
        found = re.search(r"WeightsUnpickler error:\s*(.+?)\s*(?:\n|$)", torch_text)
        detail = "it is not a PyTorch file of plain tensors" + (f" ({found.group(1)})" if found else "")
    own = f"not a checkpoint: {detail}; pass a .pt written by `waldo-bench train` (waldo.checkpoint)"
    return message[:start] + own + message[end:]


class WaldoError(Exception):
    """Base class of waldo's input errors."""


class ObservationError(WaldoError, ValueError):
    """An observation with wrong shapes, units or dtypes."""


class ModelError(WaldoError, ValueError):
    """An object model that is corrupt or inconsistent."""


class WeightsError(WaldoError, RuntimeError):
    """A checkpoint that is missing, corrupt, or made for another configuration.

    Its message never passes on PyTorch's advice to load with ``weights_only=False``.
    """

    def __init__(self, message: object = "", *args: object) -> None:
        super().__init__(without_unsafe_load_advice(str(message)), *args)


class ConfigError(WaldoError, ValueError):
    """A configuration value (augmentation, loss, training) that is out of range or unknown."""
