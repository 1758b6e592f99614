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

The forward is the official one statement by statement, so that it holds what the official code holds, as long
as it holds it (the memory column of ``bench/model.py`` rests on that, not only the time): both backbones run
before either image's projections, MSF and second projection, each of those for both images in turn; every
``nn.Sequential`` stage's input stays alive through the whole stage (the official ``x = self.layerN(x)``: the
stride-2 stem output through the max-pool and all of layer1, layer1's output through layer2, ...); torchvision's
bottleneck frees each map as it rebinds ``out`` and computes the shortcut last; the transformer keeps its
locals (normalised, position-added and projected queries, keys and values, the message) to each layer's
return, and the previous features of a cross layer until the next one. ``python bench/official_oetr.py
--check-memory`` compares the peak this gives with the live tensors the official code implies (worked out by
hand from its source, :func:`expected_peak`).

Where it still differs from the official code: the ResNet-50 is ours (:class:`oetr.model.backbone.Bottleneck`,
the same modules and arithmetic as torchvision's, which this environment lacks), weights are random rather
than ImageNet's, dropout (identity in eval) is left out, and the position frequencies follow the official
expression (``-math.log(10000.0) / d_model // 2``, which Python reads as ``floor(-log(1e4) / 256 / 2) = -1``).

Over 300 lines in one file, and on purpose: the forward and the memory walk that checks it (:class:`LiveTensors`,
:func:`expected_peak`) follow the same official statements side by side, and split apart they would drift.
"""

from __future__ import annotations

import argparse
import math

import torch
import torch.nn.functional as F  # noqa: N812 (the usual name)
from torch import nn

from oetr.model.backbone import RESNET50_BLOCKS, Bottleneck

D_MODEL = 256
HEADS = 8
ENCODER_PAIRS = 4
DECODER_LAYERS = 2
MAX_CELLS = (100, 100)  # the official NECK.MAX_SHAPE: the position buffer covers 3200 x 3200 px at stride 32
MSF_KERNELS = (4, 8, 16)
MSF_CHANNELS = (D_MODEL, D_MODEL // 2, D_MODEL // 2)  # the official PatchMerging's 2 * dim // 2**(i + 1), ...
SOFTMAX_TEMPERATURE = 1  # the official heatmap is multiplied by it: a copy (the value is unchanged)


class TorchvisionBottleneck(Bottleneck):
    """Our bottleneck's modules with torchvision's forward, statement for statement: each ``out = ...`` frees the
    map before it, the shortcut is computed after ``bn3`` and ``identity`` holds it to the return."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x
        out = self.conv1(x)
        out = self.bn1(out)
        out = self.relu(out)
        out = self.conv2(out)
        out = self.bn2(out)
        out = self.relu(out)
        out = self.conv3(out)
        out = self.bn3(out)
        if self.downsample is not None:
            identity = self.downsample(x)
        out += identity
        out = self.relu(out)
        return out


def sequential(x: torch.Tensor, *modules: nn.Module) -> torch.Tensor:
    """``nn.Sequential(*modules)(x)``, for the official ``layer0`` and ``layer1`` Sequentials, which wrap
    torchvision's stem modules: registering them here would add state-dict keys. The caller's reference keeps
    ``x`` alive to the end, as a Sequential's caller does."""
    for module in modules:
        x = module(x)
    return x


class ResNet50(nn.Module):
    """All of ResNet-50 (stem, layer1..4, avgpool, fc), as torchvision builds it; the forward runs to layer3 as the
    official ``ResnetEncoder`` does (``layer0 = Sequential(conv1, bn1, relu)``, ``layer1 = Sequential(maxpool,
    layer1)``, then ``layer2``, ``layer3``)."""

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        inplanes = 64
        for i, (n, stride) in enumerate(zip((*RESNET50_BLOCKS, 3), (1, 2, 2, 2), strict=True)):
            planes = 64 * 2**i
            blocks = [TorchvisionBottleneck(inplanes, planes, stride)]
            blocks += [TorchvisionBottleneck(planes * Bottleneck.expansion, planes) for _ in range(n - 1)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            inplanes = planes * Bottleneck.expansion
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(inplanes, 1000)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, input_image: torch.Tensor) -> torch.Tensor:
        """``[B, H, W, 3]`` RGB in ``[0, 1]`` -> ``[B, 1024, H/16, W/16]`` layer3 features."""
        x = input_image.permute(0, 3, 1, 2).contiguous()
        x = (x - 0.45) / 0.225
        x = sequential(x, self.conv1, self.bn1, self.relu)
        x = sequential(x, self.maxpool, self.layer1)
        x = self.layer2(x)
        x = self.layer3(x)
        return x


def linear_attention(queries, keys, values, q_mask=None, kv_mask=None, eps: float = 1e-6) -> torch.Tensor:
    """The official ``LinearAttention``: ``queries``: ``[B, L, H, D]``, ``keys, values``: ``[B, S, H, D]`` ->
    ``[B, L, H, D]``; its locals (``values / S`` among them) live to the return as there."""
    Q = F.elu(queries) + 1
    K = F.elu(keys) + 1
    if q_mask is not None:
        Q = Q * q_mask[:, :, None, None]
    if kv_mask is not None:
        K = K * kv_mask[:, :, None, None]
        values = values * kv_mask[:, :, None, None]
    v_length = values.size(1)
    values = values / v_length  # prevent fp16 overflow
    KV = torch.einsum("nshd,nshv->nhdv", K, values)
    Z = 1 / (torch.einsum("nlhd,nhd->nlh", Q, K.sum(dim=1)) + eps)
    queried_values = torch.einsum("nlhd,nhdv,nlh->nlhv", Q, KV, Z) * v_length
    return queried_values.contiguous()


def projections(bias: bool) -> nn.ModuleDict:
    """``q_proj``, ``k_proj``, ``v_proj`` and a bias-free ``merge``, ``D_MODEL -> D_MODEL`` each."""
    linears = {name: nn.Linear(D_MODEL, D_MODEL, bias=bias) for name in ("q_proj", "k_proj", "v_proj")}
    return nn.ModuleDict({**linears, "merge": nn.Linear(D_MODEL, D_MODEL, bias=False)})


def attend(proj: nn.ModuleDict, q, k, v, q_mask=None, kv_mask=None) -> torch.Tensor:
    """The official ``MultiHeadAttention`` (the decoder's) through ``proj``'s projections: ``[B, L, C]`` queries
    -> ``[B, L, C]``; the projected queries, keys and values live to the return as there."""
    bs = q.size(0)
    query = proj["q_proj"](q).view(bs, -1, HEADS, D_MODEL // HEADS)
    key = proj["k_proj"](k).view(bs, -1, HEADS, D_MODEL // HEADS)
    value = proj["v_proj"](v).view(bs, -1, HEADS, D_MODEL // HEADS)
    message = linear_attention(query, key, value, q_mask=q_mask, kv_mask=kv_mask)
    message = proj["merge"](message.view(bs, -1, D_MODEL))
    return message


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

    def forward(self, x, source, x_pos, s_pos):
        """``x``: ``[B, L, C]``, ``source``: ``[B, S, C]``, positions ``[1, L|S, C]`` -> ``[B, L, C]``. Inline,
        as the official layer is: ``query``, ``key``, ``value`` and ``message`` are held through the MLP."""
        bs = x.size(0)
        query = self.pre_norm_q(x)
        key = self.pre_norm_kv(source)
        value = self.pre_norm_kv(source)  # normalised a second time, as the official layer does
        query = query + x_pos
        key = key + s_pos
        value = value + s_pos
        query = self.attention["q_proj"](query).view(bs, -1, HEADS, D_MODEL // HEADS)
        key = self.attention["k_proj"](key).view(bs, -1, HEADS, D_MODEL // HEADS)
        value = self.attention["v_proj"](value).view(bs, -1, HEADS, D_MODEL // HEADS)
        message = linear_attention(query, key, value)
        message = self.attention["merge"](message.view(bs, -1, D_MODEL))
        x = x + message
        message2 = self.mlp(self.norm2(x))
        return x + message2


class DecoderLayer(nn.Module):
    """The official decoder layer: linear self-attention of the target, linear cross-attention, ReLU MLP."""

    def __init__(self):
        super().__init__()
        self.unused = projections(bias=False)  # held by every official decoder layer, never run
        self.self_attn, self.cross_attn = projections(bias=True), projections(bias=True)
        self.mlp = mlp(nn.ReLU(inplace=True))
        self.norm1, self.norm2, self.norm3 = (nn.LayerNorm(D_MODEL) for _ in range(3))

    def forward(self, tgt, memory, tgt_pos, m_pos):
        """``tgt``, ``tgt_pos``: ``[B, 1, C]``; ``memory``: ``[B, N, C]``; ``m_pos``: ``[1, N, C]``."""
        tgt2 = self.norm1(tgt)
        q = k = tgt2 + tgt_pos
        tgt2 = attend(self.self_attn, q, k, tgt2)
        tgt = tgt + tgt2
        tgt2 = self.norm2(tgt)
        tgt2 = attend(self.cross_attn, tgt2 + tgt_pos, memory + m_pos, memory)
        tgt = tgt + tgt2
        tgt2 = self.norm3(tgt)
        tgt2 = self.mlp(tgt2)
        tgt = tgt + tgt2
        return tgt


def position_buffer() -> torch.Tensor:
    """``[1, D_MODEL, *MAX_CELLS]`` sine encoding with the official frequencies (see the module docstring)."""
    pe = torch.zeros(D_MODEL, *MAX_CELLS)
    y = torch.ones(MAX_CELLS).cumsum(0)[None]
    x = torch.ones(MAX_CELLS).cumsum(1)[None]
    freqs = torch.exp(torch.arange(0, D_MODEL // 2, 2).float() * (-math.log(10000.0) / D_MODEL // 2))[:, None, None]
    pe[0::4], pe[1::4], pe[2::4], pe[3::4] = (x * freqs).sin(), (x * freqs).cos(), (y * freqs).sin(), (y * freqs).cos()
    return pe[None]


def box_tlbr_to_xyxy(loc, tlbr, max_h: int, max_w: int) -> torch.Tensor:
    """The official conversion: centre ``[B, 2]`` and sigmoid sides ``[B, 4]`` (t, l, b, r) -> ``[B, 4]`` xyxy."""
    t, left, b, r = tlbr.unbind(-1)
    x, y = loc.unbind(-1)
    t, b = t * max_h, b * max_h
    left, r = left * max_w, r * max_w
    return torch.stack(
        [
            (x - left).clamp(min=0.0, max=max_w),
            (y - t).clamp(min=0.0, max=max_h),
            (x + r).clamp(min=0.0, max=max_w),
            (y + b).clamp(min=0.0, max=max_h),
        ],
        dim=-1,
    )


class OfficialOETR(nn.Module):
    """The official network: ``model(image0, image1)`` on ``[B, H, W, 3]`` floats in ``[0, 1]`` -> two ``[B, 4]``
    xyxy boxes in input pixels (``forward_dummy``)."""

    def __init__(self):
        super().__init__()
        self.backbone = ResNet50()
        self.input_proj = nn.Conv2d(1024, D_MODEL, 1)
        self.msf_norm = nn.LayerNorm(D_MODEL)
        self.msf = nn.ModuleList(
            nn.Conv2d(D_MODEL, c, k, stride=2, padding=(k - 2) // 2)
            for k, c in zip(MSF_KERNELS, MSF_CHANNELS, strict=True)
        )
        self.input_proj2 = nn.Conv2d(sum(MSF_CHANNELS), D_MODEL, 1)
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

    def patch_merging(self, x):
        """The official ``PatchMerging`` (MSF): LayerNorm over channels, made contiguous, three strided convs
        concatenated; its caller still holds ``x``, the conv outputs live to the return."""
        _, _, h, w = x.shape
        x = x.flatten(2).transpose(1, 2)  # einops' 'n c h w -> n (h w) c': a view
        x = self.msf_norm(x)
        x = x.transpose(1, 2).unflatten(-1, (h, w)).contiguous()
        xs = []
        for conv in self.msf:
            xs.append(conv(x))
        x = torch.cat(xs, dim=1)
        return x

    def feature_extraction(self, image0, image1):
        """The official ``feature_extraction``: each step for both images before the next step, so the first
        image's layer3 map is held through the second image's backbone. -> features ``[B, C, h, w]`` and views
        of the position buffer ``[1, C, h, w]``."""
        feat0 = self.backbone(image0)
        feat1 = self.backbone(image1)
        feat0 = self.input_proj(feat0)
        feat1 = self.input_proj(feat1)
        feat0 = self.patch_merging(feat0)
        feat1 = self.patch_merging(feat1)
        feat0 = self.input_proj2(feat0)
        feat1 = self.input_proj2(feat1)
        pos0 = self.pe[:, :, : feat0.size(2), : feat0.size(3)]
        pos1 = self.pe[:, :, : feat1.size(2), : feat1.size(3)]
        return feat0, feat1, pos0, pos1

    def decode(self, tgt, memory, tgt_pos, m_pos):
        """The official ``TransformerDecoder`` (no final norm): ``[B, 1, C]``."""
        output = tgt
        for layer in self.decoder:
            output = layer(output, memory, tgt_pos, m_pos)
        return output

    def transformer(self, feat0, feat1, pos0, pos1):
        """The official ``QueryTransformer``: ``(hs0, hs1, memory0, memory1)``, ``[B, 1, C]`` and ``[B, N, C]``.
        Positions are copied once here (flattening a slice of the buffer); a cross layer's previous features
        (``src0``, ``src1``) stay alive until the next cross layer, the last ones through the decoders."""
        bs = feat0.shape[0]
        feat0 = feat0.flatten(2).permute(0, 2, 1)
        feat1 = feat1.flatten(2).permute(0, 2, 1)
        pos0 = pos0.flatten(2).permute(0, 2, 1)
        pos1 = pos1.flatten(2).permute(0, 2, 1)
        query_embed0 = self.query_embed0.weight.unsqueeze(0).repeat(bs, 1, 1)
        query_embed1 = self.query_embed1.weight.unsqueeze(0).repeat(bs, 1, 1)
        for i, layer in enumerate(self.encoder):
            if i % 2 == 0:
                feat0 = layer(feat0, feat0, pos0, pos0)
                feat1 = layer(feat1, feat1, pos1, pos1)
            else:
                src0, src1 = feat1, feat0
                feat0 = layer(feat0, src0, pos0, pos1)
                feat1 = layer(feat1, src1, pos1, pos0)
        tgt0 = torch.zeros_like(query_embed0)
        memory0 = feat0
        hs0 = self.decode(tgt0, memory0, query_embed0, pos0)
        tgt1 = torch.zeros_like(query_embed1)
        memory1 = feat1
        hs1 = self.decode(tgt1, memory1, query_embed1, pos1)
        return hs0, hs1, memory0, memory1

    def mesh_grid(self, h: int, w: int, stride: int, like: torch.Tensor) -> torch.Tensor:
        """Cell centres in input pixels, ``[1, h * w, 2]`` (x, y), as the official ``generate_mesh_grid``."""
        ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        return (torch.stack([xs, ys], dim=-1).reshape(1, -1, 2).float().to(like) + 0.5) * stride

    def center_estimation(self, hs0, hs1, memory0, memory1, shape0, shape1, height0: int, height1: int):
        """The official WS-centerness centres, both images step by step: ``[B, 2]`` each."""
        (h0, w0), (h1, w1) = shape0, shape1
        att0 = torch.einsum("blc,bnc->bln", memory0, hs0)  # [B, N, 1]
        att1 = torch.einsum("blc,bnc->bln", memory1, hs1)
        heatmap0 = (memory0 * att0).unflatten(1, (h0, w0)).permute(0, 3, 1, 2)  # a view, as einops gives it
        heatmap1 = (memory1 * att1).unflatten(1, (h1, w1)).permute(0, 3, 1, 2)
        heatmap0_flatten = self.heatmap_conv(heatmap0).flatten(2).transpose(1, 2) * SOFTMAX_TEMPERATURE
        heatmap1_flatten = self.heatmap_conv(heatmap1).flatten(2).transpose(1, 2) * SOFTMAX_TEMPERATURE
        prob_map0 = heatmap0_flatten.softmax(dim=1)  # [B, N, 1]
        prob_map1 = heatmap1_flatten.softmax(dim=1)
        coord_xy_map0 = self.mesh_grid(h0, w0, height0 // h0, prob_map0)
        coord_xy_map1 = self.mesh_grid(h1, w1, height1 // h1, prob_map1)
        box_cxy0 = (prob_map0 * coord_xy_map0).sum(1)
        box_cxy1 = (prob_map1 * coord_xy_map1).sum(1)
        return box_cxy0, box_cxy1

    def forward(self, image0: torch.Tensor, image1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The official ``forward_dummy``; its features and position views are held to the end as there."""
        h0, w0 = image0.shape[1:3]
        h1, w1 = image1.shape[1:3]
        feat0, feat1, pos0, pos1 = self.feature_extraction(image0, image1)
        shape0, shape1 = feat0.shape[2:], feat1.shape[2:]
        hs0, hs1, memory0, memory1 = self.transformer(feat0, feat1, pos0, pos1)
        box_cxy0, box_cxy1 = self.center_estimation(hs0, hs1, memory0, memory1, shape0, shape1, h0, h1)
        tlbr0 = self.tlbr_reg(hs0).sigmoid().squeeze(1)
        tlbr1 = self.tlbr_reg(hs1).sigmoid().squeeze(1)
        return box_tlbr_to_xyxy(box_cxy0, tlbr0, h0, w0), box_tlbr_to_xyxy(box_cxy1, tlbr1, h1, w1)


# The memory check: what the official code's variables hold, worked out from its source, against what this
# rendition allocates (torch.profiler) and what a process running it peaks at (bench/model.py's VmHWM growth).


class LiveTensors:
    """The fp32 tensors that the official forward's variables hold at each step, by name; the peak of their sum
    and what was alive at it. Only what the code holds: an op's own scratch (a convolution's workspace,
    LayerNorm's contiguous copy) is not counted."""

    def __init__(self):
        self.sizes: dict[str, int] = {}
        self.now = self.peak = 0
        self.at_peak: dict[str, int] = {}

    def new(self, name: str, *shape: int) -> str:
        self.sizes[name] = 4 * math.prod(shape)
        self.now += self.sizes[name]
        if self.now > self.peak:
            self.peak, self.at_peak = self.now, dict(self.sizes)
        return name

    def free(self, *names: str) -> None:
        for name in names:
            self.now -= self.sizes.pop(name)


def _half_up(n: int) -> int:
    """A stride-2 conv or pool with ``padding = kernel // 2``: ``ceil(n / 2)`` cells."""
    return -(-n // 2)


def _bottleneck_walk(live: LiveTensors, tag: str, b: int, planes: int, stride: int, h: int, w: int, shortcut: bool):
    """torchvision's bottleneck on an input its caller holds throughout -> (output name, h, w); ``shortcut``: the
    block has the downsample (the first of a stage)."""
    conv1 = live.new(f"{tag}.conv1", b, planes, h, w)
    out = live.new(f"{tag}.bn1", b, planes, h, w)
    live.free(conv1)
    h, w = (_half_up(h), _half_up(w)) if stride == 2 else (h, w)
    conv2 = live.new(f"{tag}.conv2", b, planes, h, w)
    live.free(out)
    out = live.new(f"{tag}.bn2", b, planes, h, w)
    live.free(conv2)
    conv3 = live.new(f"{tag}.conv3", b, planes * 4, h, w)
    live.free(out)
    out = live.new(f"{tag}", b, planes * 4, h, w)  # bn3's output, the block's (the shortcut is added in place)
    live.free(conv3)
    if shortcut:
        conv = live.new(f"{tag}.downsample.0", b, planes * 4, h, w)
        identity = live.new(f"{tag}.downsample.1", b, planes * 4, h, w)
        live.free(conv)
        live.free(identity)  # at the return
    return out, h, w


def _backbone_walk(live: LiveTensors, tag: str, b: int, h: int, w: int):
    """The official ``ResnetEncoder.forward`` to layer3 -> (layer3 output name, h, w)."""
    nchw = live.new(f"{tag} input permuted, contiguous", b, 3, h, w)
    shifted = live.new(f"{tag} x - 0.45", b, 3, h, w)
    x = live.new(f"{tag} normalised", b, 3, h, w)
    live.free(shifted, nchw)
    h, w = _half_up(h), _half_up(w)
    conv = live.new(f"{tag} conv1", b, 64, h, w)
    stem = live.new(f"{tag} bn1 (layer0)", b, 64, h, w)
    live.free(conv, x)
    h, w = _half_up(h), _half_up(w)
    stage_inputs = [stem, live.new(f"{tag} maxpool", b, 64, h, w)]  # both held through layer1
    x = stage_inputs[-1]
    for i, (blocks, stride) in enumerate(zip(RESNET50_BLOCKS, (1, 2, 2), strict=True)):
        for k in range(blocks):
            tag_k, planes = f"{tag} layer{i + 1}.{k}", 64 * 2**i
            out, h, w = _bottleneck_walk(live, tag_k, b, planes, stride if k == 0 else 1, h, w, shortcut=k == 0)
            if x not in stage_inputs:
                live.free(x)
            x = out
        live.free(*stage_inputs)  # the caller's ``x = self.layerN(x)`` lets the stage input go
        stage_inputs = [x]
    return x, h, w


def expected_peak(width: int, height: int, batch: int = 1) -> tuple[int, dict[str, int]]:
    """Peak bytes of the fp32 tensors the official ``forward_dummy`` holds on a pair of ``width`` x ``height``
    images (over what is alive before the call: images, weights), and what is alive at it, by name.

    Walks the official code from the images to the second projection, both images; the transformer and the head
    after it hold only ``[B, N, 256]`` token maps at stride 32 (N = 1064 at 1216x912: 1 MiB each), far below the
    backbone's stride-2 and stride-4 maps; :func:`profiled_peaks` measures that part separately.
    """
    live = LiveTensors()
    feats = [_backbone_walk(live, f"image{i}", batch, height, width) for i in (0, 1)]
    projected = []
    for i, (feat, h, w) in enumerate(feats):
        projected.append(live.new(f"image{i} input_proj", batch, D_MODEL, h, w))
        live.free(feat)
    merged = []
    for i, (proj, (_, h, w)) in enumerate(zip(projected, feats, strict=True)):
        norm = live.new(f"image{i} msf norm", batch, h * w, D_MODEL)
        x = live.new(f"image{i} msf norm, contiguous", batch, D_MODEL, h, w)
        live.free(norm)
        xs = [live.new(f"image{i} msf conv{k}", batch, c, h // 2, w // 2) for k, c in enumerate(MSF_CHANNELS)]
        merged.append(live.new(f"image{i} msf cat", batch, sum(MSF_CHANNELS), h // 2, w // 2))
        live.free(x, *xs, proj)
    for i, (cat, (_, h, w)) in enumerate(zip(merged, feats, strict=True)):
        live.new(f"image{i} input_proj2", batch, D_MODEL, h // 2, w // 2)
        live.free(cat)
    return live.peak, live.at_peak


def _live_peak(prof) -> tuple[int, int]:
    """Peak of the running sum of a profile's CPU allocations and frees, and the sum at the end (bytes)."""
    events = sorted((e for e in prof.profiler.kineto_results.events() if e.name() == "[memory]"), key=_start_ns)
    now = peak = 0
    for event in events:
        now += event.nbytes()
        peak = max(peak, now)
    return peak, now


def _start_ns(event) -> int:
    return event.start_ns()


def profiled_peaks(model: OfficialOETR, width: int, height: int) -> tuple[int, int]:
    """``(forward, after features)``: peak bytes of the tensors this rendition allocates (torch.profiler's
    memory events: every allocation through torch's CPU allocator, op scratch included) above what was alive
    before, for the whole forward and for what follows ``feature_extraction`` (above the features it returns).

    On this CPU build the scratch is oneDNN's: a convolution's output in its blocked layout beside the plain one
    (5.6 % over :func:`expected_peak` at 640x480 and 1216x912) and the weights of the 16 x 16 MSF convolution
    reordered on every call (32 MiB), which is the whole forward's peak below about 400x300."""
    from torch.profiler import ProfilerActivity, profile

    image0, image1 = torch.rand(1, height, width, 3), torch.rand(1, height, width, 3)
    with torch.no_grad():
        model(image0, image1)  # warm-up: one-off allocations (oneDNN's kernels) out of the profile
        with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
            model(image0, image1)
        forward, _ = _live_peak(prof)
        feat0, feat1, pos0, pos1 = model.feature_extraction(image0, image1)
        with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
            hs0, hs1, memory0, memory1 = model.transformer(feat0, feat1, pos0, pos1)
            shapes = feat0.shape[2:], feat1.shape[2:]
            centres = model.center_estimation(hs0, hs1, memory0, memory1, *shapes, height, height)
            del centres, hs0, hs1, memory0, memory1
        after, _ = _live_peak(prof)
    return forward, after


def check_memory(sizes: list[str], repeats: int) -> None:
    """Print, per ``WxH``, the expected peak of the official code's tensors, this rendition's profiled peak and
    the VmHWM growth of a fresh process running it as ``bench/model.py`` measures the ``official`` case."""
    import multiprocessing as mp

    from model import measure  # bench/model.py: the same measurement as the bench's official case

    mib = 2**20
    torch.manual_seed(0)
    model = OfficialOETR().eval()
    for size in sizes:
        width, height = (int(v) for v in size.split("x"))
        expected, alive = expected_peak(width, height)
        forward, after = profiled_peaks(model, width, height)
        measured = measure(
            mp.get_context("spawn"), f"official@{size}", "fp32", argparse.Namespace(repeats=repeats, train=False)
        )
        vmhwm = measured[2] if measured else None
        print(f"# {size}: alive at the expected peak (MiB):")
        for name, nbytes in alive.items():
            print(f"#   {nbytes / mib:7.1f}  {name}")
        vm = f"{vmhwm:.1f} MiB ({vmhwm * mib / expected:.2f}x expected)" if vmhwm else "n/a"
        print(
            f"{size}: expected {expected / mib:.1f} MiB; profiled {forward / mib:.1f} MiB "
            f"({forward / expected:.3f}x; after the features {after / mib:.1f} MiB); VmHWM growth {vm}",
            flush=True,
        )


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check-memory", action="store_true", help="compare the peaks (see check_memory)")
    parser.add_argument("--sizes", nargs="+", default=["640x480", "1216x912"], help="WxH ...")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls of the VmHWM measurement")
    args = parser.parse_args(argv)
    if not args.check_memory:
        parser.error("nothing to do: give --check-memory")
    check_memory(args.sizes, args.repeats)


if __name__ == "__main__":
    main()
