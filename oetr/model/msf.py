"""Multi-scale kernel feature extractor (MSF, after CrossFormer's cross-scale embedding, Wang et al. 2021)."""

from __future__ import annotations

import torch
from torch import nn

from .padding import strided_extent, zero_outside


class MultiScaleFeatures(nn.Module):
    """Parallel stride-2 convolutions with growing kernels, concatenated and fused by a 1x1.

    ``[B, C_in, h, w]`` -> ``[B, C_out, h', w']`` with ``h' = floor((h - 2) / 2) + 1`` (half of an even
    ``h``). Every kernel ``k`` is even and padded by ``(k - 2) / 2``, so all branches land on the same
    grid. Large kernels get fewer channels to keep the cost down (paper: kernels 4/8/16 with
    256/128/128 channels). Features are layer-normalised per cell first, as in the official code.
    """

    def __init__(self, in_dim: int, out_dim: int, kernels=(4, 8, 16), channels=(256, 128, 128)):
        super().__init__()
        if len(kernels) != len(channels) or any(k % 2 or k < 2 for k in kernels):
            raise ValueError(f"MSF needs one channel count per even kernel, got {kernels} and {channels}")
        self.norm = nn.LayerNorm(in_dim)
        self.branches = nn.ModuleList(
            nn.Conv2d(in_dim, c, k, stride=2, padding=(k - 2) // 2) for k, c in zip(kernels, channels, strict=True)
        )
        self.fuse = nn.Conv2d(sum(channels), out_dim, 1)

    def forward(self, x: torch.Tensor, extent: torch.Tensor | None = None):
        """``x``: ``[B, C_in, h, w]``; ``extent``: ``[B, 2]`` valid cells or ``None``. Returns ``(y, extent')``."""
        x = self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        x = zero_outside(x, extent)
        x = self.fuse(torch.cat([branch(x) for branch in self.branches], dim=1))
        return x, strided_extent(extent, self.branches[0])
