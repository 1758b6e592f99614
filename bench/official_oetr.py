"""The official OETR network (Chen et al., github TencentYoutuResearch/ImageMatching-OETR) as its code builds
and runs it, re-implemented for ``bench/model.py``'s ``official`` case: what our presets are timed against.

Built as the official inference builds it (``build_detectors`` with the default config: ResNet-50 to layer3,
``d_model`` 256, 8 heads, 4 (self, cross) encoder pairs, 2 decoder layers, position buffer for 100 x 100 cells)
and run as its ``forward_dummy`` runs it: NHWC float images in ``[0, 1]``, permuted, made contiguous and
normalised (``(x - 0.45) / 0.225``) inside the call; no masks. Random weights (the timing does not depend on
them). What it keeps that ours does not, all of it in the official modules:

* the whole ResNet-50 (its encoder holds torchvision's model; ``layer4``, ``avgpool`` and ``fc`` are never run:
  17.0 M parameters, 65 MiB resident) and a 10 MiB ``[1, 256, 100, 100]`` position-encoding buffer;
* encoder layers that apply their source LayerNorm twice (for keys and values) and add the positional
  encoding to queries, keys and values, values scaled by ``1 / S`` and back (its guard against fp16
  overflow), no final norm;
* decoder layers on a zero target with the query embedding as its position: linear self-attention, then
  linear cross-attention, then a ReLU MLP (no biases), each pre-normed; every layer also carries four unused
  ``q/k/v/merge`` projections; no final norm. 44.45 M parameters in all, against 26.39 M in ``paper``.

Where it still differs from the official code: the ResNet-50 is ours (:class:`oetr.model.backbone.Bottleneck`,
the same modules and arithmetic as torchvision's, which this environment lacks), weights are random rather
than ImageNet's, and the position frequencies follow the official expression
(``-math.log(10000.0) / d_model // 2``, which Python reads as ``floor(-log(1e4) / 256 / 2) = -1``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812 (the usual name)
from torch import nn

from oetr.model.backbone import RESNET50_BLOCKS, Bottleneck, bottleneck_forward

D_MODEL = 256
HEADS = 8
ENCODER_PAIRS = 4
DECODER_LAYERS = 2
MAX_CELLS = (100, 100)  # the official NECK.MAX_SHAPE: the position buffer covers 3200 x 3200 px at stride 32
MSF_KERNELS = (4, 8, 16)


class ResNet50(nn.Module):
    """All of ResNet-50 (stem, layer1..4, avgpool, fc), as torchvision builds it; the forward runs to layer3."""

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        inplanes = 64
        for i, (n, stride) in enumerate(zip((*RESNET50_BLOCKS, 3), (1, 2, 2, 2), strict=True)):
            planes = 64 * 2**i
            blocks = [Bottleneck(inplanes, planes, stride)]
            blocks += [Bottleneck(planes * Bottleneck.expansion, planes) for _ in range(n - 1)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            inplanes = planes * Bottleneck.expansion
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(inplanes, 1000)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """``[B, H, W, 3]`` RGB in ``[0, 1]`` -> ``[B, 1024, H/16, W/16]`` layer3 features."""
        x = (image.permute(0, 3, 1, 2).contiguous() - 0.45) / 0.225
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        for layer in (self.layer1, self.layer2, self.layer3):
            for block in layer:
                x, _ = bottleneck_forward(block, x, None)
        return x


def linear_attention(q, k, v, q_mask=None, kv_mask=None, eps: float = 1e-6) -> torch.Tensor:
    """The official linear attention: ``q``: ``[B, L, H, D]``, ``k, v``: ``[B, S, H, D]`` -> ``[B, L, H, D]``."""
    q, k = F.elu(q) + 1, F.elu(k) + 1
    if q_mask is not None:
        q = q * q_mask[:, :, None, None]
    if kv_mask is not None:
        k, v = k * kv_mask[:, :, None, None], v * kv_mask[:, :, None, None]
    length = v.shape[1]
    kv = torch.einsum("bshd,bshv->bhdv", k, v / length)
    normaliser = 1 / (torch.einsum("blhd,bhd->blh", q, k.sum(dim=1)) + eps)
    return (torch.einsum("blhd,bhdv,blh->blhv", q, kv, normaliser) * length).contiguous()


def projections(bias: bool) -> nn.ModuleDict:
    """``q_proj``, ``k_proj``, ``v_proj`` and a bias-free ``merge``, ``D_MODEL -> D_MODEL`` each."""
    linears = {name: nn.Linear(D_MODEL, D_MODEL, bias=bias) for name in ("q_proj", "k_proj", "v_proj")}
    return nn.ModuleDict({**linears, "merge": nn.Linear(D_MODEL, D_MODEL, bias=False)})


def attend(proj: nn.ModuleDict, q, k, v, q_mask=None, kv_mask=None) -> torch.Tensor:
    """Multi-head linear attention through ``proj``'s projections: ``[B, L, C]`` queries -> ``[B, L, C]``."""
    heads = [proj[name](x).unflatten(-1, (HEADS, -1)) for name, x in (("q_proj", q), ("k_proj", k), ("v_proj", v))]
    return proj["merge"](linear_attention(*heads, q_mask, kv_mask).flatten(-2))


