"""The feature-correlation encoder: interleaved self- and cross-attention with linear attention.

Tokens are the cells of the stride-32 feature maps, flattened row-major: ``[B, N, C]`` with
``N = h * w``. Masks are ``[B, N]`` bool, True on cells that belong to the image; padded cells are
neither attended to (their keys and values are zeroed) nor updated meaningfully (their outputs are
left for the caller to ignore).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812 (the usual name)
from torch import nn


def sine_positional_encoding(height: int, width: int, dim: int, device=None) -> torch.Tensor:
    """``[1, height * width, dim]`` 2-D sine encoding of the cell indices (row-major).

    Channels are four blocks of ``dim / 4``: ``sin(x f), cos(x f), sin(y f), cos(y f)`` with
    frequencies ``f_k = 10000^(-4k / dim)``; ``x, y`` are cell indices. It depends on absolute
    indices only, so a padded map encodes its valid cells exactly as the unpadded map does.
    """
    if dim % 4:
        raise ValueError(f"the positional encoding needs a dimension divisible by 4, got {dim}")
    freqs = torch.exp(torch.arange(dim // 4, device=device) * (-4 * math.log(10000.0) / dim))
    y, x = torch.meshgrid(
        torch.arange(height, device=device, dtype=torch.float32),
        torch.arange(width, device=device, dtype=torch.float32),
        indexing="ij",
    )
    x, y = x.reshape(-1, 1) * freqs, y.reshape(-1, 1) * freqs
    return torch.cat([x.sin(), x.cos(), y.sin(), y.cos()], dim=1)[None]


def qkv_projections(dim: int) -> tuple[nn.Linear, nn.Linear, nn.Linear]:
    """The bias-free ``dim -> dim`` query, key and value projections of one attention layer.

    Returned rather than wrapped in a module: the layers hold them as ``q_proj``, ``k_proj`` and
    ``v_proj``, the names (and the parameter order) of the shipped weights and of training checkpoints.
    """
    return nn.Linear(dim, dim, bias=False), nn.Linear(dim, dim, bias=False), nn.Linear(dim, dim, bias=False)


def split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    """``[B, N, C]`` -> ``[B, N, heads, C / heads]``."""
    return x.unflatten(-1, (heads, -1))


def wide(x: torch.Tensor) -> torch.Tensor:
    """``x`` in float32, or as it is when it is wider (float64: tests of exact arithmetic)."""
    return x if x.dtype == torch.float64 else x.float()


def linear_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    q_mask: torch.Tensor | None = None,
    kv_mask: torch.Tensor | None = None,
    eps: float = 1e-6,
) -> torch.Tensor:
    """Linear attention (Katharopoulos et al. 2020) with the feature map ``elu(x) + 1``.

    Args:
        q: ``[B, N, H, D]``; k, v: ``[B, M, H, D]``; q_mask: ``[B, N]``; kv_mask: ``[B, M]`` (bool).
    Returns:
        ``[B, N, H, D]`` float32 (float64 for float64 inputs), 0 at masked queries. Computed in float32 even under
        autocast: the key sums run over thousands of cells and would lose their precision in bfloat16.
    """
    with torch.autocast(q.device.type, enabled=False):
        q, k, v = F.elu(wide(q)) + 1, F.elu(wide(k)) + 1, wide(v)
        if q_mask is not None:
            q = q * q_mask[:, :, None, None]
        if kv_mask is not None:
            k, v = k * kv_mask[:, :, None, None], v * kv_mask[:, :, None, None]
        kv = torch.einsum("bmhd,bmhe->bhde", k, v)
        normaliser = 1 / (torch.einsum("bnhd,bhd->bnh", q, k.sum(dim=1)) + eps)
        return torch.einsum("bnhd,bhde,bnh->bnhe", q, kv, normaliser)


class AttentionLayer(nn.Module):
    """Pre-norm linear-attention layer: ``x`` attends to ``source`` (itself for self-attention).

    The positional encoding is added to both normalised inputs in every layer (paper: unlike
    LoFTR, which adds it once), then projections, attention, a merge and a GELU MLP, each residual.
    """

    def __init__(self, dim: int, heads: int, mlp_ratio: int = 2):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.norm_x = nn.LayerNorm(dim)
        self.norm_source = nn.LayerNorm(dim)
        self.q_proj, self.k_proj, self.v_proj = qkv_projections(dim)
        self.merge = nn.Linear(dim, dim, bias=False)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(
            nn.Linear(dim, mlp_ratio * dim, bias=False), nn.GELU(), nn.Linear(mlp_ratio * dim, dim, bias=False)
        )

    def forward(
        self,
        x: torch.Tensor,
        source: torch.Tensor,
        pos_x: torch.Tensor,
        pos_source: torch.Tensor,
        mask_x: torch.Tensor | None = None,
        mask_source: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``x``: ``[B, N, C]``, ``source``: ``[B, M, C]``, ``pos_*``: ``[1, N|M, C]``, masks: ``[B, N|M]``.

        Returns the updated ``x``, ``[B, N, C]``.
        """
        src = self.norm_source(source) + pos_source
        q = split_heads(self.q_proj(self.norm_x(x) + pos_x), self.heads)
        k, v = split_heads(self.k_proj(src), self.heads), split_heads(self.v_proj(src), self.heads)
        message = linear_attention(q, k, v, mask_x, mask_source).flatten(-2)
        x = x + self.merge(message)
        return x + self.mlp(self.norm_mlp(x))


class CorrelationEncoder(nn.Module):
    """``num_layers`` x (self, cross) attention over the two images' tokens, then a LayerNorm (``final_norm``;
    the official network has none).

    Cross-attention updates both images from each other's previous state (symmetric). Every layer
    has its own weights; the self layer and the cross layer of one step are shared by both images.
    """

    def __init__(self, dim: int, heads: int, num_layers: int, mlp_ratio: int = 2, final_norm: bool = True):
        super().__init__()
        self.self_layers = nn.ModuleList(AttentionLayer(dim, heads, mlp_ratio) for _ in range(num_layers))
        self.cross_layers = nn.ModuleList(AttentionLayer(dim, heads, mlp_ratio) for _ in range(num_layers))
        self.norm = nn.LayerNorm(dim) if final_norm else nn.Identity()
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, f0, f1, pos0, pos1, mask0=None, mask1=None):
        """``f0``: ``[B, N0, C]``, ``f1``: ``[B, N1, C]``, ``pos*``: ``[1, N*, C]``, ``mask*``: ``[B, N*]``.

        Returns the correlated ``(f0, f1)``, shapes unchanged.
        """
        for self_layer, cross_layer in zip(self.self_layers, self.cross_layers, strict=True):
            f0 = self_layer(f0, f0, pos0, pos0, mask0, mask0)
            f1 = self_layer(f1, f1, pos1, pos1, mask1, mask1)
            f0, f1 = (
                cross_layer(f0, f1, pos0, pos1, mask0, mask1),
                cross_layer(f1, f0, pos1, pos0, mask1, mask0),
            )
        return self.norm(f0), self.norm(f1)
