"""OETR: overlap estimation between two images with a transformer (Chen et al., AAAI 2022).

Given an image pair, one box per image around the region both images see. The network:

    ResNet-50 to layer3 (stride 16) -> 1x1 projection -> MSF (stride 32)
    -> sine positional encoding, added in every layer -> N x (self, cross) linear attention
    -> one learned query per image, decoded against its image's features
    -> WS-centerness (expected centre) + box head (sides t, l, b, r)  ->  box.

Example:

    model = OETR.from_checkpoint("oetr.ckpt")
    boxes = model.predict(image0, image1, color="rgb")  # numpy uint8 images
    boxes["box0"], boxes["box1"]                          # xyxy in each image's own pixels
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .. import inference
from .attention import CorrelationEncoder, sine_positional_encoding
from .backbone import ResNetTrunk, load_imagenet_weights
from .heads import BoxHead, CenterHead, QueryDecoder, clip_to_image, sides_to_xyxy
from .msf import MultiScaleFeatures
from .padding import extent_from_mask, extent_mask


@dataclass(frozen=True)
class OETRConfig:
    """Widths and depths of the network, and its inference resolution.

    Attributes:
        backbone_width: ResNet stem width (64 = ResNet-50; layer3 has ``16 * width`` channels).
        backbone_blocks: bottleneck blocks in layer1..3 (ResNet-50: 3, 4, 6).
        frozen_bn: BatchNorm always in eval mode (for ImageNet weights; see ``ResNetTrunk``).
        dim: transformer width (the 1x1 projection of layer3 and everything after it).
        msf_kernels, msf_channels: MSF kernel sizes (even) and their output channels.
        heads: attention heads.
        encoder_layers: (self, cross) attention pairs.
        decoder_layers: query decoder layers.
        mlp_ratio: hidden width of the transformer MLPs, in multiples of ``dim``.
        head_groups: GroupNorm groups of the centre head.
        long_side: long side in pixels that ``predict`` resizes images to.
    """

    backbone_width: int = 64
    backbone_blocks: tuple[int, int, int] = (3, 4, 6)
    frozen_bn: bool = True
    dim: int = 256
    msf_kernels: tuple[int, ...] = (4, 8, 16)
    msf_channels: tuple[int, ...] = (256, 128, 128)
    heads: int = 8
    encoder_layers: int = 4
    decoder_layers: int = 2
    mlp_ratio: int = 2
    head_groups: int = 32
    long_side: int = 1200

    def to_dict(self) -> dict:
        """A JSON-able dict (tuples as lists) that :meth:`from_dict` reads back."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> OETRConfig:
        """Build from a (possibly partial) dict; missing fields take the ``paper`` defaults.

        Raises:
            ValueError: unknown fields.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown OETR config fields {unknown}; known: {sorted(names)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


PRESETS: dict[str, OETRConfig] = {
    # The paper's network: ResNet-50 (ImageNet weights expected, hence frozen BatchNorm), 256-wide
    # transformer, 4 (self, cross) pairs, 8 heads, 2 decoder layers; 1200 px long side (1216 padded).
    "paper": OETRConfig(),
    # A fast CPU network for tests and demos (~30 ms per 256 px pair on one core): ResNet width 16
    # with one block per stage (trained from scratch, so BatchNorm learns), 64-wide transformer,
    # 2 (self, cross) pairs, 4 heads, 1 decoder layer; 320 px long side.
    "small": OETRConfig(
        backbone_width=16,
        backbone_blocks=(1, 1, 1),
        frozen_bn=False,
        dim=64,
        msf_channels=(64, 32, 32),
        heads=4,
        encoder_layers=2,
        decoder_layers=1,
        head_groups=16,
        long_side=320,
    ),
}


class OETR(nn.Module):
    """The overlap estimator. ``OETR("paper")``, ``OETR("small")`` or ``OETR(OETRConfig(...))``.

    Pixel convention: ``(0, 0)`` is the top-left corner of the top-left pixel; boxes are
    ``[x0, y0, x1, y1]``.
    """

    stride = 32  # input pixels per cell of the correlated feature maps
    default_conf = PRESETS["paper"]

    def __init__(self, conf: OETRConfig | str | dict = "paper"):
        super().__init__()
        if isinstance(conf, str):
            if conf not in PRESETS:
                raise ValueError(f"unknown OETR preset {conf!r}; presets: {sorted(PRESETS)}")
            conf = PRESETS[conf]
        elif isinstance(conf, dict):
            conf = OETRConfig.from_dict(conf)
        self.conf = conf
        self.backbone = ResNetTrunk(conf.backbone_width, conf.backbone_blocks, conf.frozen_bn)
        self.input_proj = nn.Conv2d(self.backbone.out_channels, conf.dim, 1)
        self.msf = MultiScaleFeatures(conf.dim, conf.dim, conf.msf_kernels, conf.msf_channels)
        self.encoder = CorrelationEncoder(conf.dim, conf.heads, conf.encoder_layers, conf.mlp_ratio)
        self.query0 = nn.Parameter(torch.randn(1, 1, conf.dim))
        self.query1 = nn.Parameter(torch.randn(1, 1, conf.dim))
        self.decoder = QueryDecoder(conf.dim, conf.heads, conf.decoder_layers, conf.mlp_ratio)
        self.center_head = CenterHead(conf.dim, conf.head_groups, self.stride)
        self.box_head = BoxHead(conf.dim)

    def load_backbone_weights(self, path: str | Path | None = None) -> Path:
        """Load torchvision ResNet-50 ImageNet weights from ``path`` (or torch hub's cache); see
        :func:`oetr.model.backbone.load_imagenet_weights`. Returns the file used."""
        return load_imagenet_weights(self.backbone, path)

    def forward(self, image0, image1, mask0=None, mask1=None) -> dict[str, torch.Tensor]:
        """
        Args:
            image0: ``[B, 3, H0, W0]`` ImageNet-normalised RGB (``oetr.inference.normalize_image``).
            image1: ``[B, 3, H1, W1]``, likewise.
            mask0, mask1: ``[B, H, W]`` bool, True on image pixels, which must fill a top-left
                rectangle (padding at the bottom and right); ``None``: nothing padded. Padded pixels
                take no part: a padded image gives the boxes of the unpadded one (BatchNorm in eval
                mode or frozen).
        Returns:
            float32 tensors, in input pixels; ``i`` is 0 or 1:
            ``box{i}``: ``[B, 4]`` xyxy, clipped to the image;
            ``center{i}``: ``[B, 2]`` WS-centerness centre ``(x, y)``;
            ``center{i}_swapped``: ``[B, 2]`` the centre in image ``i`` found with the *other*
            image's query (for the symmetric centre-consistency loss);
            ``sides{i}``: ``[B, 4]`` ``(t, l, b, r)`` as fractions of the image height / width;
            ``size{i}``: ``[B, 2]`` image size ``(W, H)`` without the padding;
            ``heatmap{i}``: ``[B, h, w]`` centre probabilities on the stride-32 grid (0 on padding).
        """
        b = image0.shape[0]
        size0, extent0 = _check_image(image0, mask0, b, self.stride, "0")
        size1, extent1 = _check_image(image1, mask1, b, self.stride, "1")

        (f0, e0), (f1, e1) = self._features(image0, extent0, image1, extent1)  # [B, C, h, w], [B, 2]
        (h0, w0), (h1, w1) = f0.shape[-2:], f1.shape[-2:]
        pos0 = sine_positional_encoding(h0, w0, self.conf.dim, f0.device)  # [1, N0, C]
        pos1 = sine_positional_encoding(h1, w1, self.conf.dim, f1.device)
        m0 = None if e0 is None else extent_mask(e0, h0, w0).flatten(1)  # [B, N0]
        m1 = None if e1 is None else extent_mask(e1, h1, w1).flatten(1)
        f0, f1 = self.encoder(f0.flatten(2).transpose(1, 2), f1.flatten(2).transpose(1, 2), pos0, pos1, m0, m1)

        q0 = self.decoder(self.query0.expand(b, -1, -1), f0, pos0, m0)  # [B, 1, C]
        q1 = self.decoder(self.query1.expand(b, -1, -1), f1, pos1, m1)
        center0, heatmap0 = self.center_head(f0, q0, (h0, w0), e0)
        center1, heatmap1 = self.center_head(f1, q1, (h1, w1), e1)
        center0_swapped, _ = self.center_head(f0, q1, (h0, w0), e0)
        center1_swapped, _ = self.center_head(f1, q0, (h1, w1), e1)
        sides0, sides1 = self.box_head(q0), self.box_head(q1)
        return {
            "box0": clip_to_image(sides_to_xyxy(center0, sides0, size0), size0),
            "box1": clip_to_image(sides_to_xyxy(center1, sides1, size1), size1),
            "center0": center0,
            "center1": center1,
            "center0_swapped": center0_swapped,
            "center1_swapped": center1_swapped,
            "sides0": sides0,
            "sides1": sides1,
            "size0": size0,
            "size1": size1,
            "heatmap0": heatmap0,
            "heatmap1": heatmap1,
        }

    def _features(self, image0, extent0, image1, extent1):
        """Backbone -> projection -> MSF for both images, in one batch when their shapes agree."""
        if image0.shape == image1.shape:
            extent = None
            if extent0 is not None or extent1 is not None:
                full = image0.new_tensor(image0.shape[-2:], dtype=torch.long).expand(image0.shape[0], 2)
                extent = torch.cat([full if e is None else e for e in (extent0, extent1)])
            f, e = self._image_features(torch.cat([image0, image1]), extent)
            b = image0.shape[0]
            return (f[:b], None if e is None else e[:b]), (f[b:], None if e is None else e[b:])
        return self._image_features(image0, extent0), self._image_features(image1, extent1)

    def _image_features(self, image, extent):
        if self.backbone.conv1.weight.is_contiguous(memory_format=torch.channels_last):
            # model.to(memory_format=torch.channels_last): feed the convolutions what they expect
            # (on CPU, bf16 convolutions are several times faster this way).
            image = image.contiguous(memory_format=torch.channels_last)
        x, extent = self.backbone(image, extent)
        return self.msf(self.input_proj(x), extent)

    @torch.inference_mode()
    def predict(
        self, image0: np.ndarray, image1: np.ndarray, color: str = "rgb", long_side: int | None = None
    ) -> dict[str, np.ndarray]:
        """Overlap boxes of two numpy images, in each image's original pixels.

        Args:
            image0, image1: ``uint8`` ``(H, W, 3)`` images in ``color`` order (``"rgb"`` or
                ``"bgr"``, e.g. from ``cv2.imread``); grey and 4-channel images are accepted (see
                :mod:`oetr.inference`). Each side must be at least 32 px.
            long_side: resize so that the long side has this many pixels (default: the config's).
        Returns:
            ``{"box0": (4,), "box1": (4,)}`` float64 xyxy boxes inside the original images.
        Raises:
            TypeError / ValueError: an input that is not a usable image (message says why).
        """
        long_side = long_side or self.conf.long_side
        p0 = inference.prepare_image(image0, long_side, self.stride, color)
        p1 = inference.prepare_image(image1, long_side, self.stride, color)
        device = next(self.parameters()).device
        was_training = self.training
        self.eval()
        try:
            out = self(*(p.tensor[None].to(device) for p in (p0, p1)), *(_batch_mask(p, device) for p in (p0, p1)))
        finally:
            self.train(was_training)
        return {
            "box0": p0.to_original(out["box0"][0].cpu().numpy()),
            "box1": p1.to_original(out["box1"][0].cpu().numpy()),
        }

    def save_checkpoint(self, path: str | Path) -> None:
        """Write ``{"oetr_config", "state_dict"}`` (see :mod:`oetr.inference`) to ``path``."""
        inference.write_checkpoint(path, self.conf.to_dict(), self.state_dict())

    @classmethod
    def from_checkpoint(cls, path: str | Path, map_location: str | torch.device = "cpu") -> OETR:
        """Load a checkpoint written by :meth:`save_checkpoint` or by training (Lightning).

        Loads with ``weights_only=True``; returns the model in eval mode.

        Raises:
            oetr.inference.CheckpointError: a missing file, or one that is not an OETR checkpoint.
        """
        config, state = inference.read_checkpoint(path, map_location)
        try:
            model = cls(OETRConfig.from_dict(config))
        except (TypeError, ValueError) as e:
            raise inference.CheckpointError(path, f"bad 'oetr_config': {e}") from e
        missing, unexpected = model.state_dict().keys() - state.keys(), state.keys() - model.state_dict().keys()
        if missing or unexpected:
            raise inference.CheckpointError(
                path,
                f"weights do not fit the config (missing {sorted(missing)[:3]}, unexpected {sorted(unexpected)[:3]})",
            )
        try:
            model.load_state_dict(state)
        except RuntimeError as e:  # shape mismatches
            raise inference.CheckpointError(path, f"weights do not fit the config: {e}") from e
        return model.to(map_location).eval()


def _batch_mask(p: inference.PreparedImage, device) -> torch.Tensor | None:
    return None if p.mask is None else p.mask[None].to(device)


def _check_image(image, mask, batch: int, stride: int, name: str):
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
