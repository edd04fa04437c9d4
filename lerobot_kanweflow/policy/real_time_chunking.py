"""Where the flow of a Real-Time Chunking chunk starts (`lerobot-rollout --inference.type=rtc`).

LeRobot's RTC engine passes the previous chunk's not yet executed actions (`prev_chunk_left_over`).
The new chunk's flow starts from them, partially noised as training noises expert chunks (Eq. 15),
at `inference.rtc_start_time`; the network was trained to decode any a_t in one step,
a_t + (1 - t) v(a_t, t) ~ a_1 (ACR, and the last segment's consistency loss), so the chunk is a
sample for the new observation that stays close to the previous plan.
"""

from __future__ import annotations

import torch
from torch import Tensor


def leftover_prefix(
    prev_chunk_left_over: Tensor | None, batch_size: int, action_dim: int, like: Tensor
) -> Tensor | None:
    """`prev_chunk_left_over` (K, A) or (B, K, A) as (B, K', A) on `like`'s device and dtype, without the
    engine's padding rows, or None when there is no leftover action."""
    if prev_chunk_left_over is None:
        return None
    prefix = prev_chunk_left_over
    if prefix.ndim == 2:
        prefix = prefix.unsqueeze(0).expand(batch_size, -1, -1)
    if prefix.ndim != 3 or prefix.shape[0] != batch_size or prefix.shape[2] != action_dim:
        raise ValueError(
            f"`prev_chunk_left_over` must have shape (K, {action_dim}) or ({batch_size}, K, {action_dim}), "
            f"got {tuple(prev_chunk_left_over.shape)}."
        )
    # LeRobot's RTC engine right-pads the leftover with all-zero rows up to its execution horizon
    # (`_normalize_prev_actions_length`). A network output is exactly 0.0 in every action dimension
    # with probability zero, so trailing all-zero rows are padding, not actions.
    is_action = (prefix != 0).any(dim=2).any(dim=0)
    if not is_action.any():
        return None
    length = int(is_action.nonzero().max()) + 1
    return prefix[:, :length].to(device=like.device, dtype=like.dtype)


def flow_start(
    noise: Tensor, prefix: Tensor | None, window_start: int, start_time: float
) -> tuple[Tensor, float | None]:
    """Where the flow starts: `noise` itself (at t = eps, returned as None), or the path point at `start_time`.

    The leftover `prefix` (B, K, A) fills the executed window from its first step (`window_start`) on;
    steps before the window take its first action, steps past its end its last one. That guess is noised:
    a_t0 = (1 - t0) noise + t0 guess. noise: (B, horizon, A) -> ((B, horizon, A), t0 or None).
    """
    if prefix is None:
        return noise, None
    steps = torch.arange(noise.shape[1], device=noise.device) - window_start
    guess = prefix[:, steps.clamp(0, prefix.shape[1] - 1)]
    return (1.0 - start_time) * noise + start_time * guess, start_time
