"""The RWKV-KAN UNet: KAN-We-Flow's velocity network over an action chunk (paper Section III-B).

Layout (three stages, horizon T -> T/2 -> T/4 and back, e.g. 4 -> 2 -> 1 -> 2 -> 4):

    encoder stage s (s = 0, 1, 2): `blocks_per_stage` RWKV-KAN blocks at width down_dims[s];
        stages 0 and 1 keep their output as a skip, then a kernel-2 stride-2 convolution halves T
        and maps down_dims[s] -> down_dims[s+1].
    decoder stage s (s = 1, 0): a kernel-2 stride-2 transposed convolution doubles T and maps
        down_dims[s+1] -> down_dims[s], the skip is concatenated (2 * down_dims[s] channels) and
        `blocks_per_stage` blocks run at down_dims[s] (the first one projects the concatenation).
    head: LayerNorm + Linear(down_dims[0], action_dim).

Every block is FiLM-conditioned on [TimestepEncoder(t), global_cond] (DP3's condition vector). The
non-overlapping kernel-2 samplers split / merge neighbouring steps exactly, so any multiple of 4
works; DP3's overlapping kernel-3 / kernel-4 samplers cost more weights for no benefit at T = 4.

Widths. The paper gives only the total, 33.6M parameters (86.8% fewer than DP3's 255.1M), with
the DP3 encoders (~64k parameters) and a Meta-World input (global_cond_dim 256). A default block
of width C costs about 10 C^2 + 2 C (time_embed_dim + global_cond_dim) parameters (time mixing 4 C^2,
channel mixing 3 C^2, GroupKAN 2.5 C^2, CAM 0.5 C^2, FiLM). Two blocks per stage (the paper's
stages "stack" blocks) at half of DP3's widths, (256, 512, 1024), give 41.56M; keeping the first two
widths and narrowing only the bottleneck, where a single step remains at T = 4, to 832 gives 33.74M
(+0.4%; printed by `tests/model/test_rwkv_kan_unet.py`); 768 would give 31.46M.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from lerobot_kanweflow.model.group_kan import CalibrationKind, build_calibration
from lerobot_kanweflow.model.linear import Linear
from lerobot_kanweflow.model.rwkv_kan_block import MixerKind, RWKVKANBlock, build_mixer
from lerobot_kanweflow.model.time_embedding import TimestepEncoder
from lerobot_kanweflow.model.unet_inputs import check_unet_inputs


class _TemporalResample(nn.Module):
    """Halve or double the horizon by merging / splitting neighbouring steps.

    Downsampling is a kernel-2 stride-2 Conv1d, upsampling a kernel-2 stride-2 ConvTranspose1d,
    written as a reshape plus one Linear because that is the same map and, at batch 1 on a CPU,
    several times faster than PyTorch's generic convolution path.
    (B, T, C_in) -> (B, T / 2 or 2 T, C_out).
    """

    def __init__(self, in_dim: int, out_dim: int, upsample: bool):
        super().__init__()
        self.upsample = upsample
        self.out_dim = out_dim
        self.linear = Linear(in_dim, 2 * out_dim) if upsample else Linear(2 * in_dim, out_dim)

    def forward(self, x: Tensor) -> Tensor:
        """x: (B, T, C_in) -> (B, T', C_out)."""
        batch, horizon, _ = x.shape
        if self.upsample:
            return self.linear(x).reshape(batch, 2 * horizon, self.out_dim)
        return self.linear(x.reshape(batch, horizon // 2, -1))


class RWKVKANUNet(nn.Module):
    """Velocity field v(a_t, t | condition) over an action chunk.

    forward(sample (B, T, action_dim), timestep (B,) in [0, 1], global_cond (B, global_cond_dim))
    -> (B, T, action_dim). T must be a multiple of 2 ** (len(down_dims) - 1).

    Args (all keyword-friendly; defaults are the paper's model, see the module docstring):
        down_dims: width of each stage.
        blocks_per_stage: RWKV-KAN blocks in every encoder and decoder stage.
        time_embed_dim, time_scale: flow-time embedding (DP3 / FlowPolicy: 128 and 99).
        mixer: "rwkv" (paper), "conv" or "attention" (Table V).
        use_time_mixing, use_channel_mixing, channel_hidden_ratio: RWKV ablation switches (Table IV)
            and the channel-mixing hidden width (paper: C).
        attention_heads: heads of the "attention" mixer.
        calibration: "group_kan" (paper), "kan", "mlp" or "none" (Tables IV-V).
        kan_groups, kan_grid_size, kan_spline_order, kan_hidden_ratio, kan_layers: GroupKAN
            (G = 4, efficient-kan grid 5 / order 3, one C/G -> C/G layer per group).
        affinity_reduction: CAM bottleneck C -> C / affinity_reduction.
        drop_path: stochastic-depth rate of every calibration branch.
    """

    def __init__(
        self,
        action_dim: int,
        global_cond_dim: int,
        down_dims: Sequence[int] = (256, 512, 832),
        blocks_per_stage: int = 2,
        time_embed_dim: int = 128,
        time_scale: float = 99.0,
        mixer: MixerKind = "rwkv",
        use_time_mixing: bool = True,
        use_channel_mixing: bool = True,
        channel_hidden_ratio: float = 1.0,
        attention_heads: int = 8,
        calibration: CalibrationKind = "group_kan",
        kan_groups: int = 4,
        kan_grid_size: int = 5,
        kan_spline_order: int = 3,
        kan_hidden_ratio: float = 1.0,
        kan_layers: int = 1,
        affinity_reduction: int = 4,
        drop_path: float = 0.0,
    ):
        super().__init__()
        down_dims = list(down_dims)
        if action_dim < 1:
            raise ValueError(f"action_dim: expected >= 1, got {action_dim}")
        if global_cond_dim < 0:
            raise ValueError(f"global_cond_dim: expected >= 0, got {global_cond_dim}")
        if len(down_dims) < 1 or min(down_dims) < 1:
            raise ValueError(f"down_dims: expected one or more positive widths, got {down_dims}")
        if blocks_per_stage < 1:
            raise ValueError(f"blocks_per_stage: expected >= 1, got {blocks_per_stage}")
        self.action_dim = action_dim
        self.global_cond_dim = global_cond_dim
        self.num_stages = len(down_dims)
        self.time_encoder = TimestepEncoder(time_embed_dim, time_scale)
        cond_dim = time_embed_dim + global_cond_dim

        def stage(in_dim: int, dim: int) -> nn.ModuleList:
            blocks = []
            for index in range(blocks_per_stage):
                block_mixer = build_mixer(
                    mixer, dim, use_time_mixing, use_channel_mixing, channel_hidden_ratio, attention_heads
                )
                block_calibration = build_calibration(
                    calibration,
                    dim,
                    groups=kan_groups,
                    grid_size=kan_grid_size,
                    spline_order=kan_spline_order,
                    affinity_reduction=affinity_reduction,
                    drop_path=drop_path,
                    hidden_ratio=kan_hidden_ratio,
                    num_layers=kan_layers,
                )
                blocks.append(
                    RWKVKANBlock(in_dim if index == 0 else dim, dim, cond_dim, block_mixer, block_calibration)
                )
            return nn.ModuleList(blocks)

        self.encoder = nn.ModuleList(
            stage(action_dim if s == 0 else dim, dim) for s, dim in enumerate(down_dims)
        )
        self.downsamplers = nn.ModuleList(
            _TemporalResample(down_dims[s], down_dims[s + 1], upsample=False)
            for s in range(self.num_stages - 1)
        )
        # Decoder stages run from the second-deepest resolution back to the input one.
        decoder_levels = list(reversed(range(self.num_stages - 1)))
        self.upsamplers = nn.ModuleList(
            _TemporalResample(down_dims[s + 1], down_dims[s], upsample=True) for s in decoder_levels
        )
        self.decoder = nn.ModuleList(stage(2 * down_dims[s], down_dims[s]) for s in decoder_levels)
        self.head = nn.Sequential(nn.LayerNorm(down_dims[0]), Linear(down_dims[0], action_dim))

    def forward(self, sample: Tensor, timestep: Tensor, global_cond: Tensor) -> Tensor:
        """sample: (B, T, action_dim), timestep: (B,), global_cond: (B, global_cond_dim) -> (B, T, action_dim)."""
        check_unet_inputs(
            sample, timestep, global_cond, self.action_dim, self.global_cond_dim, self.num_stages
        )
        cond = torch.cat([self.time_encoder(timestep).to(global_cond.dtype), global_cond], dim=-1)
        x = sample
        skips = []
        for s, blocks in enumerate(self.encoder):
            for block in blocks:
                x = block(x, cond)
            if s < self.num_stages - 1:
                skips.append(x)
                x = self.downsamplers[s](x)
        for upsample, blocks in zip(self.upsamplers, self.decoder, strict=True):
            x = torch.cat([upsample(x), skips.pop()], dim=-1)
            for block in blocks:
                x = block(x, cond)
        return self.head(x)
