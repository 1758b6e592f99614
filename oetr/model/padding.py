"""Padding masks as per-sample valid extents, carried through strided layers.

A padded image holds its pixels in the top-left ``h x w`` rectangle of the ``H x W`` input (padding at
the bottom and right only, as :func:`oetr.model.inference.pad_batch` makes it). The valid region is
therefore described exactly by its *extent* ``[B, 2]`` = ``(h, w)`` in the cells of the current
feature map. Each strided layer maps an extent with the convolution size formula, which is also
what the layer does to an unpadded image of that size. Zeroing the features outside the extent
before every spatial convolution makes the padded cells act like the zero padding an unpadded image
would see, so the valid cells are computed exactly as for the unpadded image (with BatchNorm in eval
mode: batch statistics in training mode include the padded cells).
"""

from __future__ import annotations

import torch
from torch import nn


def extent_from_mask(mask: torch.Tensor) -> torch.Tensor:
    """``[B, H, W]`` bool mask (True on image pixels) -> ``[B, 2]`` long extent ``(h, w)``.

    Raises:
        ValueError: a mask that is not a top-left-anchored rectangle.
    """
    h = mask.any(dim=2).sum(dim=1)
    w = mask.any(dim=1).sum(dim=1)
    if not torch.equal(extent_mask(torch.stack([h, w], 1), *mask.shape[1:]), mask):
        raise ValueError("a padding mask must be True on a top-left rectangle (pad at the bottom and right only)")
    return torch.stack([h, w], dim=1)


def extent_mask(extent: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """``[B, 2]`` extent -> ``[B, height, width]`` bool mask, True inside the extent."""
    rows = torch.arange(height, device=extent.device)[None, :, None] < extent[:, 0, None, None]
    cols = torch.arange(width, device=extent.device)[None, None, :] < extent[:, 1, None, None]
    return rows & cols


def zero_outside(x: torch.Tensor, extent: torch.Tensor | None) -> torch.Tensor:
    """``[B, C, H, W]`` features with the cells outside ``extent`` set to 0 (identity when ``None``)."""
    if extent is None:
        return x
    return x * extent_mask(extent, *x.shape[-2:])[:, None].to(x.dtype)


def strided_extent(extent: torch.Tensor | None, layer: nn.Conv2d | nn.MaxPool2d) -> torch.Tensor | None:
    """Extent after ``layer``: ``floor((n + 2p - k) / s) + 1`` per axis (dilation 1)."""
    if extent is None:
        return None
    k, s, p = (_pair(getattr(layer, name)) for name in ("kernel_size", "stride", "padding"))
    k, s, p = (torch.tensor(v, device=extent.device) for v in (k, s, p))
    return torch.div(extent + 2 * p - k, s, rounding_mode="floor") + 1


def _pair(v) -> tuple[int, int]:
    return (v, v) if isinstance(v, int) else tuple(v)
