"""The training interface: samples built like inference, every block's logits and indices."""

import numpy as np
import torch

from tests.waldo.conftest import with_tiny_backbone
from waldo.config import preset
from waldo.geometry import nearest_neighbour_labels
from waldo.model import build_network
from waldo.train.samples import build_training_sample, forward_train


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
