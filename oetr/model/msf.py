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
        x = zero_outside(self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2), extent)  # channels-last strides
        # Each branch gets its input in the layout it runs in: a mixed pair makes the convolution convert
        # (twice as slow), so give it the weights' layout, which is a no-op for channels-last weights.
        channels_last = x.device.type == "cpu" and (x.dtype != torch.float32 or torch.is_autocast_enabled("cpu"))
        ys = [branch(x.contiguous(memory_format=_layout(branch, channels_last))) for branch in self.branches]
        return self.fuse(torch.cat(ys, dim=1)), strided_extent(extent, self.branches[0])

    def use_cpu_layouts(self) -> None:
        """Store the branch weights in the layout their float32 CPU convolutions are fastest in: channels-last,
        except kernels of 16 and more, which oneDNN runs faster in the default one (measured, 1 and 2 threads:
        the paper's 16x16 branch over 256 channels 1.5-1.7x, at 640x480 and 1216x912; lite's 8x8 over 128 is
        1.3-1.8x faster channels-last, the smaller kernels within 10% either way)."""
        for branch in self.branches:
            large = branch.kernel_size[0] >= 16
            branch.to(memory_format=torch.contiguous_format if large else torch.channels_last)


def _layout(conv: nn.Conv2d, reduced_precision_cpu: bool) -> torch.memory_format:
    """The memory format for ``conv``'s input: its weights', or channels-last for a CPU convolution in reduced
    precision (oneDNN has no fast default-layout bfloat16 path: 9x slower for the paper's branches)."""
    if reduced_precision_cpu or conv.weight.is_contiguous(memory_format=torch.channels_last):
        return torch.channels_last
    return torch.contiguous_format
