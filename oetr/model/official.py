"""The official OETR network (Chen et al., AAAI 2022; TencentYoutuResearch/ImageMatching-OETR) in the toolkit:
the modules that carry its trained weights, its forward, its preprocessing, and its state dict read as it is.

``OETR("official")`` (or :meth:`OETR.from_checkpoint` on the official ``oetr.pth``) builds
:class:`OfficialOETR`, an :class:`~oetr.model.OETR` with the official architecture (its published default:
ResNet-50 to layer3, 256 wide, 8 heads, 4 (self, cross) encoder pairs, 2 decoder layers). What differs from the
toolkit's ``paper`` network, and is the official one's here:

* input normalisation ``(x / 255 - 0.45) / 0.225`` on every channel (the official ``ResnetEncoder``);
* no LayerNorm after the encoder;
* the decoder (:class:`OfficialDecoder`): a zero target with the learned query as its *position*, linear
  self-attention, linear cross-attention (keys ``memory + pos``, values ``memory``), a ReLU MLP, each pre-normed,
  projections with biases, no final norm;
* the centre head's query-memory similarity is not scaled, its logits have a bias, and its cells are
  ``H // h`` pixels apart (an integer from the height, for both axes, as the official code has it);
* the box head's first linear layer has no bias;
* the position encoding (:func:`official_positional_encoding`): frequencies ``exp(-2k)``, 1-based cell indices,
  channels interleaved ``sin x, cos x, sin y, cos y``.

Shared with the toolkit's networks, with their fast paths: the ResNet trunk (BatchNorms folded in inference),
the MSF (:class:`~oetr.model.msf.MultiScaleFeatures`: the official ``patchmerging`` and ``input_proj2``), the
encoder layers (:class:`~oetr.model.attention.AttentionLayer` computes the official ``EncoderLayer``), linear
attention, channels-last weights on a CPU.

**Preprocessing** (:meth:`OfficialOETR.predict`): as the official evaluation (``evaluation.py`` with
``--resize 640``) prepares an image: decoded as RGB, converted to float32, resized to exactly 640 x 640 with
OpenCV's bilinear interpolation (the aspect ratio is not kept), divided by 255; boxes come back by the pure scale
``(W / 640, H / 640)``. ``resize="long-side"`` uses the toolkit's own resize instead (aspect kept, long side
``long_side``). The official code is not consistent about colour: its evaluation passes RGB except beside DISK and
LoFTR, which get BGR, and the weights were trained on BGR; ``network_color="bgr"`` feeds BGR.

**The official state dict** is read as it is (:mod:`oetr.model.official_weights`).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch
from torch import nn

from .attention import CorrelationEncoder, linear_attention, split_heads, wide
from .backbone import ResNetTrunk
from .config import OFFICIAL, OETRConfig, named_config
from .heads import MaskedGroupNorm, cell_centers, clip_to_image, sides_to_xyxy
from .inference import PreparedImage, check_network_size, resized_rgb, to_rgb, torch_threads
from .inputs import check_image
from .msf import MultiScaleFeatures
from .oetr import NETWORKS, OETR
from .padding import extent_mask, zero_outside

OFFICIAL_MEAN, OFFICIAL_STD = (0.45,) * 3, (0.225,) * 3  # one value for every channel, as the official code
SQUARE, LONG_SIDE = "official", "long-side"  # predict's resize


def official_positional_encoding(height: int, width: int, dim: int, device=None) -> torch.Tensor:
    """``[1, height * width, dim]`` as the official ``PositionEncodingSine`` gives it (row-major cells).

    The official buffer covers 100 x 100 cells and is sliced; each value depends on its cell alone, so it is made
    here for the cells asked (no 3200 px limit). Its frequency step is ``-log(10000) / dim // 2``, which Python
    reads as ``(-log(10000) / dim) // 2 = -1``: frequencies ``exp(-2k)``, ``k < dim / 4``.
    """
    step = -math.log(10000.0) / dim // 2
    freqs = torch.exp(torch.arange(0, dim // 2, 2, device=device).float() * step)  # [dim / 4]
    y, x = torch.meshgrid(
        torch.arange(1, height + 1, device=device, dtype=torch.float32),
        torch.arange(1, width + 1, device=device, dtype=torch.float32),
        indexing="ij",
    )
    x, y = x.reshape(-1, 1) * freqs, y.reshape(-1, 1) * freqs  # [N, dim / 4]
    return torch.stack([x.sin(), x.cos(), y.sin(), y.cos()], dim=-1).flatten(1)[None]  # interleaved channels


class Projections(nn.Module):
    """The official decoder's multi-head linear attention: ``q_proj``, ``k_proj``, ``v_proj`` (with biases) and a
    bias-free ``merge``."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q_proj, self.k_proj, self.v_proj = (nn.Linear(dim, dim) for _ in range(3))
        self.merge = nn.Linear(dim, dim, bias=False)

    def forward(self, q, k, v, kv_mask=None) -> torch.Tensor:
        """``q``: ``[B, L, C]``, ``k, v``: ``[B, S, C]``, ``kv_mask``: ``[B, S]`` -> ``[B, L, C]``."""
        q, k, v = (
            split_heads(proj(x), self.heads) for proj, x in ((self.q_proj, q), (self.k_proj, k), (self.v_proj, v))
        )
        return self.merge(linear_attention(q, k, v, None, kv_mask).flatten(-2))


