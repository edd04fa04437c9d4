"""GroupKAN channel calibration (paper Eq. 11-14) and its Table V replacements.

Every variant has the paper's residual form `X + DropPath(LN(A * Y))` on (B, T, C) inputs:

- "group_kan": Y = concat_g KAN_g(X_g) over G channel groups (each KAN shared over time, all G run
  in one batched product), A = CAM(X) = sigmoid(W2 SiLU(W1 mean_t X)) (Eq. 13).
- "kan": one KAN over all C channels, no CAM (A = 1): the "r/w KAN" row of Table V.
- "mlp": a two-layer SiLU MLP over all C channels, no CAM: the "r/w MLP" row.
- "none": the identity (no calibration).

Width inside each group: a KAN with `num_layers` layers whose hidden width is
`round(hidden_ratio * C / G)`. The default, one layer C/G -> C/G, is the smallest KAN that matches
Eq. 11 (Y_g has C/G channels) and keeps the network near the paper's 33.6M parameters (see
`rwkv_kan_unet`); a KANLinear costs (grid_size + spline_order + 2) = 10 numbers per edge, so one
grouped layer costs 10 C^2 / G.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

from lerobot_kanweflow.model.kan import KAN
from lerobot_kanweflow.model.linear import Linear

CalibrationKind = Literal["group_kan", "kan", "mlp", "none"]
CALIBRATION_KINDS: tuple[str, ...] = ("group_kan", "kan", "mlp", "none")


class DropPath(nn.Module):
    """Stochastic depth: during training, zero the branch for a random subset of samples and rescale
    the rest by 1 / (1 - rate) (timm's `drop_path`). The identity in eval mode or with rate 0."""

    def __init__(self, rate: float = 0.0):
        super().__init__()
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"drop_path: expected a rate in [0, 1), got {rate}")
        self.rate = rate

    def forward(self, x: Tensor) -> Tensor:
        """x: (B, ...) -> (B, ...)."""
        if not self.training or self.rate == 0.0:
            return x
        keep = 1.0 - self.rate
        mask = torch.empty((x.shape[0],) + (1,) * (x.ndim - 1), device=x.device, dtype=x.dtype)
        return x * mask.bernoulli_(keep) / keep


class ChannelAffinityModulation(nn.Module):
    """CAM (Eq. 13): a per-sample channel gate from the time-averaged input.

    (B, T, C) -> (B, 1, C) in (0, 1), broadcast over time by the caller.
    """

    def __init__(self, dim: int, reduction: int = 4):
        super().__init__()
        if reduction < 1 or dim // reduction < 1:
            raise ValueError(
                f"channel_affinity_reduction: expected 1 <= reduction <= dim={dim}, got {reduction}"
            )
        self.squeeze = Linear(dim, dim // reduction)
        self.activation = nn.SiLU()
        self.expand = Linear(dim // reduction, dim)

    def forward(self, x: Tensor) -> Tensor:
        """x: (B, T, C) -> (B, 1, C)."""
        pooled = x.mean(dim=1, keepdim=True)
        return torch.sigmoid(self.expand(self.activation(self.squeeze(pooled))))


class ResidualCalibration(nn.Module):
    """`X + DropPath(LN(A * transform(X)))` with A from CAM, or A = 1 without it (Eq. 14).

    `transform` maps (B, T, C) -> (B, T, C) token-wise.
    """

    def __init__(
        self, dim: int, transform: nn.Module, affinity_reduction: int | None, drop_path: float = 0.0
    ):
        super().__init__()
        self.transform = transform
        self.cam = (
            ChannelAffinityModulation(dim, affinity_reduction) if affinity_reduction is not None else None
        )
        self.norm = nn.LayerNorm(dim)
        self.drop_path = DropPath(drop_path)

    def forward(self, x: Tensor) -> Tensor:
        """x: (B, T, C) -> (B, T, C)."""
        y = self.transform(x)
        if self.cam is not None:
            y = self.cam(x) * y
        return x + self.drop_path(self.norm(y))


class GroupKAN(ResidualCalibration):
    """GroupKAN (Eq. 11-14): G independent KANs over channel groups, CAM gate, residual LN output.

    Args:
        dim: channel count C, divisible by `groups`.
        groups: G (the paper uses 4).
        grid_size, spline_order: B-spline grid of every KAN layer (efficient-kan defaults 5 and 3).
        affinity_reduction: W1 maps C -> C / affinity_reduction (squeeze-and-excitation's usual 4);
            None removes CAM.
        drop_path: stochastic-depth rate on the calibration branch.
        hidden_ratio: hidden width of each group's KAN relative to C / G.
        num_layers: KAN layers per group (1: C/G -> C/G directly).
    """

    def __init__(
        self,
        dim: int,
        groups: int = 4,
        grid_size: int = 5,
        spline_order: int = 3,
        affinity_reduction: int | None = 4,
        drop_path: float = 0.0,
        hidden_ratio: float = 1.0,
        num_layers: int = 1,
    ):
        if groups < 1 or dim % groups != 0:
            raise ValueError(f"groups: expected a divisor of dim={dim}, got {groups}")
        if num_layers < 1:
            raise ValueError(f"num_layers: expected >= 1, got {num_layers}")
        group_dim = dim // groups
        hidden = max(1, int(round(hidden_ratio * group_dim)))
        widths = [group_dim] + [hidden] * (num_layers - 1) + [group_dim]
        kan = KAN(widths, grid_size=grid_size, spline_order=spline_order, groups=groups)
        super().__init__(dim, kan, affinity_reduction, drop_path)
        self.groups = groups


class MLPCalibration(ResidualCalibration):
    """The "r/w MLP" ablation: `X + DropPath(LN(W2 SiLU(W1 X)))`, hidden width hidden_ratio * C."""

    def __init__(self, dim: int, hidden_ratio: float = 1.0, drop_path: float = 0.0):
        hidden = max(1, int(round(hidden_ratio * dim)))
        mlp = nn.Sequential(Linear(dim, hidden), nn.SiLU(), Linear(hidden, dim))
        super().__init__(dim, mlp, affinity_reduction=None, drop_path=drop_path)


def build_calibration(
    kind: CalibrationKind,
    dim: int,
    groups: int = 4,
    grid_size: int = 5,
    spline_order: int = 3,
    affinity_reduction: int = 4,
    drop_path: float = 0.0,
    hidden_ratio: float = 1.0,
    num_layers: int = 1,
) -> nn.Module:
    """The calibration module named by `kind` (see the module docstring); (B, T, C) -> (B, T, C)."""
    if kind == "group_kan":
        return GroupKAN(
            dim, groups, grid_size, spline_order, affinity_reduction, drop_path, hidden_ratio, num_layers
        )
    if kind == "kan":
        return GroupKAN(dim, 1, grid_size, spline_order, None, drop_path, hidden_ratio, num_layers)
    if kind == "mlp":
        return MLPCalibration(dim, hidden_ratio, drop_path)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"calibration: expected one of {CALIBRATION_KINDS}, got {kind!r}")
