"""One RWKV-KAN block of the UNet: channel projection, FiLM from the condition, temporal mixer,
channel calibration. (B, T, C_in), (B, cond_dim) -> (B, T, C).

    h = FiLM(proj(x), cond);  h = mixer(h);  out = calibration(h)

The mixer ("rwkv": paper Eq. 1-7; "conv", "attention": Table V replacements) and the calibration
(GroupKAN and its replacements) are residual themselves. The paper does not say where the condition
enters; FiLM on the block input follows DP3 / FlowPolicy, which modulate every residual block.
"""

from __future__ import annotations

from typing import Literal

from torch import Tensor, nn

from lerobot_kanweflow.model.attention_mixer import AttentionMixer
from lerobot_kanweflow.model.conv_mixer import ConvMixer
from lerobot_kanweflow.model.film import FiLM
from lerobot_kanweflow.model.linear import Linear
from lerobot_kanweflow.model.rwkv import RWKVMixer

MixerKind = Literal["rwkv", "conv", "attention"]
MIXER_KINDS: tuple[str, ...] = ("rwkv", "conv", "attention")


def build_mixer(
    kind: MixerKind,
    dim: int,
    use_time_mixing: bool = True,
    use_channel_mixing: bool = True,
    channel_hidden_ratio: float = 1.0,
    attention_heads: int = 8,
) -> nn.Module:
    """The temporal mixer named by `kind`; (B, T, C) -> (B, T, C). The RWKV switches only apply to "rwkv"."""
    if kind == "rwkv":
        return RWKVMixer(dim, use_time_mixing, use_channel_mixing, channel_hidden_ratio)
    if kind == "conv":
        return ConvMixer(dim)
    if kind == "attention":
        return AttentionMixer(dim, attention_heads, mlp_ratio=channel_hidden_ratio)
    raise ValueError(f"mixer: expected one of {MIXER_KINDS}, got {kind!r}")


class RWKVKANBlock(nn.Module):
    """(B, T, in_dim), (B, cond_dim) -> (B, T, dim)."""

    def __init__(self, in_dim: int, dim: int, cond_dim: int, mixer: nn.Module, calibration: nn.Module):
        super().__init__()
        self.projection = Linear(in_dim, dim) if in_dim != dim else nn.Identity()
        self.film = FiLM(cond_dim, dim)
        self.mixer = mixer
        self.calibration = calibration

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        """x: (B, T, in_dim), cond: (B, cond_dim) -> (B, T, dim)."""
        h = self.film(self.projection(x), cond)
        return self.calibration(self.mixer(h))
