"""The dense stage's weighted SVD on assignments with known correspondences."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from waldo.hypotheses import pose_from_assignment


def _problem(token_rows: int, n: int = 64, seed: int = 0):
    """Observed points = R model + t; logits favour the true pair, and for the first
    ``token_rows`` rows the token even more (an arg-max on the token, mass still informative)."""
    rng = np.random.default_rng(seed)
    pts_m = torch.as_tensor(rng.normal(size=(n, 3)), dtype=torch.float32)
    R = torch.as_tensor(Rotation.random(random_state=seed).as_matrix(), dtype=torch.float32)
    t = torch.tensor([0.1, -0.2, 0.3])
    pts_o = pts_m @ R.T + t
    logits = torch.full((1, n + 1, n + 1), -5.0)
    logits[0, 1:, 1:] += 12.0 * torch.eye(n)
    logits[0, 1 : 1 + token_rows, 0] = 12.0  # these rows' dual-softmax arg-max is the token
    return logits, pts_o[None], pts_m[None], R, t


@pytest.mark.parametrize("svd_weights", ["foreground", "soft"])
def test_exact_correspondences_give_the_exact_pose(svd_weights):
    logits, pts_o, pts_m, R, t = _problem(token_rows=0)
    out = pose_from_assignment(logits, pts_o, pts_m, svd_weights=svd_weights)
    torch.testing.assert_close(out.R[0], R, atol=1e-3, rtol=0)
    torch.testing.assert_close(out.t[0], t, atol=1e-3, rtol=0)
    assert out.confidence[0] > 0.9


def test_fewer_than_three_foreground_points_fall_back_to_soft_weights():
    logits, pts_o, pts_m, R, t = _problem(token_rows=62)  # 2 foreground rows fix no rotation
    out = pose_from_assignment(logits, pts_o, pts_m, svd_weights="foreground")
    torch.testing.assert_close(out.R[0], R, atol=1e-2, rtol=0)
    assert out.fg_fraction[0] == pytest.approx(2 / 64)


def test_soft_weights_use_rows_whose_arg_max_is_the_token():
    logits, pts_o, pts_m, R, t = _problem(token_rows=64)
    out = pose_from_assignment(logits, pts_o, pts_m, svd_weights="soft")
    torch.testing.assert_close(out.R[0], R, atol=1e-2, rtol=0)
    assert out.confidence[0] == 0.0  # no foreground by arg-max: the confidence cannot rank it
    with pytest.raises(ValueError, match="svd_weights"):
        pose_from_assignment(logits, pts_o, pts_m, svd_weights="hard")
