"""The "r/w MHSA block" ablation of Table V: a pre-norm ViT block (Dosovitskiy et al. 2020) in place
of RWKV, i.e. `y = x + MHSA(LN1(x) + P); z = y + MLP(LN2(y))`.

Self-attention alone ignores order, while RWKV's decay and token shift know positions, so fixed
sinusoidal positions P are added to the attention input. The MLP (GELU, hidden `mlp_ratio * C`,
default 1.0) plays the part of RWKV channel mixing, whose hidden width is C in the paper.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_kanweflow.model.linear import Linear
from lerobot_kanweflow.model.time_embedding import sinusoidal_embedding


class AttentionMixer(nn.Module):
    """(B, T, C) -> (B, T, C)."""

    def __init__(self, dim: int, num_heads: int = 8, mlp_ratio: float = 1.0):
        super().__init__()
        if num_heads < 1 or dim % num_heads != 0:
            raise ValueError(f"attention_heads: expected a divisor of dim={dim}, got {num_heads}")
        hidden = max(1, int(round(dim * mlp_ratio)))
        self.dim = dim
        self.attention_norm = nn.LayerNorm(dim)
        self.attention = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.mlp_norm = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(Linear(dim, hidden), nn.GELU(), Linear(hidden, dim))

    def forward(self, x: Tensor) -> Tensor:
        """x: (B, T, C) -> (B, T, C)."""
        steps = torch.arange(x.shape[1], device=x.device, dtype=torch.float32)
        positions = sinusoidal_embedding(steps, self.dim).to(x.dtype)  # (T, C)
        h = self.attention_norm(x) + positions
        x = x + self.attention(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.mlp_norm(x))
