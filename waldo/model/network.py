"""``WaldoNet``: backbone, point embedding, coarse matcher and dense matcher in one module.

Its methods are the network's stages; the orchestration between them (sampling, hypotheses,
SVD) lives in ``waldo.matching`` and ``waldo.pipeline`` so the same stages serve inference and
training. Leaf modules take explicit sizes; ``waldo.model.factory`` builds this from a config.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from waldo.model.backbone import ViTBackbone, sample_feature_map
from waldo.model.coarse import CoarseMatcher, GeometricStructureEmbedding
from waldo.model.dense import DenseMatcher, SetAbstractionEncoding

__all__ = ["PRIOR_GAIN_INIT", "PRIOR_SIGMA_INIT", "PriorPose", "WaldoNet"]

#: Initial gain of the prior kernel (in units of 1 / temperature, so 1.0 adds up to one cosine's
#: worth of logit) and its initial width (normalised units: 0.1 radius, half the correspondence
#: tolerance). Chosen on the seen validation set (docs/design-decisions.md).
PRIOR_GAIN_INIT = 0.5
PRIOR_SIGMA_INIT = 0.1

#: The registration prior's pose per sample: R (B, 3, 3), t (B, 3) with p_obs = R p_model + t in
#: normalised units, and found (B,) 1.0 where a prior exists (0.0: the kernel adds nothing).
PriorPose = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


class WaldoNet(nn.Module):
    """The learnable part of WALDO / SAM-6D (the two differ only in ``token_layout``)."""

    def __init__(
        self,
        backbone: ViTBackbone,
        feature_dim: int,
        width: int,
        heads: int,
        embed_dim: int,
        ffn_mult: int,
        coarse_blocks: int,
        dense_blocks: int,
        dense_width: int,
        dense_heads: int,
        temperature: float,
        token_layout: str,
        sigma_d: float,
        sigma_a_deg: float,
        angle_k: int,
        sa_radii: tuple[float, ...],
        image_size: int,
        descriptor_dim: int = 0,
        prior_dim: int = 0,
        prior_kernel: bool = False,
    ) -> None:
        super().__init__()
        self.image_size = image_size
        self.backbone = backbone
        self.descriptor_dim = descriptor_dim
        # per-point input: backbone feature + the point's own colour (cheap, helps from scratch)
        self.point_embed = nn.Sequential(nn.Linear(feature_dim + 3, width), nn.GELU(), nn.Linear(width, width))
        # training-free geometric descriptors (FPFH), embedded on their own and added: a signal the
        # matcher can use from step 0 while the from-scratch image features are still noise
        self.descriptor_embed = (
            nn.Sequential(nn.Linear(descriptor_dim, width), nn.GELU(), nn.Linear(width, width)) if descriptor_dim > 0 else None
        )
        # the registration prior's features (waldo.prior), added to the coarse stage's input; the
        # last layer starts at zero, so a network grafted onto trained weights starts as they were
        self.prior_dim = prior_dim
        self.prior_embed = (
            nn.Sequential(nn.Linear(prior_dim, width), nn.GELU(), nn.Linear(width, width)) if prior_dim > 0 else None
        )
        if self.prior_embed is not None:
            last = self.prior_embed[2]
            assert isinstance(last, nn.Linear)
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
        # the prior's kernel on the coarse assignment: observed point i and model point j gain
        # gain_b / tau * exp(-|R^T (p_i - t) - m_j|^2 / 2 sigma^2) logit in block b, so "the prior
        # puts them at the same place" is a similarity from step 0 (learnt: per-block gains, sigma)
        self.prior_kernel = prior_kernel
        if prior_kernel:
            self.prior_gain = nn.Parameter(torch.full((coarse_blocks,), PRIOR_GAIN_INIT))
            self.prior_log_sigma = nn.Parameter(torch.tensor(math.log(PRIOR_SIGMA_INIT)))
        self.coarse_in = nn.Linear(width, width)
        self.dense_in = nn.Linear(width, dense_width)
        self.coarse_geo = GeometricStructureEmbedding(embed_dim, sigma_d, sigma_a_deg, angle_k)
        self.dense_geo = GeometricStructureEmbedding(embed_dim, sigma_d, sigma_a_deg, angle_k)
        self.coarse = CoarseMatcher(width, heads, embed_dim, ffn_mult, coarse_blocks, temperature, token_layout)
        self.position = SetAbstractionEncoding(sa_radii, dense_width)
        self.dense = DenseMatcher(dense_width, dense_heads, embed_dim, ffn_mult, dense_blocks, temperature, token_layout)

    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        """(M, 3, S, S) float in [0, 1] -> (M, C, S/16, S/16) feature maps."""
        return self.backbone(images)

    def point_features(
        self,
        feature_maps: torch.Tensor,
        image_index: torch.Tensor,
        uv_px: torch.Tensor,
        rgb: torch.Tensor,
        descriptors: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Per-point embeddings (B, N, width) from feature maps (M, C, h, w), image_index (B, N),
        uv_px (B, N, 2) crop pixels, rgb (B, N, 3) in [0, 1] and descriptors (B, N, D)."""
        feats = sample_feature_map(feature_maps, image_index, uv_px, self.image_size)
        emb = self.point_embed(torch.cat([feats, rgb], dim=-1))
        if self.descriptor_embed is not None:
            if descriptors is None or descriptors.shape[-1] != self.descriptor_dim:
                got = None if descriptors is None else tuple(descriptors.shape)
                raise ValueError(f"this network embeds {self.descriptor_dim}-d point descriptors; got {got}")
            emb = emb + self.descriptor_embed(descriptors.to(emb.dtype))
        return emb

    def coarse_logits(
        self,
        emb_o: torch.Tensor,
        pts_o: torch.Tensor,
        nrm_o: torch.Tensor,
        emb_m: torch.Tensor,
        pts_m: torch.Tensor,
        nrm_m: torch.Tensor,
        all_blocks: bool = True,
        geo_m: torch.Tensor | None = None,
        prior_o: torch.Tensor | None = None,
        prior_m: torch.Tensor | None = None,
        prior_pose: PriorPose | None = None,
        geo_o: torch.Tensor | None = None,
    ) -> list[torch.Tensor]:
        """Coarse assignment logits per block, (B, 1+No, 1+Nm), from embeddings and geometry.

        ``geo_m``: the model side's ``coarse_geometry`` when cached (it is fixed per object);
        ``geo_o``: the observed side's, when one observation is matched more than once.
        ``prior_o`` / ``prior_m``: (B, N, prior_dim) registration-prior features of the coarse
        points (``waldo.prior.prior_features``), required by a network built with a prior.
        ``prior_pose``: the prior's pose, required by a network built with the prior kernel.
        """
        if geo_o is None:
            geo_o = self.coarse_geo(pts_o, nrm_o)
        if geo_m is None:
            geo_m = self.coarse_geo(pts_m, nrm_m)
        x_o, x_m = self.coarse_in(emb_o), self.coarse_in(emb_m)
        if self.prior_embed is not None:
            for name, f in (("prior_o", prior_o), ("prior_m", prior_m)):
                if f is None or f.shape[-1] != self.prior_dim:
                    raise ValueError(f"this network reads {self.prior_dim}-d registration-prior features; {name} is "
                                     f"{None if f is None else tuple(f.shape)}")
            assert prior_o is not None and prior_m is not None  # checked just above
            x_o = x_o + self.prior_embed(prior_o.to(x_o.dtype))
            x_m = x_m + self.prior_embed(prior_m.to(x_m.dtype))
        logits = self.coarse(x_o, x_m, geo_o, geo_m, all_blocks=all_blocks)
        if not self.prior_kernel:
            return logits
        if prior_pose is None:
            raise ValueError("this network adds the registration prior's kernel to its coarse logits; pass prior_pose")
        kernel = self.prior_kernel_matrix(pts_o, pts_m, prior_pose)
        gains = self.prior_gain if all_blocks else self.prior_gain[-1:]
        return [lg + (g / self.coarse.temperature) * kernel for g, lg in zip(gains, logits, strict=True)]

    def prior_kernel_matrix(self, pts_o: torch.Tensor, pts_m: torch.Tensor, prior_pose: PriorPose) -> torch.Tensor:
        """(B, 1+No, 1+Nm) Gaussian closeness of every (observed, model) coarse pair under the
        prior's pose, zero in the token row and column and for samples without a prior."""
        R, t, found = prior_pose
        q = (pts_o - t[:, None].to(pts_o.dtype)) @ R.to(pts_o.dtype)  # rows R^T (p - t): model frame
        d2 = torch.cdist(q, pts_m).square()
        sigma = self.prior_log_sigma.exp()
        k = torch.exp(-d2 / (2.0 * sigma * sigma)) * found.to(pts_o.dtype)[:, None, None]
        return F.pad(k, (1, 0, 1, 0))

    def coarse_geometry(self, pts: torch.Tensor, nrm: torch.Tensor) -> torch.Tensor:
        """Geometric structure embedding (B, N, N, E) of a coarse set."""
        return self.coarse_geo(pts, nrm)

    def dense_geometry(self, pts: torch.Tensor, nrm: torch.Tensor) -> torch.Tensor:
        """Geometric structure embedding of a sparse set (B, Ns, Ns, E); invariant to the
        hypothesis pose, so inference computes it once per instance."""
        return self.dense_geo(pts, nrm)

    def dense_logits(
        self,
        emb_o: torch.Tensor,
        pts_o_model: torch.Tensor,
        nrm_o_model: torch.Tensor,
        groups_o: list[torch.Tensor],
        emb_m: torch.Tensor,
        pts_m: torch.Tensor,
        nrm_m: torch.Tensor,
        groups_m: list[torch.Tensor],
        sparse_o: torch.Tensor,
        sparse_m: torch.Tensor,
        geo_o: torch.Tensor,
        geo_m: torch.Tensor,
        all_blocks: bool = True,
    ) -> list[torch.Tensor]:
        """Dense assignment logits per block (B, 1+No, 1+Nm).

        pts_o_model / nrm_o_model: observed dense points and normals expressed in the MODEL frame
        under the hypothesis, (B, No, 3); the model's in its own frame, (B, Nm, 3). groups_*:
        per SA scale (B, N, S) neighbour indices. sparse_*: (B, Ns) indices into the dense sets.
        Every model-side tensor (and emb_o) may have batch 1 to be shared by all B hypotheses.
        """
        B = pts_o_model.shape[0]
        pe_o = self.position(pts_o_model, nrm_o_model, groups_o)
        # model-side inputs may come with batch 1 (shared by all hypotheses): encode once, expand
        x_m = self.dense_in(emb_m) + self.position(pts_m, nrm_m, groups_m)
        x_m = x_m.expand(B, -1, -1)
        x_o = (self.dense_in(emb_o) + pe_o).expand(B, -1, -1)
        return self.dense(x_o, x_m, sparse_o, sparse_m, geo_o, geo_m, all_blocks=all_blocks)
