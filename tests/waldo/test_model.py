import numpy as np
import torch

from waldo.config import preset
from waldo.geometry import random_rotation
from waldo.model import build_network, count_parameters
from waldo.model.coarse import GeometricStructureEmbedding
from waldo.model.layers import dual_softmax


def test_geometric_structure_embedding_is_invariant_to_rigid_motion():
    torch.manual_seed(0)
    gse = GeometricStructureEmbedding(embed_dim=32, sigma_d=0.2, sigma_a_deg=15.0, angle_k=3).double()
    rng = np.random.default_rng(0)
    pts = torch.tensor(rng.uniform(-1, 1, size=(1, 60, 3)))
    nrm = torch.nn.functional.normalize(torch.tensor(rng.normal(size=(1, 60, 3))), dim=-1)
    R = torch.tensor(random_rotation(rng))
    t = torch.tensor([0.3, -2.0, 5.0], dtype=torch.float64)
    a = gse(pts, nrm)
    b = gse(pts @ R.T + t, nrm @ R.T)
    assert a.shape == (1, 60, 60, 32)
    torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)  # acos near +-1 amplifies rounding
    # ...but it does see the geometry: moving one point changes its rows
    moved = pts.clone()
    moved[0, 0] += 0.5
    assert not torch.allclose(gse(moved, nrm)[0, 0], a[0, 0])


def test_dual_softmax_is_the_product_of_row_and_column_softmax():
    x = torch.randn(2, 5, 7)
    S = dual_softmax(x)
    torch.testing.assert_close(S, torch.softmax(x, 2) * torch.softmax(x, 1))
    assert (S <= 1).all() and (S >= 0).all()


def test_token_layouts_differ_by_one_token():
    waldo = build_network(preset("waldo"))
    sam6d = build_network(preset("sam6d"))
    assert waldo.coarse.tokens.model_token is not None and sam6d.coarse.tokens.model_token is None
    width, dense_width = preset("waldo").matcher.width, preset("waldo").matcher.dense_width
    assert count_parameters(waldo) - count_parameters(sam6d) == width + dense_width


def test_build_network_is_seeded():
    a = build_network(preset("waldo"), seed=3).state_dict()
    b = build_network(preset("waldo"), seed=3).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_every_block_returns_logits_with_token_row_and_column():
    cfg = preset("waldo").replace(**{"matcher.sparse_points": 16})
    net = build_network(cfg).eval()
    B, Nc, Nd = 2, 20, 40
    emb = torch.randn(B, Nc, cfg.matcher.width)
    pts = torch.randn(B, Nc, 3)
    nrm = torch.nn.functional.normalize(torch.randn(B, Nc, 3), dim=-1)
    with torch.no_grad():
        prior = torch.randn(B, Nc, net.prior_dim)
        pose = (torch.eye(3).expand(B, 3, 3), torch.zeros(B, 3), torch.ones(B))
        coarse = net.coarse_logits(emb, pts, nrm, emb, pts, nrm, all_blocks=True, prior_o=prior, prior_m=prior, prior_pose=pose)
        assert len(coarse) == cfg.matcher.coarse_blocks and coarse[0].shape == (B, Nc + 1, Nc + 1)
        embd = torch.randn(B, Nd, cfg.matcher.width)
        ptsd = torch.randn(B, Nd, 3)
        nrmd = torch.nn.functional.normalize(torch.randn(B, Nd, 3), dim=-1)
        groups = [torch.randint(0, Nd, (B, Nd, s)) for s in cfg.matcher.sa_samples]
        sparse = torch.stack([torch.randperm(Nd)[:16] for _ in range(B)])
        geo = net.dense_geometry(torch.gather(ptsd, 1, sparse[..., None].expand(B, 16, 3)), nrmd[:, :16])
        dense = net.dense_logits(embd, ptsd, nrmd, groups, embd, ptsd, nrmd, groups, sparse, sparse, geo, geo)
        assert len(dense) == cfg.matcher.dense_blocks and dense[-1].shape == (B, Nd + 1, Nd + 1)


def test_prior_kernel_adds_gain_over_temperature_times_closeness_under_the_prior_pose():
    """The prior kernel: pair (i, j) gains gain / tau * exp(-|R^T (p_i - t) - m_j|^2 / 2 sigma^2)
    logit, nothing in the token row / column or without a prior, and its gain learns."""
    cfg = preset("waldo").replace(**{"matcher.prior_kernel": True})
    plain = build_network(cfg.replace(**{"matcher.prior_kernel": False}), seed=1).eval()
    net = build_network(cfg, seed=1).eval()
    net.load_state_dict(plain.state_dict(), strict=False)
    B, Nc = 2, 12
    rng = np.random.default_rng(0)
    pts_m = torch.tensor(rng.uniform(-1, 1, size=(B, Nc, 3)), dtype=torch.float32)
    R = torch.tensor(np.stack([random_rotation(rng) for _ in range(B)]), dtype=torch.float32)
    t = torch.tensor(rng.normal(size=(B, 3)), dtype=torch.float32)
    pts_o = pts_m.flip(1) @ R.transpose(1, 2) + t[:, None]  # observed i is model point Nc-1-i under (R, t)
    nrm = torch.nn.functional.normalize(torch.randn(B, Nc, 3), dim=-1)
    emb = torch.randn(B, Nc, cfg.matcher.width)
    prior = torch.randn(B, Nc, net.prior_dim)
    found = torch.tensor([1.0, 0.0])
    args = (emb, pts_o, nrm, emb, pts_m, nrm)
    with torch.no_grad():
        base = plain.coarse_logits(*args, prior_o=prior, prior_m=prior)
        with_kernel = net.coarse_logits(*args, prior_o=prior, prior_m=prior, prior_pose=(R, t, found))
    gain, tau = net.prior_gain.detach(), cfg.matcher.temperature
    for b in range(cfg.matcher.coarse_blocks):
        delta = with_kernel[b] - base[b]
        assert torch.all(delta[:, 0] == 0) and torch.all(delta[:, :, 0] == 0)  # tokens untouched
        assert torch.all(delta[1] == 0)  # no prior found: nothing added
        diag = delta[0, 1:, 1:].flip(1).diagonal()  # the pairs the pose maps onto each other
        torch.testing.assert_close(diag, torch.full((Nc,), float(gain[b]) / tau), atol=1e-4, rtol=1e-4)
        assert (delta[0, 1:, 1:] <= float(gain[b]) / tau + 1e-4).all()
    # the gain and the width get gradients (they are learnt)
    out = net.coarse_logits(*args, prior_o=prior, prior_m=prior, prior_pose=(R, t, found))
    sum(o[0, 1:, 1:].flip(1).diagonal().sum() for o in out).backward()
    assert net.prior_gain.grad is not None and (net.prior_gain.grad > 0).all()
    assert net.prior_log_sigma.grad is not None
    with torch.no_grad():
        try:
            net.coarse_logits(*args, prior_o=prior, prior_m=prior)
        except ValueError as exc:
            assert "prior_pose" in str(exc)
        else:
            raise AssertionError("a kernel network without prior_pose must refuse")
