"""DP3 / FlowPolicy's `ConditionalUnet1D`, the control arm (YanjieZe/3D-Diffusion-Policy,
`diffusion_policy_3d/model/diffusion/conditional_unet1d.py` with `condition_type='film'`).

Structure as upstream:
- ConditionalResidualBlock: Conv1dBlock(in, out) -> FiLM(`scale * h + shift`, Mish + Linear from
  [time emb, global cond]) -> Conv1dBlock(out, out), plus a 1x1-conv residual when widths differ.
  Conv1dBlock = Conv1d(kernel, 'same' padding) -> GroupNorm(n_groups) -> Mish.
- Down stages (two residual blocks each) at down_dims, with a Conv1d(3, stride 2, pad 1) between
  stages; two mid blocks at the last width; len(down_dims) - 1 up stages that concatenate the skip of
  the matching resolution, two blocks each, ConvTranspose1d(4, stride 2, pad 1); final Conv1dBlock
  + 1x1 Conv1d to the action dimension.
- Upstream appends the skip of every down stage but only pops len(down_dims) - 1 of them, so the
  first (full-resolution) skip is never used; the up stages here consume the same skips.
With down_dims (512, 1024, 2048), kernel 5, n_groups 8, time_embed_dim 128 and global_cond_dim 256
this is DP3's ~255M-parameter network. Horizon 4 runs 4 -> 2 -> 1 -> 2 -> 4.
Only the interface differs: channel-last (B, T, A) in and out, flow time t in [0, 1] scaled by
`time_scale` (FlowPolicy's 99) before the sinusoidal embedding.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from lerobot_kanweflow.model.film import FiLM
from lerobot_kanweflow.model.time_embedding import TimestepEncoder
from lerobot_kanweflow.model.unet_inputs import check_unet_inputs


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish; (B, C_in, T) -> (B, C_out, T)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int = 8):
        super().__init__(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )


class ConditionalResidualBlock1D(nn.Module):
    """(B, C_in, T), (B, cond_dim) -> (B, C_out, T)."""

    def __init__(self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.conv_in = Conv1dBlock(in_channels, out_channels, kernel_size, n_groups)
        self.film = FiLM(cond_dim, out_channels, scale_offset=0.0)
        self.conv_out = Conv1dBlock(out_channels, out_channels, kernel_size, n_groups)
        self.residual = (
            nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()
        )

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        """x: (B, C_in, T), cond: (B, cond_dim) -> (B, C_out, T)."""
        h = self.film(self.conv_in(x).transpose(1, 2), cond).transpose(1, 2)
        return self.conv_out(h) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """forward(sample (B, T, action_dim), timestep (B,) in [0, 1], global_cond (B, global_cond_dim)) -> (B, T, action_dim)."""

    def __init__(
        self,
        action_dim: int,
        global_cond_dim: int,
        down_dims: Sequence[int] = (512, 1024, 2048),
        kernel_size: int = 5,
        n_groups: int = 8,
        time_embed_dim: int = 128,
        time_scale: float = 99.0,
    ):
        super().__init__()
        down_dims = list(down_dims)
        if len(down_dims) < 1 or any(d % n_groups for d in down_dims):
            raise ValueError(f"down_dims: expected widths divisible by n_groups={n_groups}, got {down_dims}")
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"kernel_size: expected an odd positive size, got {kernel_size}")
        self.action_dim = action_dim
        self.global_cond_dim = global_cond_dim
        self.num_stages = len(down_dims)
        self.time_encoder = TimestepEncoder(time_embed_dim, time_scale)
        cond_dim = time_embed_dim + global_cond_dim

        def block(c_in: int, c_out: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(c_in, c_out, cond_dim, kernel_size, n_groups)

        widths = [action_dim] + down_dims
        pairs = list(zip(widths[:-1], widths[1:], strict=True))
        self.down_blocks = nn.ModuleList(
            nn.ModuleList([block(c_in, c_out), block(c_out, c_out)]) for c_in, c_out in pairs
        )
        self.downsamplers = nn.ModuleList(
            nn.Conv1d(c_out, c_out, 3, stride=2, padding=1) for _, c_out in pairs[:-1]
        )
        self.mid_blocks = nn.ModuleList(
            [block(down_dims[-1], down_dims[-1]), block(down_dims[-1], down_dims[-1])]
        )
        up_pairs = list(reversed(pairs[1:]))
        self.up_blocks = nn.ModuleList(
            nn.ModuleList([block(2 * c_out, c_in), block(c_in, c_in)]) for c_in, c_out in up_pairs
        )
        self.upsamplers = nn.ModuleList(
            nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1) for c_in, _ in up_pairs
        )
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], action_dim, 1),
        )

    def forward(self, sample: Tensor, timestep: Tensor, global_cond: Tensor) -> Tensor:
        """sample: (B, T, action_dim), timestep: (B,), global_cond: (B, global_cond_dim) -> (B, T, action_dim)."""
        check_unet_inputs(
            sample, timestep, global_cond, self.action_dim, self.global_cond_dim, self.num_stages
        )
        cond = torch.cat([self.time_encoder(timestep).to(global_cond.dtype), global_cond], dim=-1)
        x = sample.transpose(1, 2)  # (B, A, T)
        skips = []
        for s, (first, second) in enumerate(self.down_blocks):
            x = second(first(x, cond), cond)
            skips.append(x)
            if s < self.num_stages - 1:
                x = self.downsamplers[s](x)
        for mid in self.mid_blocks:
            x = mid(x, cond)
        for (first, second), upsample in zip(self.up_blocks, self.upsamplers, strict=True):
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(second(first(x, cond), cond))
        return self.final(x).transpose(1, 2)
