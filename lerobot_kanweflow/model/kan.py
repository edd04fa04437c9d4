"""Kolmogorov-Arnold layers with B-spline edge functions (paper Eq. 9-10), efficient-kan style.

Each edge p -> q carries `phi(x) = base_weight[q, p] * base_activation(x)
+ spline_scaler[q, p] * sum_j spline_weight[q, p, j] B_j(x)`, where B_j are the
`grid_size + spline_order` B-splines of order `spline_order` on a uniform grid over `grid_range`,
extended by `spline_order` knots on each side (the efficient-kan formulation used by U-KAN,
Blealtan/efficient-kan). Outside the extended grid the spline part is zero and only the base branch
remains.

`groups` runs that many independent KAN layers side by side in one batched matrix product: the
input's last axis holds `groups` blocks of `in_features` channels, block g feeds only KAN g. With
`groups=1` this is an ordinary KAN layer. Departures from efficient-kan: the grid is one shared
buffer (no per-feature grid, no `update_grid`), and the spline coefficients start as small uniform
noise directly instead of a least-squares fit of noise.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn


def uniform_extended_grid(grid_size: int, spline_order: int, grid_range: tuple[float, float]) -> Tensor:
    """Knots `lo + h * j` for j = -spline_order .. grid_size + spline_order, h = (hi - lo) / grid_size.

    Returns (grid_size + 2 * spline_order + 1,) float32.
    """
    if grid_size < 1:
        raise ValueError(f"grid_size: expected >= 1, got {grid_size}")
    if spline_order < 0:
        raise ValueError(f"spline_order: expected >= 0, got {spline_order}")
    low, high = float(grid_range[0]), float(grid_range[1])
    if not high > low:
        raise ValueError(f"grid_range: expected (low, high) with high > low, got {grid_range}")
    step = (high - low) / grid_size
    return torch.arange(-spline_order, grid_size + spline_order + 1, dtype=torch.float32) * step + low


def uniform_b_spline_basis(
    x: Tensor, grid_low: float, grid_step: float, num_bases: int, spline_order: int, axis: int = -1
) -> Tensor:
    """All B-splines of order k = `spline_order` on the uniform knots `grid_low + grid_step * j`.

    B_j(x) = beta_k(u - j) with u = (x - grid_low) / grid_step and beta_k the cardinal B-spline,
    supported on [0, k + 1] and symmetric about c = (k + 1) / 2. Instead of the Cox-de Boor
    recursion (about 15 tensor ops per order, which dominated a batch-1 forward pass through
    per-op overhead), it is evaluated in closed form by the truncated-power formula taken on the
    left half of the support:

        beta_k(c + e) = 1/k! * sum_{i < c - |e|} (-1)^i C(k + 1, i) (c - i - |e|)^k,

    at most ceil(c) terms whose magnitudes stay below c^k C(k+1, i), so float32 keeps ~1e-7
    accuracy (the full one-sided sum would cancel terms up to (k + 1)^k). Order 0 is the
    indicator of [0, 1).

    Args:
        x: any shape (...).
        grid_low, grid_step: first knot and knot spacing.
        num_bases: number of B-splines (the knot vector has num_bases + spline_order + 1 knots).
        spline_order: k >= 0.
        axis: where the basis axis goes in the output (as in `x.unsqueeze(axis)`). `KANLinear` uses
            -2 so that the channels stay the innermost, contiguous axis.

    Returns:
        x's shape with an axis of size `num_bases` inserted at `axis`. Inside
        [knot k, knot num_bases) the values sum to 1 along that axis; outside the knots they are 0.
    """
    expanded = ((x - grid_low) / grid_step).unsqueeze(axis)
    dim = axis % expanded.ndim
    index = torch.arange(num_bases, dtype=x.dtype, device=x.device).view(
        -1, *([1] * (expanded.ndim - 1 - dim))
    )
    if spline_order == 0:
        offset = expanded - index
        return ((offset >= 0) & (offset < 1)).to(x.dtype)
    center = (spline_order + 1) / 2
    distance = (expanded - (index + center)).abs()  # |e| of every basis
    bases = (center - distance).clamp_min(0).pow(spline_order)
    for i in range(1, math.ceil(center)):
        term = (center - i - distance).clamp_min(0).pow(spline_order)
        bases = torch.add(bases, term, alpha=(-1) ** i * math.comb(spline_order + 1, i))
    return bases * (1.0 / math.factorial(spline_order))


class KANLinear(nn.Module):
    """One KAN layer (or `groups` independent ones): (..., groups * in_features) -> (..., groups * out_features).

    Parameters, per group: base_weight (out, in), spline_weight (out, in, grid_size + spline_order),
    spline_scaler (out, in); i.e. (grid_size + spline_order + 2) * in * out numbers.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        grid_size: int = 5,
        spline_order: int = 3,
        grid_range: tuple[float, float] = (-1.0, 1.0),
        base_activation: Callable[[], nn.Module] = nn.SiLU,
        groups: int = 1,
        spline_noise_scale: float = 0.1,
    ):
        super().__init__()
        for name, value in (("in_features", in_features), ("out_features", out_features), ("groups", groups)):
            if value < 1:
                raise ValueError(f"{name}: expected >= 1, got {value}")
        self.in_features = in_features
        self.out_features = out_features
        self.groups = groups
        self.spline_order = spline_order
        # The knots, kept in the state dict as a record of the spline's domain; the forward pass
        # uses the equivalent (first knot, spacing) of the uniform grid, as plain floats.
        self.register_buffer("grid", uniform_extended_grid(grid_size, spline_order, grid_range))
        self.grid_step = (float(grid_range[1]) - float(grid_range[0])) / grid_size
        self.grid_low = float(grid_range[0]) - spline_order * self.grid_step
        self.num_bases = num_bases = grid_size + spline_order
        self.base_activation = base_activation()
        self.base_weight = nn.Parameter(torch.empty(groups, out_features, in_features))
        self.spline_weight = nn.Parameter(torch.empty(groups, out_features, in_features, num_bases))
        self.spline_scaler = nn.Parameter(torch.empty(groups, out_features, in_features))
        # efficient-kan: kaiming_uniform_(a=sqrt(5)) on base weight and scaler, i.e. U(+-1/sqrt(fan_in));
        # spline coefficients from noise of amplitude scale_noise / grid_size (scale_noise = 0.1).
        bound = 1.0 / math.sqrt(in_features)
        nn.init.uniform_(self.base_weight, -bound, bound)
        nn.init.uniform_(self.spline_scaler, -bound, bound)
        noise = spline_noise_scale / grid_size
        nn.init.uniform_(self.spline_weight, -noise / 2, noise / 2)
        self._coefficient_cache: tuple[tuple[int, ...], Tensor] | None = None

    def spline_coefficients(self) -> Tensor:
        """spline_weight * spline_scaler laid out as (G, out, nb * in), basis-major like the bases.

        Without autograd (inference, the EMA target) the product is cached until either parameter
        changes (in-place updates bump `_version`): forming it reads and writes as many bytes as the
        spline weights themselves, which at batch 1 is as much as the layer's matrix product.
        """
        if torch.is_grad_enabled():
            self._coefficient_cache = None
            return self._scaled_spline_weight()
        if torch.compiler.is_compiling():
            # A compiled graph cannot guard on the key's data pointers (a graph break per layer); it forms
            # the product inside the graph.
            return self._scaled_spline_weight()
        key = tuple(
            value
            for p in (self.spline_weight, self.spline_scaler)
            for value in (p._version, p.data_ptr(), p.dtype.itemsize, p.device.index or 0)
        )
        if self._coefficient_cache is None or self._coefficient_cache[0] != key:
            self._coefficient_cache = (key, self._scaled_spline_weight())
        return self._coefficient_cache[1]

    def _scaled_spline_weight(self) -> Tensor:
        """(G, out, in, nb) * (G, out, in, 1) -> (G, out, nb * in)."""
        scaled = self.spline_weight * self.spline_scaler.unsqueeze(-1)
        return scaled.transpose(2, 3).reshape(self.groups, self.out_features, -1)

    def forward(self, x: Tensor) -> Tensor:
        """x: (..., groups * in_features) -> (..., groups * out_features)."""
        expected = self.groups * self.in_features
        if x.shape[-1] != expected:
            raise ValueError(f"x: expected last dimension {expected}, got {tuple(x.shape)}")
        leading = x.shape[:-1]
        # Contiguous (G, N, in), so that the bases below come out contiguous too. Both products
        # are weight-first, (G, out, K) @ (G, K, N) with the activations as a transposed view,
        # which CPU BLAS runs faster than activations-first at a few tokens (see `linear`).
        grouped = x.reshape(-1, self.groups, self.in_features).transpose(0, 1).contiguous()
        bases = uniform_b_spline_basis(
            grouped, self.grid_low, self.grid_step, self.num_bases, self.spline_order, axis=-2
        )  # (G, N, nb, in)
        base = torch.bmm(self.base_weight, self.base_activation(grouped).transpose(1, 2))  # (G, out, N)
        out = torch.baddbmm(base, self.spline_coefficients(), bases.flatten(2).transpose(1, 2))
        return out.permute(2, 0, 1).reshape(*leading, self.groups * self.out_features)


class KAN(nn.Module):
    """A stack of KAN layers (paper Eq. 9): widths (n_0, ..., n_K) give K layers n_k -> n_{k+1}.

    With `groups` > 1 every layer is grouped, so the stack is `groups` independent KANs:
    (..., groups * n_0) -> (..., groups * n_K).
    """

    def __init__(
        self,
        widths: Sequence[int],
        grid_size: int = 5,
        spline_order: int = 3,
        grid_range: tuple[float, float] = (-1.0, 1.0),
        base_activation: Callable[[], nn.Module] = nn.SiLU,
        groups: int = 1,
    ):
        super().__init__()
        widths = list(widths)
        if len(widths) < 2:
            raise ValueError(f"widths: expected at least (in, out), got {widths}")
        self.layers = nn.Sequential(
            *(
                KANLinear(n_in, n_out, grid_size, spline_order, grid_range, base_activation, groups=groups)
                for n_in, n_out in zip(widths[:-1], widths[1:], strict=True)
            )
        )

    def forward(self, x: Tensor) -> Tensor:
        """x: (..., groups * widths[0]) -> (..., groups * widths[-1])."""
        return self.layers(x)
