"""A file that is not a checkpoint is refused in the project's words, never with PyTorch's advice to
load it with weights_only=False (which runs whatever code the file pickles)."""

import pytest
import torch

from waldo.checkpoint import load_checkpoint
from waldo.errors import WeightsError


class Payload:  # a pickled object: torch.load(weights_only=True) refuses it
    pass


@pytest.mark.parametrize("kind", ["pickled object", "text"])
def test_not_a_checkpoint_is_refused_without_unsafe_advice(tmp_path, kind):
    path = tmp_path / "model.pt"
    if kind == "text":
        path.write_text("not a checkpoint")
    else:
        torch.save({"state_dict": Payload()}, path)
    with pytest.raises(WeightsError) as info:
        load_checkpoint(path)
    message = str(info.value)
    assert "weights_only" not in message and "Re-running" not in message
    assert "not a checkpoint" in message and "waldo-bench train" in message
    assert info.value.__cause__ is None and info.value.__suppress_context__  # no traceback repeats torch's text
    if kind == "pickled object":
        assert "Payload" in message and "runs code" in message


def test_any_weights_error_drops_the_advice(tmp_path):
    # e.g. train --init-from, whose loader wraps torch's text in a WeightsError of its own
    path = tmp_path / "x.pt"
    torch.save({"a": Payload()}, path)
    try:
        torch.load(path, weights_only=True)
    except Exception as exc:  # noqa: BLE001
        error = WeightsError(f"--init-from {path} cannot be read ({type(exc).__name__}: {exc}); check it")
    message = str(error)
    assert message.startswith(f"--init-from {path} cannot be read") and message.endswith("; check it")
    assert "weights_only" not in message and "Payload" in message
