"""Decoder self-attention over the N x Nv hierarchical queries: vanilla or direction-decoupled.

Vanilla attends over all N * Nv queries at once: O((N Nv)^2). Decoupled (the paper,
after MapTRv2) attends across instances with the points folded into the batch, then
across points with the instances folded into the batch: O(N^2 Nv + N Nv^2).
"""

from __future__ import annotations

from torch import Tensor, nn


class VanillaSelfAttention(nn.Module):
    def __init__(self, dim: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)

    def forward(self, x: Tensor, pos: Tensor) -> Tensor:
        """x, pos (B, N, Nv, C) -> (B, N, Nv, C)."""
        b, n, nv, c = x.shape
        flat, qk = x.reshape(b, n * nv, c), (x + pos).reshape(b, n * nv, c)
        return self.attn(qk, qk, flat, need_weights=False)[0].view(b, n, nv, c)


class DecoupledSelfAttention(nn.Module):
    def __init__(self, dim: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.across_instances = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.across_points = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: Tensor, pos: Tensor) -> Tensor:
        """x, pos (B, N, Nv, C) -> (B, N, Nv, C)."""
        b, n, nv, c = x.shape
        # instances as the sequence: (B * Nv, N, C)
        seq = x.transpose(1, 2).reshape(b * nv, n, c)
        qk = (x + pos).transpose(1, 2).reshape(b * nv, n, c)
        x = self.norm(
            x + self.across_instances(qk, qk, seq, need_weights=False)[0].view(b, nv, n, c).transpose(1, 2)
        )
        # points as the sequence: (B * N, Nv, C)
        seq = x.reshape(b * n, nv, c)
        qk = (x + pos).reshape(b * n, nv, c)
        return self.across_points(qk, qk, seq, need_weights=False)[0].view(b, n, nv, c)


def build_self_attention(kind: str, dim: int, heads: int, dropout: float = 0.0) -> nn.Module:
    if kind == "vanilla":
        return VanillaSelfAttention(dim, heads, dropout)
    if kind == "decoupled":
        return DecoupledSelfAttention(dim, heads, dropout)
    raise ValueError(f"decoder.self_attn: '{kind}' is not one of 'decoupled', 'vanilla'")
