"""ResNet-50 trunk up to layer3 (stride 16) with torchvision's state-dict keys, honouring padding.

The modules are torchvision's ResNet-50 (v1.5: the stride sits on the 3x3 convolution) when
torchvision imports, and an equivalent of our own otherwise, with the same attribute names
(``conv1``, ``bn1``, ``layer1.0.conv1``, ``layer1.0.downsample.0``, ...). ImageNet weights therefore
load from torchvision's own ``resnet50-*.pth`` file. Nothing is ever downloaded.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import torch
from torch import nn

from .folding import FoldsBatchNorms
from .padding import strided_extent, zero_outside

RESNET50_BLOCKS = (3, 4, 6)
RESNET50_WIDTH = 64


class Bottleneck(nn.Module):
    """torchvision's ``Bottleneck`` (1x1 -> 3x3 with the stride -> 1x1, expansion 4)."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * self.expansion, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or inplanes != planes * self.expansion:
            self.downsample = nn.Sequential(
                nn.Conv2d(inplanes, planes * self.expansion, 1, stride=stride, bias=False),
                nn.BatchNorm2d(planes * self.expansion),
            )

    def forward(self, x: torch.Tensor, extent: torch.Tensor | None = None):
        return bottleneck_forward(self, x, extent)


def bottleneck_forward(block: nn.Module, x: torch.Tensor, extent: torch.Tensor | None):
    """Masked forward of a (ours or torchvision's) bottleneck block: ``(x, extent) -> (y, extent')``.

    Only the 3x3 convolution mixes neighbouring cells, so only its input needs the padding zeroed. The
    shortcut comes last and is added in place, as in torchvision: one full-size map fewer alive at the peak.
    """
    out = block.relu(block.bn1(block.conv1(x)))
    out = block.conv2(zero_outside(out, extent))
    out = block.relu(block.bn2(out))
    out = block.bn3(block.conv3(out))
    out += x if block.downsample is None else block.downsample(x)
    return block.relu(out), strided_extent(extent, block.conv2)


def _torchvision_resnet50() -> nn.Module | None:
    try:
        from torchvision.models import resnet50
    except Exception:  # absent, or built for another torch (fails at import with assorted errors)
        return None
    return resnet50(weights=None)


BANDED_PIXELS = 1 << 20  # input pixels from which inference runs the stride-4 stages in bands (ResNetTrunk.banded)
BANDS = 2
BAND_HALO = 32  # px of the neighbouring bands each band reads: 4 stride-8 rows


