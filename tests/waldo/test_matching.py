"""The training interface: samples built like inference, every block's logits and indices."""

import numpy as np
import pytest
import torch

from tests.waldo.conftest import with_tiny_backbone
from waldo.config import preset
from waldo.errors import WaldoError
from waldo.geometry import nearest_neighbour_labels
from waldo.matching import build_training_sample, forward_train
from waldo.model import build_network


def test_training_forward_returns_every_block(box_scene):
    cfg = with_tiny_backbone(preset("waldo")).replace(**{
        "matcher.coarse_points": 64, "matcher.dense_points": 128, "matcher.sparse_points": 32,
        "pipeline.observed_points": 512, "pipeline.model_points": 1024,
    })
    rng = np.random.default_rng(0)
    sample = build_training_sample(box_scene.observation, box_scene.model, box_scene.R_gt, box_scene.t_gt_mm, cfg, rng, views=np.arange(0, 42, 7))
    assert sample is not None and sample.model.crops.shape[0] == 6
    # the GT pose maps model points onto the observation (normalised units)
    y_o, _ = nearest_neighbour_labels(sample.obs.points, sample.model.points, sample.R_gt, sample.t_gt, 0.15)
    assert (y_o > 0).mean() > 0.9
    net = build_network(cfg)
    out = forward_train(net, [sample, sample], np.stack([sample.R_gt] * 2), np.stack([sample.t_gt] * 2), cfg, rng)
    assert len(out.coarse_logits) == 3 and len(out.dense_logits) == 3
    assert out.coarse_logits[0].shape == (2, 65, 65) and out.dense_logits[-1].shape == (2, 129, 129)
    assert out.obs_dense_idx.shape == (2, 128) and out.model_coarse_idx.max() < 1024
    loss = sum(torch.logsumexp(x, dim=-1).mean() for x in out.coarse_logits + out.dense_logits)
    loss.backward()
    assert net.backbone.proj.weight.grad is not None and net.dense.tokens.obs_token.grad is not None


def test_dynamic_dense_sampling_concentrates_on_visible_points():
    from waldo.matching import select_dense

    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, size=(2000, 3))
    visibility = (pts[:, 0] > 0.5).astype(float)  # a quarter of the cloud is visible
    for name, low, high in (("waldo", 0.8, 1.0), ("sam6d", 0.1, 0.4)):
        idx = select_dense(pts, visibility, 400, preset(name), np.random.default_rng(1))
        assert len(set(idx.tolist())) == 400  # without replacement
        assert low <= visibility[idx].mean() <= high, name


def test_visibility_power_sharpens_a_flat_but_informative_draw():
    """An under-confident token (visible points 0.6, occluded 0.4) barely tilts a draw proportional
    to visibility; a higher ``pipeline.visibility_power`` puts more of the sample on visible points."""
    from waldo.matching import select_dense

    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, size=(4000, 3))
    visible = pts[:, 0] > 0.0
    visibility = np.where(visible, 0.6, 0.4)
    shares = []
    for power in (1.0, 4.0, 16.0):
        cfg = preset("waldo").replace(**{"pipeline.visibility_power": power, "pipeline.sampling_method": "gumbel"})
        idx = select_dense(pts, visibility, 500, cfg, np.random.default_rng(1))
        assert len(set(idx.tolist())) == 500
        shares.append(visible[idx].mean())
    assert shares[0] < shares[1] < shares[2]
    assert 0.5 < shares[0] < 0.7 and shares[2] > 0.95  # 0.6 : 0.4 -> 0.6^16 : 0.4^16 = 657 : 1


def test_visibility_power_must_be_positive():
    with pytest.raises(WaldoError, match="visibility_power"):
        preset("waldo").replace(**{"pipeline.visibility_power": 0.0})


def test_dynamic_dense_sampling_by_weighted_farthest_points():
    from waldo.matching import select_dense

    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, size=(2000, 3))
    visibility = np.where(pts[:, 0] > 0.5, 0.9, 0.1)
    cfg = preset("waldo").replace(**{"pipeline.sampling_method": "fps", "pipeline.visibility_power": 2.0})
    idx = select_dense(pts, visibility, 300, cfg, np.random.default_rng(1))
    assert len(set(idx.tolist())) == 300
    assert visibility[idx].mean() > 0.7  # the visible quarter first, at 9x the spacing weight
    with pytest.raises(WaldoError, match="sampling_method"):
        preset("waldo").replace(**{"pipeline.sampling_method": "random"})
