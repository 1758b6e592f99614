"""Checks on the network's inputs, and the uint8 pixels recovered from them (for the evidence)."""

from __future__ import annotations

import numpy as np
import torch

from .padding import extent_from_mask
from .trunks import unnormalize


def rgb_uint8(image: torch.Tensor, extent: torch.Tensor | None) -> list[np.ndarray]:
    """The valid pixels of each ImageNet-normalised ``[B, 3, H, W]`` image as ``(h, w, 3)`` uint8 RGB:
    the pixels the network was given, recovered exactly (the normalisation's error is far below 0.5)."""
    rgb = unnormalize(image.detach().float()).mul(255).round().clamp(0, 255).to(torch.uint8)
    rgb = rgb.permute(0, 2, 3, 1).cpu().numpy()
    h, w = image.shape[-2:]
    sizes = [(h, w)] * len(rgb) if extent is None else [tuple(int(v) for v in e) for e in extent]
    return [np.ascontiguousarray(x[:eh, :ew]) for x, (eh, ew) in zip(rgb, sizes, strict=True)]


def check_image(image, mask, batch: int, stride: int, name: str):
    """Validate one network input; returns its ``[B, 2]`` size ``(W, H)`` and extent (``None`` if unpadded)."""
    if not isinstance(image, torch.Tensor) or image.ndim != 4 or image.shape[1] != 3:
        shape = tuple(image.shape) if isinstance(image, torch.Tensor) else type(image).__name__
        raise ValueError(f"image{name} must be a [B, 3, H, W] tensor, got {shape}")
    if not image.is_floating_point():
        raise TypeError(f"image{name} must be a normalised floating-point tensor, got {image.dtype}")
    if image.shape[0] != batch:
        raise ValueError(f"image0 and image1 have different batch sizes ({batch} and {image.shape[0]})")
    h, w = image.shape[-2:]
    if min(h, w) < stride:
        raise ValueError(f"image{name} is {w}x{h}: both sides must be at least {stride} px (the network stride)")
    if mask is None:
        return image.new_tensor([[w, h]], dtype=torch.float32).repeat(batch, 1), None
    if mask.shape != (batch, h, w) or mask.dtype != torch.bool:
        got = f"{mask.dtype} {tuple(mask.shape)}"
        raise ValueError(f"mask{name} must be a [B, H, W] = {[batch, h, w]} bool tensor, got {got}")
    extent = extent_from_mask(mask)
    if extent.min() < stride:
        raise ValueError(f"mask{name}: every image must be at least {stride} px on each side")
    size = extent.flip(-1).float()
    return size, None if bool((extent == extent.new_tensor([h, w])).all()) else extent
