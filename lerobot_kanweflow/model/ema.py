"""Exponential moving average of a network's weights: the update, and the warm-up schedule of its decay.

The policy keeps two: the consistency target theta^- (paper Eq. 17-18, fixed decay) and the EMA it acts
with (DP3/FlowPolicy's `ema_model`, decay on the warm-up schedule); see `policy/weight_averages.py`.
"""

from __future__ import annotations

import torch
from torch import nn


@torch.no_grad()
def update_ema_(target: nn.Module, online: nn.Module, decay: float) -> None:
    """In place: target_param <- decay * target_param + (1 - decay) * online_param; buffers are copied.

    `target` and `online` must have the same parameter and buffer names and shapes (e.g. a deepcopy).
    """
    if not 0.0 <= decay <= 1.0:
        raise ValueError(f"decay: expected a value in [0, 1], got {decay}")
    target_params = dict(target.named_parameters())
    online_params = dict(online.named_parameters())
    if target_params.keys() != online_params.keys():
        raise ValueError("target: parameter names differ from the online module's")
    target_buffers = dict(target.named_buffers())
    online_buffers = dict(online.named_buffers())
    if target_buffers.keys() != online_buffers.keys():
        raise ValueError("target: buffer names differ from the online module's")
    # One multi-tensor call instead of ~300 small ones (the same lerp, applied per tensor).
    names = list(online_params)
    torch._foreach_lerp_(
        [target_params[n] for n in names], [online_params[n].detach() for n in names], 1.0 - decay
    )
    if online_buffers:
        torch._foreach_copy_([target_buffers[n] for n in online_buffers], list(online_buffers.values()))


def warmup_decay(
    updates_done: int,
    update_after_step: int = 0,
    inv_gamma: float = 1.0,
    power: float = 0.75,
    min_decay: float = 0.0,
    max_decay: float = 0.9999,
) -> float:
    """The decay of the next update after `updates_done` earlier ones, on DP3's and FlowPolicy's
    warm-up schedule (diffusers' `EMAModel` with `use_ema_warmup`; their defaults): with
    s = updates_done - update_after_step - 1, 0 for s <= 0, else
    clip(1 - (1 + s / inv_gamma)^-power, min_decay, max_decay). Power 3/4 reaches 0.999 after about
    10k updates.
    """
    step = updates_done - update_after_step - 1
    if step <= 0:
        return 0.0
    return min(max(1.0 - (1.0 + step / inv_gamma) ** -power, min_decay), max_decay)
