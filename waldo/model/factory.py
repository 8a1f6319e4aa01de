"""The only place that reads a ``WaldoConfig`` to build the network.

Training (``waldo/train``) and inference share these entry points:

* ``build_network(config) -> WaldoNet`` (random initialisation, seeded by ``seed``).
* ``waldo.train.samples.build_training_sample(observation, object_model, R_gt, t_gt_mm, config, rng,
  views=None)`` -> ``TrainingSample`` (or None when the mask is empty / has no depth).
* ``waldo.train.samples.forward_train(net, samples, init_R, init_t, config, rng)`` ->
  ``TrainingOutputs`` with every coarse and dense block's logits (B, 1+No, 1+Nm) (Eq. 1 / tau;
  row 0 = observation-side token, column 0 = model-side token) and the sampled coarse/dense
  indices into ``sample.obs.points`` / ``sample.model.points``.
* ``waldo.geometry.nearest_neighbour_labels(pts_o, pts_m, R_gt, t_gt, 0.15)`` -> labels for the
  bidirectional cross-entropy of Eqs. 5-9 (0 = background / occluded, j + 1 = point j):
  ``CE(logits[:, 1:, :], y_o) + CE(logits[:, :, 1:].transpose(1, 2), y_m)``.
"""

from __future__ import annotations

import torch

from waldo.config import WaldoConfig
from waldo.descriptors import descriptor_dim
from waldo.model.backbone import ViTBackbone
from waldo.model.network import WaldoNet
from waldo.prior import PRIOR_DIM

__all__ = ["build_backbone", "build_network", "count_parameters"]


def build_backbone(config: WaldoConfig) -> ViTBackbone:
    """The image backbone described by ``config.backbone``."""
    b = config.backbone
    return ViTBackbone(b.image_size, b.patch_size, b.width, b.depth, b.heads, b.feature_blocks, b.out_dim, b.patch_stem)


def build_network(config: WaldoConfig, seed: int = 0) -> WaldoNet:
    """A randomly initialised ``WaldoNet`` for ``config`` (deterministic for ``seed``)."""
    m = config.matcher
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = WaldoNet(
            backbone=build_backbone(config),
            feature_dim=config.backbone.out_dim,
            width=m.width,
            heads=m.heads,
            embed_dim=m.geo_embed_dim,
            ffn_mult=m.ffn_mult,
            coarse_blocks=m.coarse_blocks,
            dense_blocks=m.dense_blocks,
            dense_width=m.dense_width,
            dense_heads=m.dense_heads,
            temperature=m.temperature,
            token_layout=m.token_layout,
            sigma_d=m.sigma_d,
            sigma_a_deg=m.sigma_a_deg,
            angle_k=m.angle_k,
            sa_radii=tuple(m.sa_radii),
            image_size=config.backbone.image_size,
            descriptor_dim=descriptor_dim(tuple(m.descriptor_radii)),
            prior_dim=PRIOR_DIM if m.registration_prior else 0,
            prior_kernel=m.prior_kernel,
        )
    return net


def count_parameters(net: torch.nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in net.parameters() if p.requires_grad)
