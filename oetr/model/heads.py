"""Overlap regression: the single-query decoder, the WS-centerness head and the box-side head.

Boxes are ``[x0, y0, x1, y1]`` in input pixels, ``(0, 0)`` the top-left corner of the top-left
pixel. Sides are ``(t, l, b, r)``: distances from the centre to the top, left, bottom and right
border as fractions of the image height (t, b) and width (l, r), so that the box is
``[cx - l W, cy - t H, cx + r W, cy + b H]``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812 (the usual name)
from torch import nn

from .attention import qkv_projections, split_heads, wide
from .padding import extent_mask, zero_outside


class CrossAttentionLayer(nn.Module):
    """Pre-norm decoder layer: the query attends (softmax) to the valid memory cells, then an MLP.

    Keys carry the positional encoding, values do not (as in DETR). Softmax attention is cheap
    here: one query against ``N`` cells is ``O(N)``.
    """

    def __init__(self, dim: int, heads: int, mlp_ratio: int = 2):
        super().__init__()
        self.heads = heads
        self.norm = nn.LayerNorm(dim)
        self.q_proj, self.k_proj, self.v_proj = qkv_projections(dim)
        self.merge = nn.Linear(dim, dim, bias=False)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_ratio * dim), nn.ReLU(), nn.Linear(mlp_ratio * dim, dim))

    def forward(self, query, memory, pos, mask=None):
        """``query``: ``[B, 1, C]``, ``memory``: ``[B, N, C]``, ``pos``: ``[1, N, C]``, ``mask``: ``[B, N]``.

        Returns the updated query, ``[B, 1, C]``.
        """
        q = split_heads(self.q_proj(self.norm(query)), self.heads).transpose(1, 2)  # [B, H, 1, D]
        k = split_heads(self.k_proj(memory + pos), self.heads).transpose(1, 2)  # [B, H, N, D]
        v = split_heads(self.v_proj(memory), self.heads).transpose(1, 2)
        attn_mask = None if mask is None else mask[:, None, None, :]
        message = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask).transpose(1, 2).flatten(-2)
        query = query + self.merge(message)
        return query + self.mlp(self.norm_mlp(query))


class QueryDecoder(nn.Module):
    """Decodes one learned query per image against its correlated features: ``[B, 1, C]`` -> ``[B, 1, C]``.

    With a single query, decoder self-attention would only be a fixed linear map of the query, so
    each layer is cross-attention plus MLP. The learned query is the layer input itself (a query
    position embedding beside it would carry no information).
    """

    def __init__(self, dim: int, heads: int, num_layers: int, mlp_ratio: int = 2):
        super().__init__()
        self.layers = nn.ModuleList(CrossAttentionLayer(dim, heads, mlp_ratio) for _ in range(num_layers))
        self.norm = nn.LayerNorm(dim)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, query, memory, pos, mask=None):
        for layer in self.layers:
            query = layer(query, memory, pos, mask)
        return self.norm(query)


class MaskedGroupNorm(nn.GroupNorm):
    """GroupNorm with statistics over the valid cells only (parameters as ``nn.GroupNorm``); float32 output
    (float64 for float64 input)."""

    def forward(self, x: torch.Tensor, extent: torch.Tensor | None = None) -> torch.Tensor:
        b, c, h, w = x.shape
        x = wide(x).reshape(b, self.num_groups, c // self.num_groups, h, w)
        if extent is None:
            mean = x.mean(dim=(2, 3, 4), keepdim=True)
            var = x.var(dim=(2, 3, 4), unbiased=False, keepdim=True)
        else:
            m = extent_mask(extent, h, w)[:, None, None].to(x.dtype)
            count = m.sum(dim=(2, 3, 4), keepdim=True) * (c // self.num_groups)
            mean = (x * m).sum(dim=(2, 3, 4), keepdim=True) / count
            var = ((x - mean).square() * m).sum(dim=(2, 3, 4), keepdim=True) / count
        x = ((x - mean) * torch.rsqrt(var + self.eps)).reshape(b, c, h, w)
        return x * self.weight[:, None, None] + self.bias[:, None, None]


class CenterHead(nn.Module):
    """WS-centerness: the expected overlap centre under a softmax over the feature grid.

    The query-memory similarity re-weights the memory (stressing cells that look like the overlap),
    a small FCN (conv3x3-GN-ReLU-conv1x1) turns it into one logit per cell, a softmax over the
    valid cells gives ``P_c(x, y)``, and the centre is the ``P_c``-weighted sum of the cell centres
    (paper Eq. 3), in input pixels. It runs in float32 under autocast too: bfloat16 would put a
    centre near x = 1000 px on a 4 px raster.
    """

    def __init__(self, dim: int, groups: int, stride: int):
        super().__init__()
        if dim % groups:
            raise ValueError(f"dim {dim} is not divisible by {groups} GroupNorm groups")
        self.stride = stride
        self.conv = nn.Conv2d(dim, dim, 3, padding=1)
        self.norm = MaskedGroupNorm(groups, dim)
        self.logits = nn.Conv2d(dim, 1, 1, bias=False)  # a bias would be a no-op under the softmax

    def forward(self, memory, query, shape: tuple[int, int], extent=None):
        """
        Args:
            memory: ``[B, N, C]`` correlated features of one image (``N = h * w``); query: ``[B, 1, C]``.
            shape: ``(h, w)`` of the grid; extent: ``[B, 2]`` valid cells or ``None``.
        Returns:
            center: ``[B, 2]`` float32 ``(x, y)`` in input pixels;
            prob: ``[B, h, w]`` float32 centre probabilities (0 on padded cells).
        """
        h, w = shape
        with torch.autocast(memory.device.type, enabled=False):
            memory, query = memory.float(), query.float()
            similarity = memory @ query.transpose(1, 2) * memory.shape[-1] ** -0.5  # [B, N, 1]
            x = (memory * similarity).transpose(1, 2).unflatten(-1, (h, w))  # [B, C, h, w]
            x = F.relu(self.norm(self.conv(zero_outside(x, extent)), extent))
            logits = self.logits(x).flatten(1)  # [B, N]
            if extent is not None:
                logits = logits.masked_fill(~extent_mask(extent, h, w).flatten(1), float("-inf"))
            prob = logits.softmax(dim=-1)
            return prob @ cell_centers(h, w, self.stride, prob.device), prob.unflatten(1, (h, w))


def cell_centers(h: int, w: int, stride: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """``[h * w, 2]`` centres ``(x, y)``, in input pixels, of the cells of a grid (row-major)."""
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return (torch.stack([xs, ys], dim=-1).reshape(-1, 2).to(dtype) + 0.5) * stride


class BoxHead(nn.Module):
    """MLP on the decoded query -> sigmoid -> sides ``(t, l, b, r)`` in ``(0, 1)``: ``[B, 1, C]`` -> ``[B, 4]``.

    Float32 under autocast as well: it is tiny, and the sides are multiplied by the image size.
    """

    def __init__(self, dim: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, 4))

    def forward(self, query: torch.Tensor) -> torch.Tensor:
        with torch.autocast(query.device.type, enabled=False):
            return self.mlp(query.float()).squeeze(1).sigmoid()


def sides_to_xyxy(center: torch.Tensor, sides: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """``[B, 4]`` xyxy box from its ``[B, 2]`` centre (px), sides ``(t, l, b, r)`` and image size ``(W, H)``."""
    (cx, cy), (w, h) = center.unbind(-1), size.unbind(-1)
    top, left, bottom, right = sides.unbind(-1)
    return torch.stack([cx - left * w, cy - top * h, cx + right * w, cy + bottom * h], dim=-1)


def clip_to_image(boxes: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """Clip ``[B, 4]`` xyxy boxes to ``[0, W] x [0, H]`` with per-sample ``[B, 2]`` sizes ``(W, H)``."""
    return boxes.clamp_min(0).minimum(size.repeat(1, 2))
