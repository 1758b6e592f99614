"""The OETR network's configuration: :class:`OETRConfig` and the named presets ``paper``, ``small``, ``lite``.

A config is all a checkpoint needs besides the weights (:meth:`OETRConfig.to_dict` is stored in it), so
every config is checked against :data:`INT_LIMITS` when it is made: a checkpoint cannot ask for a network
far beyond the presets (``dim: 1e7`` would be tens of GB of weights) before anything is allocated.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from .trunks import TRUNKS

RESNET = "resnet50"
BACKBONES = (RESNET, *TRUNKS)
TOOLKIT, OFFICIAL = "toolkit", "official"  # the architectures: this toolkit's, the official code's
ARCHITECTURES = (TOOLKIT, OFFICIAL)

# Inclusive bounds of every integer field (of each element, for the tuples). They reach well beyond the
# presets (paper: width 64, blocks 3/4/6, dim 256, 8 heads, 4 + 2 layers, 1200 px) in both directions;
# what they refuse is a network no one trains. Bounds alone still admit a huge product (dim 2048 with 32
# layers), so loading also caps the parameter count (oetr.model.checkpoint.MAX_PARAMETERS).
INT_LIMITS: dict[str, tuple[int, int]] = {
    "backbone_width": (8, 256),  # ResNet stem channels
    "backbone_blocks": (1, 32),  # bottlenecks per stage (ResNet-50: 3, 4, 6; ResNet-101's layer3: 23)
    "dim": (8, 2048),
    "msf_kernels": (2, 32),  # cells of the projected features, even
    "msf_channels": (1, 2048),
    "heads": (1, 64),
    "encoder_layers": (1, 32),
    "decoder_layers": (1, 32),
    "mlp_ratio": (1, 8),
    "head_groups": (1, 64),
    "long_side": (32, 8192),  # px: the coarsest stride, and about 4x the paper's 1200 px per side
}
TUPLE_FIELDS = ("backbone_blocks", "msf_kernels", "msf_channels")
MAX_MSF_BRANCHES = 8
BOOL_FIELDS = ("evidence", "downsample", "frozen_bn")


@dataclass(frozen=True)
class OETRConfig:
    """Widths and depths of the network, and its inference resolution.

    Attributes:
        architecture: ``"toolkit"`` (this toolkit's networks) or ``"official"`` (the official code's, to load its
            weights: :mod:`oetr.model.official`; a ResNet-50 backbone without evidence or downsampling).
        backbone: ``"resnet50"`` (a ResNet trunk to layer3 of the two sizes below), ``"xfeat"`` or
            ``"efficientnet-lite0"`` (frozen pretrained stride-8 trunks, :mod:`oetr.model.trunks`).
        evidence: add the correspondence evidence maps (:mod:`oetr.model.evidence`) to the
            stride-8 features (a stride-8 backbone only).
        downsample: project the backbone features with a stride-2 3x3 convolution (padding 1, and a
            ReLU) instead of a 1x1 one: the transformer then works at 4x the backbone's stride, not 2x.
        backbone_width: ResNet stem width (64 = ResNet-50; layer3 has ``16 * width`` channels).
        backbone_blocks: bottleneck blocks in layer1..3 (ResNet-50: 3, 4, 6).
        frozen_bn: BatchNorm always in eval mode (for ImageNet weights; see ``ResNetTrunk``).
        dim: transformer width (the projection of the backbone features and everything after it).
        msf_kernels, msf_channels: MSF kernel sizes (even) and their output channels.
        heads: attention heads.
        encoder_layers: (self, cross) attention pairs.
        decoder_layers: query decoder layers.
        mlp_ratio: hidden width of the transformer MLPs, in multiples of ``dim``.
        head_groups: GroupNorm groups of the centre head.
        long_side: long side in pixels that ``predict`` resizes images to.
    """

    architecture: str = TOOLKIT
    backbone: str = RESNET
    evidence: bool = False
    downsample: bool = False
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

        Integral floats (``256.0``, as JSON or YAML may hold them) are read as integers.

        Raises:
            ValueError: unknown fields, or a field of the wrong type or out of its bounds.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown OETR config fields {unknown}; known: {sorted(names)}")
        return cls(**{k: _integral(v) for k, v in d.items()})

    def __post_init__(self):
        """Types, :data:`INT_LIMITS` and the fields' relations; raises ValueError naming the field."""
        if not isinstance(self.architecture, str) or self.architecture not in ARCHITECTURES:
            raise ValueError(f"unknown architecture {self.architecture!r}; choose one of {', '.join(ARCHITECTURES)}")
        if self.architecture == OFFICIAL and (self.backbone != RESNET or self.evidence or self.downsample):
            raise ValueError("the official architecture has a resnet50 backbone, no evidence and no downsample")
        if not isinstance(self.backbone, str) or self.backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {self.backbone!r}; choose one of {', '.join(BACKBONES)}")
        for name in BOOL_FIELDS:
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        for name, (low, high) in INT_LIMITS.items():
            value, many = getattr(self, name), name in TUPLE_FIELDS
            values = value if many and isinstance(value, tuple) else (value,)
            if many != isinstance(value, tuple) or not all(_is_int(v) and low <= v <= high for v in values):
                what = "a list of integers" if many else "an integer"
                raise ValueError(f"{name} must be {what} in {low}..{high}, got {value!r}")
        if len(self.backbone_blocks) != 3:
            raise ValueError(f"backbone_blocks must be 3 numbers (layer1..3), got {list(self.backbone_blocks)}")
        branches = len(self.msf_kernels)
        if not 1 <= branches <= MAX_MSF_BRANCHES or len(self.msf_channels) != branches:
            raise ValueError(
                f"msf_kernels and msf_channels must be 1..{MAX_MSF_BRANCHES} numbers each, as many of one as of "
                f"the other, got {list(self.msf_kernels)} and {list(self.msf_channels)}"
            )
        if any(k % 2 for k in self.msf_kernels):
            raise ValueError(f"msf_kernels must be even, got {list(self.msf_kernels)}")
        for what, n in (("heads", self.heads), ("head_groups", self.head_groups), ("4 (positional encoding)", 4)):
            if self.dim % n:
                raise ValueError(f"dim must be divisible by {what}, got dim {self.dim} and {n}")
        if self.evidence and self.backbone == RESNET:
            raise ValueError("correspondence evidence needs a stride-8 backbone (xfeat or efficientnet-lite0)")


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)  # True is an int to Python, not to a config


