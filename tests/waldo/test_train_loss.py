import math

import numpy as np
import pytest
import torch

from waldo.errors import ConfigError
from waldo.train.loss import (
    BlockLogits,
    LossConfig,
    correspondence_labels,
    matching_loss,
    multi_block_loss,
    symmetry_transforms,
)


def _rot_z(deg):
    a = math.radians(deg)
    return torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _known_overlap():
    """Model: 10 points on a line 0.5 apart. Observation: model points 0..5 under the pose + 2 far points."""
    model = torch.stack([torch.tensor([0.5 * i, 0.0, 0.0]) for i in range(10)])
    R = _rot_z(30.0)
    t = torch.tensor([0.1, -0.2, 3.0])
    seen = model[:6] @ R.T + t
    seen = seen + torch.tensor([0.05, 0.0, 0.0])  # within the 0.15 threshold
    far = torch.tensor([[5.0, 5.0, 3.0], [-4.0, 0.0, 3.0]])
    obs = torch.cat([seen, far])
    return obs[None], model[None], R[None], t[None]


def test_labels_on_known_overlap():
    obs, model, R, t = _known_overlap()
    ol, ml, oim = correspondence_labels(obs, model, R, t, threshold=0.15)
    assert ol.shape == (1, 1, 8) and ml.shape == (1, 1, 10)
    assert ol[0, 0].tolist() == [1, 2, 3, 4, 5, 6, 0, 0]  # index + 1, background 0
    assert ml[0, 0].tolist() == [1, 2, 3, 4, 5, 6, 0, 0, 0, 0]  # model points 6..9 occluded
    assert torch.allclose(oim[0, 0, :6], model[0, :6] + (torch.tensor([0.05, 0, 0]) @ R[0]), atol=1e-6)
    # a tighter threshold turns the shifted matches into background
    ol2, _, _ = correspondence_labels(obs, model, R, t, threshold=0.01)
    assert ol2[0, 0].tolist() == [0] * 8


def test_symmetric_variants_relabel_points():
    obs, model, R, t = _known_overlap()
    flip = torch.eye(4)
    flip[:3, :3] = torch.diag(torch.tensor([-1.0, -1.0, 1.0]))
    flip[0, 3] = 4.5  # x -> 4.5 - x maps the line of points onto itself (index i -> 9 - i)
    sym = torch.stack([torch.eye(4), flip])[None]
    ol, ml, _ = correspondence_labels(obs, model, R, t, threshold=0.15, symmetries=sym)
    assert ol[0, 1].tolist() == [10, 9, 8, 7, 6, 5, 0, 0]


def test_symmetry_transforms_from_bop_form():
    T = symmetry_transforms(None, [(np.array([0.0, 0.0, 1.0]), np.zeros(3))], radius_mm=50.0, continuous_steps=8)
    assert T.shape == (8, 4, 4) and np.allclose(T[0], np.eye(4))
    flip = np.eye(4)
    flip[:3, :3] = np.diag([1.0, -1.0, -1.0])
    flip[2, 3] = 20.0
    T2 = symmetry_transforms(flip[None], [(np.array([0.0, 0.0, 1.0]), np.zeros(3))], radius_mm=10.0, continuous_steps=4)
    assert T2.shape == (8, 4, 4)
    assert np.isclose(np.abs(T2[:, 2, 3]).max(), 2.0)  # translation in radius units
    for M in T2:
        assert np.allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3), atol=1e-6)
    with pytest.raises(ConfigError):
        symmetry_transforms(None, [], radius_mm=0.0)


def test_matching_loss_is_low_for_the_right_assignment_and_uses_tokens():
    obs, model, R, t = _known_overlap()
    ol, ml, _ = correspondence_labels(obs, model, R, t)
    good = torch.full((1, 9, 11), -10.0)
    for i, lab in enumerate(ol[0, 0].tolist()):
        good[0, i + 1, lab] = 10.0
    for j, lab in enumerate(ml[0, 0].tolist()):
        good[0, lab, j + 1] = 10.0
    bad = torch.zeros(1, 9, 11)
    lg, _ = matching_loss(good, ol, ml)
    lb, _ = matching_loss(bad, ol, ml)
    assert lg.item() < 1e-3 < lb.item()
    with pytest.raises(ConfigError, match="labels"):
        matching_loss(good[:, :, :5], ol, ml)


def test_balance_weights_background_and_foreground_equally():
    labels = torch.tensor([[[1, 0, 0, 0]]])  # 1 fg row, 3 bg rows
    logits = torch.zeros(1, 5, 3)
    logits[0, 1, 1] = 5.0  # the fg row is right
    # background rows are wrong: they prefer model column 2 over the token
    logits[0, 2:, 2] = 5.0
    col_labels = torch.zeros(1, 1, 2, dtype=torch.long)
    plain, _ = matching_loss(logits, labels, col_labels, balance=False)
    balanced, _ = matching_loss(logits, labels, col_labels, balance=True)
    assert balanced.item() < plain.item()  # the 3 wrong bg rows weigh 1/2, not 3/4


