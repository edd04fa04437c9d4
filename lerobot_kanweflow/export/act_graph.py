"""The act path as one traceable module, in the matrix-product forms ONNX Runtime runs fastest.

`ActGraph(policy)` computes exactly `policy.acting_model.sample_chunk(...)` (encoders,
`num_inference_steps` Euler steps, clip) from positional tensors, the observations in
`policy.observation_keys` order, then the flow's start point and its time, which is what
`torch.export` / ONNX need. It runs on a copy of the network the policy acts with, in which two
batch-1 CPU tricks of the eager model are undone:

- `model.linear.Linear` computes `(W @ x^T)^T` because eager CPU BLAS streams W faster that way at a few
  rows. ONNX Runtime instead pre-packs constant right-hand matrices once at load, which only applies to
  the usual `x @ W^T`; the weight-first form would leave W as an unpacked left operand, several times
  slower per product at one row (docs/speed.md). The copy's layers are plain `nn.Linear`.
- `KANLinear` multiplies `(G, out, K) @ (G, K, N)` for the same reason; the copy multiplies
  activations-first with the spline coefficients `spline_weight * spline_scaler` formed from
  parameters only, so the exporter folds them into one constant.

Both are the same maps (same parameters, same values up to float rounding order).
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn

from lerobot_kanweflow.model.kan import KANLinear, uniform_b_spline_basis
from lerobot_kanweflow.model.linear import Linear


class _ActivationsFirstKANLinear(KANLinear):
    """`KANLinear` as one `x @ W_g^T` per group on [SiLU(x_g), B(x_g)] (see the module docstring).

    W_g = [base_weight_g, spline_weight_g * spline_scaler_g] is formed from parameters only (a constant
    of the exported graph); one 2-D product per group, because ONNX Runtime pre-packs only 2-D weights.
    """

    def forward(self, x: Tensor) -> Tensor:
        """x: (..., groups * in_features) -> (..., groups * out_features)."""
        leading = x.shape[:-1]
        grouped = x.reshape(-1, self.groups, self.in_features)  # (N, G, in)
        bases = uniform_b_spline_basis(
            grouped, self.grid_low, self.grid_step, self.num_bases, self.spline_order, axis=-2
        ).flatten(2)  # (N, G, nb * in), basis-major like the coefficients
        features = torch.cat([self.base_activation(grouped), bases], dim=-1)  # (N, G, K), K = (1 + nb) * in
        weights = torch.cat([self.base_weight, self._scaled_spline_weight()], dim=-1)  # (G, out, K)
        per_group = features.flatten(1).split(features.shape[-1], dim=-1)  # G x (N, K): one Split node
        out = torch.cat([part @ weights[g].t() for g, part in enumerate(per_group)], dim=-1)  # (N, G * out)
        return out.reshape(*leading, self.groups * self.out_features)


def activations_first_copy(model: nn.Module) -> nn.Module:
    """A deep copy of `model` whose `Linear` / `KANLinear` layers compute activations-first."""
    clone = copy.deepcopy(model)
    for module in clone.modules():
        if type(module) is Linear:
            module.__class__ = nn.Linear
        elif type(module) is KANLinear:
            module.__class__ = _ActivationsFirstKANLinear
    return clone


class ActGraph(nn.Module):
    """forward(*observations in `observation_keys` order (B, n_obs, ...), start (B, horizon, A), start_time (B,))
    -> normalised chunk (B, horizon, A), as `KANWeFlowModel.sample_chunk` with the policy's settings.

    start_time: where each row's flow starts, in [0, 1): `time_eps` with `start` pure noise, or a Real-Time
    Chunking start time with `start` a point of the path; the Euler steps cover [start_time, 1]."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.model = activations_first_copy(policy.acting_model).eval()
        self.objective = policy.objective
        self.observation_keys = list(policy.observation_keys)
        self.num_steps = policy.config.inference.num_inference_steps
        self.clip = policy.config.inference.clip_actions

    def forward(self, *inputs: Tensor) -> Tensor:
        *observations, start, start_time = inputs
        named = dict(zip(self.observation_keys, observations, strict=True))
        return self.model.sample_chunk(
            named, start, self.objective, self.num_steps, self.clip, start_time=start_time
        )