def mlp(activation: nn.Module) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(D_MODEL, 2 * D_MODEL, bias=False), activation, nn.Linear(2 * D_MODEL, D_MODEL, bias=False)
    )


class EncoderLayer(nn.Module):
    """The official encoder layer (self- or cross-attention by what ``source`` is)."""

    def __init__(self):
        super().__init__()
        self.attention = projections(bias=False)
        self.mlp = mlp(nn.GELU())
        self.pre_norm_q, self.pre_norm_kv, self.norm2 = (nn.LayerNorm(D_MODEL) for _ in range(3))

    def forward(self, x, source, x_pos, source_pos):
        """``x``: ``[B, L, C]``, ``source``: ``[B, S, C]``, positions ``[1, L|S, C]`` -> ``[B, L, C]``."""
        key = self.pre_norm_kv(source) + source_pos
        value = self.pre_norm_kv(source) + source_pos  # normalised a second time, as the official layer does
        x = x + attend(self.attention, self.pre_norm_q(x) + x_pos, key, value)
        return x + self.mlp(self.norm2(x))


class DecoderLayer(nn.Module):
    """The official decoder layer: linear self-attention of the target, linear cross-attention, ReLU MLP."""

    def __init__(self):
        super().__init__()
        self.unused = projections(bias=False)  # held by every official decoder layer, never run
        self.self_attn, self.cross_attn = projections(bias=True), projections(bias=True)
        self.mlp = mlp(nn.ReLU(inplace=True))
        self.norm1, self.norm2, self.norm3 = (nn.LayerNorm(D_MODEL) for _ in range(3))

    def forward(self, target, memory, target_pos, memory_pos):
        """``target``, ``target_pos``: ``[B, 1, C]``; ``memory``: ``[B, N, C]``; ``memory_pos``: ``[1, N, C]``."""
        t = self.norm1(target)
        target = target + attend(self.self_attn, t + target_pos, t + target_pos, t)
        t = self.norm2(target)
        target = target + attend(self.cross_attn, t + target_pos, memory + memory_pos, memory)
        return target + self.mlp(self.norm3(target))


