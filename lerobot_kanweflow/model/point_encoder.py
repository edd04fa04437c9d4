"""DP3's point-cloud encoder (YanjieZe/3D-Diffusion-Policy, `PointNetEncoderXYZ` with
`use_layernorm=True, final_norm='layernorm'`): a shared per-point MLP 3 (or 6 with colour)
-> 64 -> 128 -> 256 with LayerNorm + ReLU after each layer, max-pool over points, then
Linear(256, out) + LayerNorm. About 59k parameters at out = 64.

Training cost. The max-pool passes gradient only to the point that wins each channel, so at most
F = hidden_dims[-1] of the N points get any gradient. When gradients are needed and N > F, the
per-point MLP therefore runs over the whole cloud without autograd, the winning point of every
channel is picked, and only those F points are run again with autograd; channel c of the result is
taken from the point that won channel c. Value and gradient are those of the plain max-pool (ties,
which have measure zero, send the gradient to one point instead of splitting it). With 1024 points
and F = 256 this cuts the encoder's training FLOPs from 3x to ~1.75x a forward pass and stores no
activations for the full cloud, which matters because the encoder is the largest cost of a
training step on the CPU.

Passes without autograd (the winners above, the consistency target, acting) run the per-point MLP
over a few clouds at a time, so that no activation is larger than `NO_GRAD_CHUNK_ELEMENTS`. A
training batch's whole-batch activation (64 clouds x 1024 points x 256 channels, 64 MB) is above
glibc's largest mmap threshold (32 MB), so every such tensor is fresh memory that the kernel faults
in and zeroes page by page, several times per layer; a chunk of 2 MB comes from the reused heap and
stays in a core's L2 cache from one layer to the next. Each point's features are computed by the
same operations either way.

The winners are `max(dim=1).indices`, which is `argmax(dim=1)` (the first maximal point on a tie)
computed by the CPU's vectorised max kernel: `argmax` over a middle dimension runs element by element.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

# The widest activation of one no-grad chunk, in elements (2 MB in float32).
NO_GRAD_CHUNK_ELEMENTS = 2**19


def winning_points(features: Tensor) -> Tensor:
    """(B, N, F) per-point features -> (B, F): the index of each channel's first maximal point (argmax's)."""
    return features.max(dim=1).indices


class PointCloudEncoder(nn.Module):
    """(B, N, in_channels) -> (B, out_dim); any N >= 1, order of points irrelevant."""

    def __init__(self, in_channels: int = 3, hidden_dims: Sequence[int] = (64, 128, 256), out_dim: int = 64):
        super().__init__()
        if in_channels not in (3, 6):
            raise ValueError(f"pointcloud channels: expected 3 (xyz) or 6 (xyz + rgb), got {in_channels}")
        hidden_dims = list(hidden_dims)
        if not hidden_dims:
            raise ValueError("pointcloud_hidden_dims: expected at least one width")
        self.in_channels = in_channels
        layers: list[nn.Module] = []
        width = in_channels
        for hidden in hidden_dims:
            layers += [nn.Linear(width, hidden), nn.LayerNorm(hidden), nn.ReLU()]
            width = hidden
        self.point_mlp = nn.Sequential(*layers)
        self.widest = max(hidden_dims)  # the largest per-point activation's channels (no-grad chunking)
        self.projection = nn.Sequential(nn.Linear(width, out_dim), nn.LayerNorm(out_dim))

    def pooled_features(self, points: Tensor) -> Tensor:
        """max over points of the per-point MLP: (B, N, in_channels) -> (B, F)."""
        num_points, width = points.shape[1], self.point_mlp[-3].out_features
        needs_grad = torch.is_grad_enabled() and (
            points.requires_grad or any(p.requires_grad for p in self.point_mlp.parameters())
        )
        if not needs_grad:
            return self._reduce_over_points(points, lambda features: features.amax(dim=1))
        if num_points <= width:
            return self.point_mlp(points).amax(dim=1)
        with torch.no_grad():
            # (B, F): index of the max point per channel
            winners = self._reduce_over_points(points, winning_points)
        selected = points.gather(1, winners.unsqueeze(-1).expand(-1, -1, points.shape[-1]))  # (B, F, in)
        # Row c holds all channels of channel c's winner; its own channel c is the max.
        return self.point_mlp(selected).diagonal(dim1=1, dim2=2)  # (B, F)

    def _reduce_over_points(self, points: Tensor, reduce) -> Tensor:
        """`reduce` (B', N, F) -> (B', ...) of the per-point MLP, a few clouds at a time (no autograd).

        points: (B, N, in_channels) -> (B, ...).
        """
        num_clouds, num_points = points.shape[:2]
        clouds_per_chunk = max(1, NO_GRAD_CHUNK_ELEMENTS // (num_points * self.widest))
        # A traced graph (ONNX export, torch.compile) has a symbolic batch size to split by: one piece.
        if torch.compiler.is_compiling() or clouds_per_chunk >= num_clouds:
            return reduce(self.point_mlp(points))
        return torch.cat([reduce(self.point_mlp(chunk)) for chunk in points.split(clouds_per_chunk)])

    def forward(self, points: Tensor) -> Tensor:
        """points: (B, N, in_channels) -> (B, out_dim)."""
        if points.ndim != 3 or points.shape[-1] != self.in_channels:
            raise ValueError(
                f"observation.pointcloud: expected shape (B, N, {self.in_channels}), got {tuple(points.shape)}"
            )
        return self.projection(self.pooled_features(points))