class ResNetTrunk(FoldsBatchNorms):
    """ResNet stem + layer1..3: ``[B, 3, H, W]`` normalised RGB -> ``[B, 16 * width, ~H/16, ~W/16]``.

    Args:
        width: channels of the stem (64 for ResNet-50; layer3 then gives 1024 channels). Smaller
            widths make a cheaper network with the same structure (no ImageNet weights then).
        blocks: bottleneck blocks in layer1..3 (ResNet-50: ``(3, 4, 6)``).
        frozen_bn: keep every BatchNorm in eval mode (running statistics) even in training; the
            affine parameters still learn. Right for ImageNet weights and small per-device batches,
            and it keeps training exact under padding.
    """

    def __init__(self, width: int = RESNET50_WIDTH, blocks=RESNET50_BLOCKS, frozen_bn: bool = False):
        super().__init__()
        self.frozen_bn = frozen_bn
        self.out_channels = width * 4 * Bottleneck.expansion
        self.is_resnet50 = (width, tuple(blocks)) == (RESNET50_WIDTH, RESNET50_BLOCKS)
        tv = _torchvision_resnet50() if self.is_resnet50 else None
        if tv is not None:
            self.conv1, self.bn1, self.relu, self.maxpool = tv.conv1, tv.bn1, tv.relu, tv.maxpool
            self.layer1, self.layer2, self.layer3 = tv.layer1, tv.layer2, tv.layer3
            return
        self.conv1 = nn.Conv2d(3, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        inplanes = width
        for i, (n, stride) in enumerate(zip(blocks, (1, 2, 2), strict=True)):
            planes = width * 2**i
            layer = [Bottleneck(inplanes, planes, stride)]
            layer += [Bottleneck(planes * Bottleneck.expansion, planes) for _ in range(n - 1)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*layer))
            inplanes = planes * Bottleneck.expansion
        self._init_weights()

    def _init_weights(self):
        # torchvision's initialisation, so both code paths start from the same distribution.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen_bn:
            for m in self.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.eval()
        return self

    def forward(self, x: torch.Tensor, extent: torch.Tensor | None = None):
        """
        Args:
            x: ``[B, 3, H, W]`` ImageNet-normalised RGB.
            extent: ``[B, 2]`` valid ``(h, w)`` in pixels, or ``None`` when nothing is padded.
        Returns:
            ``[B, C, H', W']`` layer3 features (stride 16) and their extent (``None`` if unpadded).

        Under ``torch.inference_mode`` with every BatchNorm in eval mode, it runs :meth:`folded` instead: the
        same function with fewer passes over the feature maps (``bench/model.py``: ``paper`` at 1216x912
        about 25 % faster, with a third less peak memory), equal to float rounding.
        """
        return self.runner().run(x, extent)

    def run(self, x: torch.Tensor, extent: torch.Tensor | None = None):
        """:meth:`forward` with these modules as they are. Without gradients, a large unpadded input runs its
        full-resolution part in bands (:meth:`banded`)."""
        blocks = [*self.layer1, *self.layer2, *self.layer3]
        early = len(self.layer1) + 1  # the stem, layer1 and layer2's first block: everything above stride 8
        if extent is None and not torch.is_grad_enabled() and x.shape[-2] * x.shape[-1] >= BANDED_PIXELS:
            x = self.banded(x, blocks[:early])
        else:
            x, extent = self._through(x, extent, blocks[:early])
        return self._through(x, extent, blocks[early:], stem=False)

    def _through(self, x, extent, blocks, stem: bool = True):
        """The stem (with ``stem``), then ``blocks``: ``(x, extent)``."""
        if stem:
            x = self.conv1(zero_outside(x, extent))
            extent = strided_extent(extent, self.conv1)
            # After the ReLU every value is >= 0, so zeros in the padding leave each max unchanged.
            x = self.maxpool(zero_outside(self.relu(self.bn1(x)), extent))
            extent = strided_extent(extent, self.maxpool)
        for block in blocks:
            x, extent = bottleneck_forward(block, x, extent)
        return x, extent

    def banded(self, x: torch.Tensor, blocks) -> torch.Tensor:
        """The stem and ``blocks`` (to stride 8) on ``[B, 3, H, W]`` in :data:`BANDS` horizontal bands, each read
        with :data:`BAND_HALO` rows of its neighbours: the same stride-8 map, with at most one band's stride-4
        maps alive at a time (those hold the peak: at 1216x912, 71 MB each).

        Exact: every layer here is local, and the rows a band's borders spoil (zero padding where the image goes
        on) lie within its halo, which is cut off: the stem reaches 1 stride-4 row, layer1's 3x3 convolutions 3,
        layer2's first one 1 more, 5 stride-4 rows in all, under the 4 stride-8 rows (32 px) of the halo; bands
        start on multiples of 8 px, so their grids are the whole image's.
        """
        height = x.shape[-2]
        rows = -(-height // 8)  # the stride-8 map's height: each stride-2 layer gives ceil(n / 2)
        edges = [round(rows * k / BANDS) for k in range(BANDS + 1)]
        bands = []
        for top, bottom in itertools.pairwise(edges):
            start, stop = max(0, 8 * top - BAND_HALO), min(height, 8 * bottom + BAND_HALO)
            band, _ = self._through(x[..., start:stop, :], None, blocks)
            bands.append(band[..., top - start // 8 : bottom - start // 8, :])
        return torch.cat(bands, dim=-2)

    def conv_batchnorm_pairs(self) -> list[tuple[nn.Module, str, str]]:
        pairs = [(self, "conv1", "bn1")]
        for block in (*self.layer1, *self.layer2, *self.layer3):
            pairs += [(block, f"conv{i}", f"bn{i}") for i in (1, 2, 3)]
            if block.downsample is not None:
                pairs.append((block.downsample, "0", "1"))
        return pairs


def cached_resnet50_weights() -> Path | None:
    """torchvision's ResNet-50 weights in torch hub's cache (``$TORCH_HOME/hub/checkpoints``), if any."""
    found = sorted((Path(torch.hub.get_dir()) / "checkpoints").glob("resnet50-*.pth"))
    return found[0] if found else None


def load_imagenet_weights(trunk: ResNetTrunk, path: str | Path | None = None) -> Path:
    """Load torchvision ResNet-50 weights into ``trunk`` (``layer4.*`` and ``fc.*`` are ignored).

    Args:
        path: a torchvision ``resnet50-*.pth`` state dict; ``None`` looks in torch hub's cache.
    Returns:
        the file that was loaded.
    Raises:
        FileNotFoundError: no such file, or none given and none cached (nothing is downloaded).
        ValueError: the file is not a ResNet-50 state dict matching the trunk key for key.
    """
    if not trunk.is_resnet50:
        raise ValueError(
            f"ImageNet ResNet-50 weights need a backbone of width {RESNET50_WIDTH} with blocks {RESNET50_BLOCKS} "
            "(the 'paper' preset), not this smaller one"
        )
    if path is None:
        path = cached_resnet50_weights()
        if path is None:
            hub = Path(torch.hub.get_dir()) / "checkpoints"
            raise FileNotFoundError(
                f"no ResNet-50 ImageNet weights: pass a file (--backbone-weights PATH) or put torchvision's "
                f"resnet50-*.pth in {hub}; nothing is downloaded"
            )
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"backbone weights not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch.load raises many kinds (pickle, zip, EOF) for a file that is not a state dict
        raise ValueError(
            f"{path}: not a PyTorch state dict (torch.load with weights_only=True: {type(e).__name__})"
        ) from e
    if not isinstance(state, dict):
        raise ValueError(f"{path}: not a state dict (a {type(state).__name__})")
    state = {k: v for k, v in state.items() if not k.startswith(("layer4.", "fc."))}
    own = trunk.state_dict()
    # torchvision's older weight files predate BatchNorm's ``num_batches_tracked``; BatchNorm fills it in.
    missing = sorted(k for k in own.keys() - state.keys() if not k.endswith("num_batches_tracked"))
    unexpected = sorted(state.keys() - own.keys())
    if missing or unexpected:
        raise ValueError(
            f"{path}: not a torchvision ResNet-50 state dict (missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    wrong = [k for k in state if tuple(own[k].shape) != tuple(state[k].shape)]
    if wrong:
        raise ValueError(f"{path}: tensor shapes are not ResNet-50's at {wrong[:3]}")
    trunk.load_state_dict(state, strict=True)
    return path