def position_buffer() -> torch.Tensor:
    """``[1, D_MODEL, *MAX_CELLS]`` sine encoding with the official frequencies (see the module docstring)."""
    pe = torch.zeros(D_MODEL, *MAX_CELLS)
    y = torch.ones(MAX_CELLS).cumsum(0)[None]
    x = torch.ones(MAX_CELLS).cumsum(1)[None]
    freqs = torch.exp(torch.arange(0, D_MODEL // 2, 2).float() * (-math.log(10000.0) / D_MODEL // 2))[:, None, None]
    pe[0::4], pe[1::4], pe[2::4], pe[3::4] = (x * freqs).sin(), (x * freqs).cos(), (y * freqs).sin(), (y * freqs).cos()
    return pe[None]


class OfficialOETR(nn.Module):
    """The official network: ``model(image0, image1)`` on ``[B, H, W, 3]`` floats in ``[0, 1]`` -> two ``[B, 4]``
    xyxy boxes in input pixels (``forward_dummy``)."""

    def __init__(self):
        super().__init__()
        self.backbone = ResNet50()
        self.input_proj = nn.Conv2d(1024, D_MODEL, 1)
        self.msf_norm = nn.LayerNorm(D_MODEL)
        channels = (D_MODEL, D_MODEL // 2, D_MODEL // 2)  # the official PatchMerging's 2 * dim // 2**(i + 1), ...
        self.msf = nn.ModuleList(
            nn.Conv2d(D_MODEL, c, k, stride=2, padding=(k - 2) // 2) for k, c in zip(MSF_KERNELS, channels, strict=True)
        )
        self.input_proj2 = nn.Conv2d(sum(channels), D_MODEL, 1)
        self.tlbr_reg = nn.Sequential(
            nn.Linear(D_MODEL, D_MODEL, bias=False), nn.ReLU(inplace=True), nn.Linear(D_MODEL, 4)
        )
        self.heatmap_conv = nn.Sequential(
            nn.Conv2d(D_MODEL, D_MODEL, 3, padding=1),
            nn.GroupNorm(32, D_MODEL),
            nn.ReLU(inplace=True),
            nn.Conv2d(D_MODEL, 1, 1),
        )
        self.query_embed0, self.query_embed1 = nn.Embedding(1, D_MODEL), nn.Embedding(1, D_MODEL)
        self.encoder = nn.ModuleList(EncoderLayer() for _ in range(2 * ENCODER_PAIRS))
        self.decoder = nn.ModuleList(DecoderLayer() for _ in range(DECODER_LAYERS))
        for p in (*self.encoder.parameters(), *self.decoder.parameters()):
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)
        self.register_buffer("pe", position_buffer(), persistent=False)

    def features(self, image):
        """Backbone, projection, MSF (input made contiguous after its LayerNorm) and the second projection:
        ``[B, H, W, 3]`` -> ``[B, C, h, w]`` features and their ``[1, h * w, C]`` positions."""
        x = self.input_proj(self.backbone(image))
        x = self.msf_norm(x.flatten(2).transpose(1, 2)).transpose(1, 2).unflatten(-1, x.shape[-2:]).contiguous()
        x = self.input_proj2(torch.cat([conv(x) for conv in self.msf], dim=1))
        return x, self.pe[:, :, : x.shape[2], : x.shape[3]].flatten(2).transpose(1, 2)

    def decode(self, query_embed, memory, pos):
        """Both decoder layers on a zero target: ``[B, 1, C]``."""
        query = query_embed.weight[None].repeat(memory.shape[0], 1, 1)
        target = torch.zeros_like(query)
        for layer in self.decoder:
            target = layer(target, memory, query, pos)
        return target

    def box(self, memory, query, shape, image_size):
        """WS-centerness centre and the ``tlbr`` sides -> ``[B, 4]`` xyxy clamped to the image."""
        (h, w), (height, width) = shape, image_size
        similarity = torch.einsum("blc,bnc->bln", memory, query)
        heatmap = (memory * similarity).unflatten(1, (h, w)).permute(0, 3, 1, 2)  # a view, as einops gives it
        prob = self.heatmap_conv(heatmap).flatten(2).transpose(1, 2).softmax(dim=1)  # [B, N, 1]
        ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        grid = (torch.stack([xs, ys], dim=-1).reshape(1, -1, 2).float().to(prob) + 0.5) * (height // h)
        cx, cy = (prob * grid).sum(1).unbind(-1)
        t, left, b, r = self.tlbr_reg(query).sigmoid().squeeze(1).unbind(-1)
        return torch.stack(
            [
                (cx - left * width).clamp(0, width),
                (cy - t * height).clamp(0, height),
                (cx + r * width).clamp(0, width),
                (cy + b * height).clamp(0, height),
            ],
            dim=-1,
        )

    def forward(self, image0: torch.Tensor, image1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        (f0, pos0), (f1, pos1) = self.features(image0), self.features(image1)
        shape0, shape1 = f0.shape[-2:], f1.shape[-2:]
        f0, f1 = f0.flatten(2).transpose(1, 2), f1.flatten(2).transpose(1, 2)
        for i, layer in enumerate(self.encoder):
            if i % 2 == 0:
                f0, f1 = layer(f0, f0, pos0, pos0), layer(f1, f1, pos1, pos1)
            else:
                f0, f1 = layer(f0, f1, pos0, pos1), layer(f1, f0, pos1, pos0)
        q0, q1 = self.decode(self.query_embed0, f0, pos0), self.decode(self.query_embed1, f1, pos1)
        return self.box(f0, q0, shape0, image0.shape[1:3]), self.box(f1, q1, shape1, image1.shape[1:3])
