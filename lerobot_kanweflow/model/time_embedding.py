"""Flow-time embedding shared by both UNets: sinusoidal features of `time_scale * t` and an MLP.

DP3's `diffusion_step_encoder`: SinusoidalPosEmb(d) -> Linear(d, 4d) -> Mish -> Linear(4d, d).
FlowPolicy feeds it `99 * t` for t in [0, 1], i.e. the DDPM step range [0, 99] the sinusoidal
frequencies were tuned for (DP3 trains with 100 steps); `time_scale` keeps that factor explicit.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from lerobot_kanweflow.model.linear import Linear


def sinusoidal_embedding(t: Tensor, dim: int) -> Tensor:
    """Transformer-style features: t (B,) -> (B, dim) = [sin(t f_j), cos(t f_j)], f_j = 10000^(-j/(dim/2-1))."""
    if dim < 4 or dim % 2 != 0:
        raise ValueError(f"dim: expected an even number >= 4 for sinusoidal features, got {dim}")
    half = dim // 2
    frequencies = torch.exp(
        torch.arange(half, device=t.device, dtype=torch.float32) * (-math.log(10000.0) / (half - 1))
    )
    angles = t.float()[:, None] * frequencies[None, :]
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class TimestepEncoder(nn.Module):
    """t (B,) in [0, 1] -> (B, dim)."""

    def __init__(self, dim: int = 128, time_scale: float = 99.0):
        super().__init__()
        if dim < 4 or dim % 2 != 0:
            raise ValueError(f"time_embed_dim: expected an even number >= 4, got {dim}")
        self.dim = dim
        self.time_scale = time_scale
        self.mlp = nn.Sequential(Linear(dim, 4 * dim), nn.Mish(), Linear(4 * dim, dim))

    def forward(self, t: Tensor) -> Tensor:
        """t: (B,) -> (B, dim)."""
        features = sinusoidal_embedding(t * self.time_scale, self.dim)
        return self.mlp(features.to(self.mlp[0].weight.dtype))
