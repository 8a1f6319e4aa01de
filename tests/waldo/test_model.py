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
        coarse = net.coarse_logits(emb, pts, nrm, emb, pts, nrm, all_blocks=True, prior_o=prior, prior_m=prior)
        assert len(coarse) == cfg.matcher.coarse_blocks and coarse[0].shape == (B, Nc + 1, Nc + 1)
        embd = torch.randn(B, Nd, cfg.matcher.width)
        ptsd = torch.randn(B, Nd, 3)
        nrmd = torch.nn.functional.normalize(torch.randn(B, Nd, 3), dim=-1)
        groups = [torch.randint(0, Nd, (B, Nd, s)) for s in cfg.matcher.sa_samples]
        sparse = torch.stack([torch.randperm(Nd)[:16] for _ in range(B)])
        geo = net.dense_geometry(torch.gather(ptsd, 1, sparse[..., None].expand(B, 16, 3)), nrmd[:, :16])
        dense = net.dense_logits(embd, ptsd, nrmd, groups, embd, ptsd, nrmd, groups, sparse, sparse, geo, geo)
        assert len(dense) == cfg.matcher.dense_blocks and dense[-1].shape == (B, Nd + 1, Nd + 1)
