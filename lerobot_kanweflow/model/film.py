"""FiLM conditioning (Perez et al. 2018) as used by the DP3 / FlowPolicy `ConditionalResidualBlock1D`:
a Mish + Linear map from the global condition to a per-channel scale and shift.

DP3 applies `scale * h + shift` inside a residual branch. The RWKV-KAN blocks modulate the residual
stream itself, where a scale near 0 at initialisation would shrink the signal block after block, so
they use `(1 + scale) * h + shift` (`scale_offset=1.0`); the DP3 control arm uses `scale_offset=0.0`.
Both have the same parameters.
"""

from __future__ import annotations

from torch import Tensor, nn

from lerobot_kanweflow.model.linear import Linear


class FiLM(nn.Module):
    """(B, T, C) features, (B, cond_dim) condition -> (B, T, C), channels on the last axis."""

    def __init__(self, cond_dim: int, channels: int, scale_offset: float = 1.0):
        super().__init__()
        self.channels = channels
        self.scale_offset = scale_offset
        self.to_scale_shift = nn.Sequential(nn.Mish(), Linear(cond_dim, 2 * channels))

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        """x: (B, T, C), cond: (B, cond_dim) -> (B, T, C)."""
        scale, shift = self.to_scale_shift(cond).unsqueeze(1).chunk(2, dim=-1)  # (B, 1, C) each
        return (scale + self.scale_offset) * x + shift
