"""Frozen pretrained trunks that give stride-8 feature maps: XFeat and EfficientNet-Lite0.

Both run on each image's valid region *alone* (the top-left ``h x w`` of a padded batch), so a padded
image gives exactly the features of the unpadded one whatever the network does at its borders
(instance normalisation, resampling of coarse maps); the maps are then zero-padded back into a batch
with their extent in cells, ``ceil(h / 8) x ceil(w / 8)``. Frozen means: no gradients, BatchNorm on its
running statistics, in training too; the weights still live in the state dict, so a checkpoint is
self-contained.

Inputs are ImageNet-normalised RGB (:func:`oetr.model.inference.normalize_image`), as for every backbone of
:class:`oetr.model.OETR`; each trunk converts them to what its weights expect.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812 (the usual name)
from torch import nn

from oetr.model.inference import IMAGENET_MEAN, IMAGENET_STD

from .efficientnet import EfficientNetLite0, load_efficientnet_weights
from .xfeat import XFeatBackbone, load_xfeat_weights

STRIDE = 8


def unnormalize(x: torch.Tensor) -> torch.Tensor:
    """ImageNet-normalised ``[B, 3, H, W]`` -> RGB in ``[0, 1]``."""
    mean = x.new_tensor(IMAGENET_MEAN)[:, None, None]
    std = x.new_tensor(IMAGENET_STD)[:, None, None]
    return x * std + mean


def unnormalized_grey(x: torch.Tensor) -> torch.Tensor:
    """ImageNet-normalised ``[B, 3, H, W]`` -> ``[B, 1, H, W]`` mean of R, G and B in ``[0, 1]``: the mean of
    :func:`unnormalize`, as one 1x1 convolution (one pass, fast in either memory layout)."""
    std = x.new_tensor(IMAGENET_STD).reshape(1, 3, 1, 1)
    return F.conv2d(x, std / 3, x.new_tensor(IMAGENET_MEAN).sum(0, keepdim=True) / 3)


class FrozenTrunk(nn.Module):
    """Base: per-image, gradient-free feature extraction (see the module docstring).

    Subclasses set ``out_channels`` and implement :meth:`image_features` for one unpadded image.
    """

    stride = STRIDE
    out_channels: int

    def image_features(self, x: torch.Tensor) -> torch.Tensor:
        """``[1, 3, h, w]`` float32 ImageNet-normalised RGB -> ``[1, C, ceil(h/8), ceil(w/8)]``."""
        raise NotImplementedError

    def train(self, mode: bool = True):
        return super().train(False)  # always on running statistics

    def forward(self, x: torch.Tensor, extent: torch.Tensor | None = None):
        """
        Args:
            x: ``[B, 3, H, W]`` ImageNet-normalised RGB; extent: ``[B, 2]`` valid ``(h, w)`` pixels or ``None``.
        Returns:
            ``[B, C, ceil(H/8), ceil(W/8)]`` features (zero outside each image) and their ``[B, 2]``
            extent in cells (``None`` when ``extent`` is).
        """
        b, _, height, width = x.shape
        sizes = [(height, width)] * b if extent is None else [tuple(int(v) for v in e) for e in extent]
        out = x.new_zeros(b, self.out_channels, -(-height // STRIDE), -(-width // STRIDE))
        with torch.no_grad():
            x = x.float()
            for i, (h, w) in enumerate(sizes):
                f = self.image_features(x[i : i + 1, :, :h, :w])
                out[i, :, : f.shape[-2], : f.shape[-1]] = f[0].to(out.dtype)
        if extent is None:
            return out, None
        return out, torch.div(extent + STRIDE - 1, STRIDE, rounding_mode="floor")


class XFeatTrunk(FrozenTrunk):
    """XFeat's 64-D descriptors (L2-normalised per cell), trained for matching (see :mod:`oetr.model.xfeat`)."""

    out_channels = XFeatBackbone.out_channels

    def __init__(self):
        super().__init__()
        self.net = XFeatBackbone()
        self.net.requires_grad_(False)

    def image_features(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.net.from_grey(unnormalized_grey(x)), dim=1)

    def load_pretrained(self, path: str | Path | None = None) -> Path:
        return load_xfeat_weights(self.net, path)


class EfficientNetTrunk(FrozenTrunk):
    """EfficientNet-Lite0's stride-8 map (40 ch) beside its stride-16 map (112 ch) resampled onto it: 152 ch."""

    out_channels = 40 + 112

    def __init__(self):
        super().__init__()
        self.net = EfficientNetLite0(last_stage=5)
        self.net.requires_grad_(False)

    def image_features(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        x = F.pad(EfficientNetLite0.normalize(unnormalize(x) * 255), (0, -w % 16, 0, -h % 16))  # strides 8, 16 align
        f8, f16 = self.net.features(x, (3, 5))
        f = torch.cat([f8, F.interpolate(f16, f8.shape[-2:], mode="bilinear")], dim=1)
        return f[..., : -(-h // STRIDE), : -(-w // STRIDE)]

    def load_pretrained(self, path: str | Path | None = None) -> Path:
        return load_efficientnet_weights(self.net, path)


TRUNKS = {"xfeat": XFeatTrunk, "efficientnet-lite0": EfficientNetTrunk}