def _overfit_problem(seed=0, n=24, B=2):
    g = torch.Generator().manual_seed(seed)
    model = torch.randn(B, n, 3, generator=g) * 0.6
    R = torch.stack([_rot_z(20.0 * (b + 1)) for b in range(B)])
    t = torch.tensor([[0.0, 0.0, 3.0]]).repeat(B, 1)
    keep = n * 2 // 3
    obs = torch.cat([model[:, :keep] @ R.transpose(1, 2) + t[:, None], torch.randn(B, 6, 3, generator=g) * 0.3 + 6.0], 1)
    return obs, model, R, t


def test_loss_decreases_on_tiny_overfit_problem():
    torch.manual_seed(0)
    obs, model, R, t = _overfit_problem()
    B, No, Nm = obs.shape[0], obs.shape[1], model.shape[1]
    feat_o = torch.nn.Parameter(torch.randn(B, No + 1, 16) * 0.1)
    feat_m = torch.nn.Parameter(torch.randn(B, Nm + 1, 16) * 0.1)
    opt = torch.optim.Adam([feat_o, feat_m], lr=0.05)
    oi = torch.arange(No).expand(B, -1)
    mi = torch.arange(Nm).expand(B, -1)
    losses, accs = [], []
    for _ in range(60):
        logits = feat_o @ feat_m.transpose(1, 2) / 0.1
        blocks = [BlockLogits(logits, oi, mi, "coarse"), BlockLogits(logits * 0.5, oi, mi, "dense")]
        out = multi_block_loss(blocks, obs, model, R, t, LossConfig())
        opt.zero_grad()
        out.total.backward()
        opt.step()
        losses.append(out.total.item())
        accs.append(out.scalars()["fg_match_acc_coarse"])
    assert losses[-1] < 0.2 * losses[0]
    assert accs[-1] == 1.0 and accs[0] < 0.5
    s = out.scalars()
    assert set(s) >= {"loss", "loss_coarse", "loss_dense", "row_acc_coarse", "bg_acc_dense", "fg_frac_coarse"}
    assert s["fg_frac_coarse"] == pytest.approx(16 / 22)


def test_symmetry_aware_loss_accepts_either_symmetric_answer():
    obs, model, R, t = _known_overlap()
    flip = torch.eye(4)
    flip[:3, :3] = torch.diag(torch.tensor([-1.0, -1.0, 1.0]))
    flip[0, 3] = 4.5
    sym = torch.stack([torch.eye(4), flip])[None]
    ol, ml, _ = correspondence_labels(obs, model, R, t, symmetries=sym)
    mirrored = torch.full((1, 9, 11), -10.0)  # the network answers with the flipped variant
    for i, lab in enumerate(ol[0, 1].tolist()):
        mirrored[0, i + 1, lab] = 10.0
    for j, lab in enumerate(ml[0, 1].tolist()):
        mirrored[0, lab, j + 1] = 10.0
    oi, mi = torch.arange(8)[None], torch.arange(10)[None]
    blocks = [BlockLogits(mirrored, oi, mi, "coarse")]
    aware = multi_block_loss(blocks, obs, model, R, t, LossConfig(symmetry_aware=True), sym)
    naive = multi_block_loss(blocks, obs, model, R, t, LossConfig(symmetry_aware=False), sym)
    assert aware.total.item() < 1e-3 < naive.total.item()
    assert aware.blocks[0].fg_match_acc.item() == 1.0


def test_config_errors():
    with pytest.raises(ConfigError, match="threshold"):
        LossConfig(threshold=0.0)
    with pytest.raises(ConfigError, match="no blocks"):
        obs, model, R, t = _known_overlap()
        multi_block_loss([], obs, model, R, t, LossConfig())


def test_token_free_match_term_rewards_matching_where_the_base_rate_cannot():
    """At the token plateau (half the mass on the token, the rest spread evenly) the paper's loss
    cannot tell a right match from a wrong one; the match term can, and weight 0 changes nothing."""
    from waldo.train.loss import matching_loss

    B, N = 1, 6
    obs_labels = torch.tensor([[[1, 2, 3, 0, 0, 0]]])  # rows 0-2 match model points 0-2
    model_labels = torch.tensor([[[1, 2, 3, 0, 0, 0]]])
    plateau = torch.zeros(B, N + 1, N + 1)
    plateau[:, 1:, 0] = math.log(N)  # p(token) = 1/2 for every row
    plateau[:, 0, 1:] = math.log(N)
    right = plateau.clone()
    for i in range(3):
        right[0, 1 + i, 1 + i] += 2.0  # the true match stands out among the model points
    base = matching_loss(plateau, obs_labels, model_labels)[0]
    assert torch.equal(base, matching_loss(plateau, obs_labels, model_labels, match_weight=0.0)[0])
    with_term = matching_loss(plateau, obs_labels, model_labels, match_weight=1.0)[0]
    with_term_right = matching_loss(right, obs_labels, model_labels, match_weight=1.0)[0]
    assert with_term > base  # the term adds -log(1/N) per side at the plateau
    assert with_term_right < with_term - 0.5
