"""RWKV time mixing, channel mixing and the RWKV mixer block (paper Eq. 1-7).

All modules map (B, T, C) -> (B, T, C). Initialisation follows RWKV-4's first-layer recipe
(BlinkDL/RWKV-LM, `RWKV_TimeMix.__init__`): per-channel token-shift ramps, decays spread
log-uniformly-ish over exp(-5)..exp(3), bonus log(0.3) with a small zigzag.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_kanweflow.model.linear import Linear
from lerobot_kanweflow.model.wkv import bidirectional_wkv


def token_shift(x: Tensor) -> Tensor:
    """The previous token at every step, zeros at t=0 (RWKV-4's `nn.ZeroPad2d((0, 0, 1, -1))`).

    x: (B, T, C) -> (B, T, C).
    """
    return F.pad(x, (0, 0, 1, -1))


class TimeMixing(nn.Module):
    """`TM(x) = W_o(sigmoid(r) * wkv(k, v))` with the bidirectional WKV (paper Eq. 1-4).

    r, k, v are C x C projections of the token-shifted input `x~ = mix * x + (1 - mix) * x_prev`,
    with a separate learned per-channel `mix` for each of r, k, v as in RWKV-4. The decay is
    `w = exp(decay_log)`, so it stays positive whatever the optimiser does.
    """

    def __init__(self, dim: int):
        super().__init__()
        if dim < 1:
            raise ValueError(f"dim: expected a positive channel count, got {dim}")
        ramp = torch.arange(dim, dtype=torch.float32) / dim
        # RWKV-4 layer-0 values: mix_k = mix_v = ramp, mix_r = ramp ** 0.5.
        self.mix_k = nn.Parameter(ramp.clone())
        self.mix_v = nn.Parameter(ramp.clone())
        self.mix_r = nn.Parameter(ramp.sqrt())
        # RWKV-4: decay_speed[h] = -5 + 8 * (h / (C - 1)) ** 0.7 (layer 0), used as w = exp(.).
        position = torch.arange(dim, dtype=torch.float32) / max(dim - 1, 1)
        self.decay_log = nn.Parameter(-5.0 + 8.0 * position**0.7)
        zigzag = torch.tensor([(i + 1) % 3 - 1 for i in range(dim)], dtype=torch.float32) * 0.5
        self.bonus = nn.Parameter(torch.full((dim,), math.log(0.3)) + zigzag)
        self.key = Linear(dim, dim, bias=False)
        self.value = Linear(dim, dim, bias=False)
        self.receptance = Linear(dim, dim, bias=False)
        self.output = Linear(dim, dim, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        """x: (B, T, C) -> (B, T, C)."""
        previous = token_shift(x)
        # lerp needs its weight in x's dtype, which is bf16/fp16 under autocast while mix_* stay float32.
        k = self.key(torch.lerp(previous, x, self.mix_k.to(x.dtype)))
        v = self.value(torch.lerp(previous, x, self.mix_v.to(x.dtype)))
        r = self.receptance(torch.lerp(previous, x, self.mix_r.to(x.dtype)))
        wkv = bidirectional_wkv(k, v, torch.exp(self.decay_log), self.bonus)
        return self.output(torch.sigmoid(r) * wkv)


class ChannelMixing(nn.Module):
    """`CM(x) = sigmoid(W'_r x) * W'_v ReLU(W'_k x)^2` (paper Eq. 5-6), no token shift.

    `hidden_ratio` sets the width of `W'_k` relative to C; the paper gives all three matrices as
    C x C, so the default is 1.0 (RWKV itself uses 4.0).
    """

    def __init__(self, dim: int, hidden_ratio: float = 1.0):
        super().__init__()
        hidden = int(round(dim * hidden_ratio))
        if hidden < 1:
            raise ValueError(f"hidden_ratio: expected a value giving >= 1 hidden unit, got {hidden_ratio}")
        self.key = Linear(dim, hidden, bias=False)
        self.value = Linear(hidden, dim, bias=False)
        self.receptance = Linear(dim, dim, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        """x: (B, T, C) -> (B, T, C)."""
        return torch.sigmoid(self.receptance(x)) * self.value(torch.relu(self.key(x)).square())


class RWKVMixer(nn.Module):
    """Pre-norm residual RWKV block in the paper's order (Eq. 7), channel mixing first:

        y = x + CM(LN2(x));  z = y + TM(LN1(y))

    A disabled branch is not built at all (no parameters) and acts as the identity; this is how the
    Table IV ablations remove time or channel mixing.
    """

    def __init__(
        self,
        dim: int,
        use_time_mixing: bool = True,
        use_channel_mixing: bool = True,
        channel_hidden_ratio: float = 1.0,
    ):
        super().__init__()
        self.channel_norm = nn.LayerNorm(dim) if use_channel_mixing else None
        self.channel_mixing = ChannelMixing(dim, channel_hidden_ratio) if use_channel_mixing else None
        self.time_norm = nn.LayerNorm(dim) if use_time_mixing else None
        self.time_mixing = TimeMixing(dim) if use_time_mixing else None

    def forward(self, x: Tensor) -> Tensor:
        """x: (B, T, C) -> (B, T, C)."""
        if self.channel_mixing is not None:
            x = x + self.channel_mixing(self.channel_norm(x))
        if self.time_mixing is not None:
            x = x + self.time_mixing(self.time_norm(x))
        return x
