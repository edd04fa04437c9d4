"""Input checks shared by both UNets (the RWKV-KAN UNet and DP3's ConditionalUnet1D)."""

from __future__ import annotations

from torch import Tensor


def check_horizon(horizon: int, num_stages: int) -> None:
    """Raise ValueError unless `horizon` can be halved `num_stages - 1` times exactly.

    With the default three stages the horizon must be a positive multiple of 4 (4 -> 2 -> 1).
    """
    if num_stages < 1:
        raise ValueError(f"num_stages: expected >= 1, got {num_stages}")
    factor = 2 ** (num_stages - 1)
    if not isinstance(horizon, int) or horizon < 1 or horizon % factor != 0:
        raise ValueError(
            f"horizon: expected a positive multiple of {factor} (halved {num_stages - 1} times by the "
            f"{num_stages}-stage UNet), got {horizon}"
        )


def check_unet_inputs(
    sample: Tensor,
    timestep: Tensor,
    global_cond: Tensor,
    action_dim: int,
    global_cond_dim: int,
    num_stages: int,
) -> None:
    """The forward-signature checks of both UNets (ValueError naming the argument).

    sample (B, T, action_dim) with T a valid horizon, timestep (B,), global_cond (B, global_cond_dim).
    """
    if sample.ndim != 3 or sample.shape[-1] != action_dim:
        raise ValueError(f"sample: expected shape (B, T, {action_dim}), got {tuple(sample.shape)}")
    batch = sample.shape[0]
    if timestep.shape != (batch,):
        raise ValueError(f"timestep: expected shape ({batch},), got {tuple(timestep.shape)}")
    if global_cond.shape != (batch, global_cond_dim):
        raise ValueError(
            f"global_cond: expected shape ({batch}, {global_cond_dim}), got {tuple(global_cond.shape)}"
        )
    check_horizon(sample.shape[1], num_stages)
