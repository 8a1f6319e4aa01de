"""Image backbone: a small ViT (optionally with a convolutional patch stem) whose patch tokens
from several depths are concatenated, projected, and read per point by bilinear interpolation.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["ConvStem", "ViTBlock", "ViTBackbone", "sample_feature_map"]


class ConvStem(nn.Module):
    """Four stride-2 3x3 convolutions (BN + GELU): (B, 3, S, S) -> (B, width, S/16, S/16).

    A convolutional stem gives the ViT locality and translation equivariance it would otherwise
    have to learn; without pretraining (none is available here) it trains markedly faster.
    """

    def __init__(self, width: int) -> None:
        super().__init__()
        chans = [3, width // 8, width // 4, width // 2, width]
        layers: list[nn.Module] = []
        for c_in, c_out in zip(chans[:-1], chans[1:], strict=True):
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.GELU()]
        layers.append(nn.Conv2d(width, width, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class ViTBlock(nn.Module):
    """Pre-norm transformer encoder block."""

    def __init__(self, width: int, heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(width)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(width)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class ViTBackbone(nn.Module):
    mean: torch.Tensor  # registered buffers, typed for the checker
    std: torch.Tensor
    """(M, 3, S, S) images in [0, 1] -> (M, out_dim, S/p, S/p) feature maps.

    Patch tokens after each block in ``feature_blocks`` (1-based) are concatenated and projected
    by one linear layer to ``out_dim`` (as SAM-6D does with ViT-B blocks 3/6/9/12).
    """

    def __init__(
        self,
        image_size: int,
        patch_size: int,
        width: int,
        depth: int,
        heads: int,
        feature_blocks: tuple[int, ...],
        out_dim: int,
        patch_stem: str = "conv",
    ) -> None:
        super().__init__()
        if patch_stem == "conv":
            if patch_size != 16:
                raise ValueError("the convolutional stem downsamples by 16; set backbone.patch_size=16")
            self.stem: nn.Module = ConvStem(width)
        elif patch_stem == "linear":
            self.stem = nn.Conv2d(3, width, patch_size, stride=patch_size)
        else:
            raise ValueError(f"backbone.patch_stem={patch_stem!r}; expected 'conv' or 'linear'")
        if not feature_blocks or max(feature_blocks) > depth or min(feature_blocks) < 1:
            raise ValueError(f"backbone.feature_blocks={feature_blocks} must lie in 1..{depth}")
        self.grid = image_size // patch_size
        self.pos = nn.Parameter(torch.randn(1, self.grid * self.grid, width) * 0.02)
        self.blocks = nn.ModuleList([ViTBlock(width, heads) for _ in range(depth)])
        self.feature_blocks = tuple(feature_blocks)
        self.norm = nn.LayerNorm(width * len(feature_blocks))
        self.proj = nn.Linear(width * len(feature_blocks), out_dim)
        # ImageNet statistics: a reasonable fixed normalisation for RGB crops
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.stem((images - self.mean) / self.std)  # (M, W, g, g)
        M, W, g, _ = x.shape
        x = x.flatten(2).transpose(1, 2) + self.pos
        taken = []
        for i, block in enumerate(self.blocks, start=1):
            x = block(x)
            if i in self.feature_blocks:
                taken.append(x)
        feats = self.proj(self.norm(torch.cat(taken, dim=-1)))  # (M, g*g, out)
        return feats.transpose(1, 2).reshape(M, -1, g, g)


def sample_feature_map(
    feature_maps: torch.Tensor, image_index: torch.Tensor, uv_px: torch.Tensor, image_size: int
) -> torch.Tensor:
    """Bilinear per-point features.

    feature_maps: (M, C, h, w). image_index: (B, N) long into M. uv_px: (B, N, 2) pixel
    coordinates (u, v) in the ``image_size`` crop. Returns (B, N, C).
    """
    B, N = image_index.shape
    C = feature_maps.shape[1]
    grid = (uv_px / image_size) * 2.0 - 1.0  # align_corners=False convention: -1/1 = outer edges
    flat_idx = image_index.reshape(-1)
    flat_grid = grid.reshape(-1, 2)
    order = torch.argsort(flat_idx, stable=True)
    images, counts = torch.unique_consecutive(flat_idx[order], return_counts=True)
    chunks = []
    start = 0
    for m, c in zip(images.tolist(), counts.tolist(), strict=True):
        g = flat_grid[order[start : start + c]].view(1, 1, -1, 2)
        vals = F.grid_sample(feature_maps[m : m + 1], g, mode="bilinear", align_corners=False, padding_mode="border")
        chunks.append(vals[0, :, 0].transpose(0, 1))
        start += c
    sorted_feats = torch.cat(chunks, dim=0)  # (B*N, C) in image order
    return sorted_feats[torch.argsort(order)].view(B, N, C)