def _integral(value):
    """A stored value as a field holds it: lists as tuples, integral floats as ints (others unchanged, so
    ``__post_init__`` names them)."""
    if isinstance(value, list):
        return tuple(_integral(v) for v in value)
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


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
    # The shipped CPU model: frozen XFeat descriptors (stride 8) with verified SIFT correspondences
    # (evidence maps), a stride-2 projection and MSF to stride 32, a 128-wide transformer of 3
    # (self, cross) pairs, 4 heads, 2 decoder layers. Only the backbone is frozen.
    "lite": OETRConfig(
        backbone="xfeat",
        evidence=True,
        downsample=True,
        dim=128,
        msf_kernels=(2, 4, 8),
        msf_channels=(64, 32, 32),
        heads=4,
        encoder_layers=3,
        decoder_layers=2,
        head_groups=16,
        long_side=384,
    ),
    # The official code's network (oetr.model.official), to load its trained weights: the paper's sizes, its
    # decoder and heads, BatchNorm trained as there; predict resizes to its 640 x 640 square.
    "official": OETRConfig(architecture=OFFICIAL, frozen_bn=False, long_side=640),
}


def named_config(conf: OETRConfig | str | dict) -> OETRConfig:
    """The config ``conf`` names: a preset's name, a dict (:meth:`OETRConfig.from_dict`) or a config.

    Raises:
        ValueError: an unknown preset, or a dict :meth:`OETRConfig.from_dict` refuses.
    """
    if isinstance(conf, str):
        if conf not in PRESETS:
            raise ValueError(f"unknown OETR preset {conf!r}; presets: {sorted(PRESETS)}")
        return PRESETS[conf]
    return OETRConfig.from_dict(conf) if isinstance(conf, dict) else conf