class OfficialDecoderLayer(nn.Module):
    """The official ``TransformerDecoderLayer`` (pre-norm, without its four unused projections)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int):
        super().__init__()
        self.self_attn, self.multihead_attn = Projections(dim, heads), Projections(dim, heads)
        self.mlp = nn.Sequential(
            nn.Linear(dim, mlp_ratio * dim, bias=False), nn.ReLU(), nn.Linear(mlp_ratio * dim, dim, bias=False)
        )
        self.norm1, self.norm2, self.norm3 = (nn.LayerNorm(dim) for _ in range(3))

    def forward(self, target, memory, query_pos, memory_pos, mask=None):
        """``target``, ``query_pos``: ``[B, 1, C]``; ``memory``: ``[B, N, C]``; ``memory_pos``: ``[1, N, C]``."""
        t = self.norm1(target)
        target = target + self.self_attn(t + query_pos, t + query_pos, t)
        target = target + self.multihead_attn(self.norm2(target) + query_pos, memory + memory_pos, memory, mask)
        return target + self.mlp(self.norm3(target))


class OfficialDecoder(nn.Module):
    """The official ``TransformerDecoder``: the learned query is the position of a zero target; no final norm."""

    def __init__(self, dim: int, heads: int, num_layers: int, mlp_ratio: int):
        super().__init__()
        self.layers = nn.ModuleList(OfficialDecoderLayer(dim, heads, mlp_ratio) for _ in range(num_layers))

    def forward(self, query, memory, pos, mask=None):
        """``query``: ``[B, 1, C]``, ``memory``: ``[B, N, C]``, ``pos``: ``[1, N, C]``, ``mask``: ``[B, N]``."""
        target = torch.zeros_like(query)
        for layer in self.layers:
            target = layer(target, memory, query, pos, mask)
        return target


class OfficialCenterHead(nn.Module):
    """The official WS-centerness: ``memory * (memory . query)``, conv3x3-GN-ReLU-conv1x1 (with bias), a softmax
    over the cells, the expected cell centre (in input pixels)."""

    def __init__(self, dim: int, groups: int):
        super().__init__()
        self.conv = nn.Conv2d(dim, dim, 3, padding=1)
        self.norm = MaskedGroupNorm(groups, dim)
        self.logits = nn.Conv2d(dim, 1, 1)

    def forward(self, memory, query, shape: tuple[int, int], stride: int, extent=None):
        """``memory``: ``[B, N, C]``, ``query``: ``[B, 1, C]``, ``shape``: ``(h, w)``; ``stride``: input pixels per
        cell. Returns the ``[B, 2]`` centre ``(x, y)`` and the ``[B, h, w]`` centre probabilities."""
        h, w = shape
        with torch.autocast(memory.device.type, enabled=False):
            memory, query = wide(memory), wide(query)
            x = (memory * (memory @ query.transpose(1, 2))).transpose(1, 2).unflatten(-1, (h, w))  # [B, C, h, w]
            x = torch.relu(self.norm(self.conv(zero_outside(x, extent)), extent))
            logits = self.logits(x).flatten(1)  # [B, N]
            if extent is not None:
                logits = logits.masked_fill(~extent_mask(extent, h, w).flatten(1), float("-inf"))
            prob = logits.softmax(dim=-1)
            return prob @ cell_centers(h, w, stride, prob.device, prob.dtype), prob.unflatten(1, (h, w))


class OfficialOETR(OETR):
    """The official network (see the module docstring); made by ``OETR("official")`` or
    ``OETR(OETRConfig(architecture="official"))``."""

    input_mean, input_std = OFFICIAL_MEAN, OFFICIAL_STD

    def __init__(self, conf: OETRConfig | str | dict = OFFICIAL):
        nn.Module.__init__(self)
        self.conf = _official_config(conf)
        c = self.conf
        self.backbone = ResNetTrunk(c.backbone_width, c.backbone_blocks, c.frozen_bn)
        self.stride = 32
        self.evidence = None
        self.input_proj = nn.Conv2d(self.backbone.out_channels, c.dim, 1)
        self.msf = MultiScaleFeatures(c.dim, c.dim, c.msf_kernels, c.msf_channels)
        self.encoder = CorrelationEncoder(c.dim, c.heads, c.encoder_layers, c.mlp_ratio, final_norm=False)
        self.query0 = nn.Parameter(torch.randn(1, 1, c.dim))
        self.query1 = nn.Parameter(torch.randn(1, 1, c.dim))
        self.decoder = OfficialDecoder(c.dim, c.heads, c.decoder_layers, c.mlp_ratio)
        for p in self.decoder.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)
        self.center_head = OfficialCenterHead(c.dim, c.head_groups)
        self.box_head = nn.Sequential(nn.Linear(c.dim, c.dim, bias=False), nn.ReLU(), nn.Linear(c.dim, 4))

    def _estimate(self, image0, image1, mask0, mask1, evidence, swapped: bool) -> dict[str, torch.Tensor]:
        """:meth:`OETR.forward` for the official network (its outputs, its keys)."""
        b = image0.shape[0]
        size0, extent0 = check_image(image0, mask0, b, self.stride, "0")
        size1, extent1 = check_image(image1, mask1, b, self.stride, "1")
        (f0, e0), (f1, e1) = self._features(image0, extent0, image1, extent1)
        (h0, w0), (h1, w1) = f0.shape[-2:], f1.shape[-2:]
        strides = image0.shape[-2] // h0, image1.shape[-2] // h1  # the official stride: from the heights
        pos0 = official_positional_encoding(h0, w0, self.conf.dim, f0.device)
        pos1 = official_positional_encoding(h1, w1, self.conf.dim, f1.device)
        m0 = None if e0 is None else extent_mask(e0, h0, w0).flatten(1)
        m1 = None if e1 is None else extent_mask(e1, h1, w1).flatten(1)
        f0, f1 = self.encoder(f0.flatten(2).transpose(1, 2), f1.flatten(2).transpose(1, 2), pos0, pos1, m0, m1)
        q0 = self.decoder(self.query0.expand(b, -1, -1), f0, pos0, m0)
        q1 = self.decoder(self.query1.expand(b, -1, -1), f1, pos1, m1)
        center0, heatmap0 = self.center_head(f0, q0, (h0, w0), strides[0], e0)
        center1, heatmap1 = self.center_head(f1, q1, (h1, w1), strides[1], e1)
        sides0, sides1 = (self.box_head(wide(q)).squeeze(1).sigmoid() for q in (q0, q1))
        out = {
            "box0": clip_to_image(sides_to_xyxy(center0, sides0, size0), size0),
            "box1": clip_to_image(sides_to_xyxy(center1, sides1, size1), size1),
            **{"center0": center0, "center1": center1, "sides0": sides0, "sides1": sides1},
            **{"size0": size0, "size1": size1, "heatmap0": heatmap0, "heatmap1": heatmap1},
        }
        if swapped:
            out["center0_swapped"], _ = self.center_head(f0, q1, (h0, w0), strides[0], e0)
            out["center1_swapped"], _ = self.center_head(f1, q0, (h1, w1), strides[1], e1)
        return out

    @torch.inference_mode()
    def predict(
        self,
        image0: np.ndarray,
        image1: np.ndarray,
        color: str = "rgb",
        long_side: int | None = None,
        threads: int | None = None,
        resize: str = SQUARE,
        network_color: str = "rgb",
    ) -> dict[str, np.ndarray]:
        """Overlap boxes of two numpy images, in each image's original pixels, with the official preprocessing.

        Args:
            image0, image1, color, threads: as :meth:`OETR.predict`.
            long_side: the side of the square (``resize="official"``, default 640) or the long side
                (``"long-side"``, default 640), in pixels.
            resize: ``"official"`` (the official evaluation's square resize) or ``"long-side"`` (the toolkit's).
            network_color: the channel order the network is given, ``"rgb"`` (the official evaluation's) or
                ``"bgr"`` (its training data's).
        Returns:
            ``{"box0": (4,), "box1": (4,)}`` float64 xyxy boxes inside the original images.
        """
        if resize not in (SQUARE, LONG_SIDE) or network_color not in ("rgb", "bgr"):
            raise ValueError(f"resize must be official or long-side and network_color rgb or bgr, got {resize!r}")
        size = long_side or self.conf.long_side
        device = next(self.parameters()).device
        with self._predicting():
            prepared = [official_input(x, size, color, resize, network_color) for x in (image0, image1)]
            with torch_threads(threads):
                x0, x1 = (p.tensor[None].to(device) for p in prepared)
                out = self._estimate(x0, x1, None, None, None, swapped=False)
        return {f"box{i}": p.to_original(out[f"box{i}"][0].cpu().numpy()) for i, p in enumerate(prepared)}


NETWORKS[OFFICIAL] = OfficialOETR


def official_input(image: np.ndarray, size: int, color: str, resize: str, network_color: str) -> PreparedImage:
    """One image as the official network takes it: resized (``resize``: the ``size`` x ``size`` square of the
    official evaluation, float32 bilinear; or the toolkit's long side ``size``), in ``network_color`` order,
    ``(x / 255 - 0.45) / 0.225``, ``[3, H', W']``."""
    rgb = to_rgb(image, color)
    h, w = rgb.shape[:2]
    if resize == SQUARE:
        resized = cv2.resize(rgb.astype(np.float32), (size, size), interpolation=cv2.INTER_LINEAR)
        scale = (size / w, size / h)
    else:
        check_network_size((w, h), size, 32)
        pixels, scale = resized_rgb(rgb, size, "rgb")
        resized = pixels.astype(np.float32)
    if network_color == "bgr":
        resized = resized[..., ::-1]
    x = torch.from_numpy(np.ascontiguousarray(resized)).permute(2, 0, 1) / 255.0
    mean, std = (torch.tensor(v)[:, None, None] for v in (OFFICIAL_MEAN, OFFICIAL_STD))
    return PreparedImage((x - mean) / std, None, scale, (w, h))


def _official_config(conf: OETRConfig | str | dict) -> OETRConfig:
    conf = named_config(conf)
    if conf.architecture != OFFICIAL:
        raise ValueError("the official network is made from the 'official' preset or a config of its architecture")
    return conf
