"""The policy's two weight averages: the consistency target theta^- and the acting EMA.

Both are copies of the online network that move towards it after every optimizer step (`update`)
and are never trained (no gradients, always in eval mode):
- theta^- (`target`, paper Eq. 17-18): decay `consistency_target_decay`, fixed. Its velocity at (a_r, r) is
  the regression target of consistency training (`target_velocity`). None with
  `consistency_target="online"` (FlowPolicy's: the online network is its own target).
- the acting EMA (`ema`, DP3/FlowPolicy's `ema_model`): the warm-up schedule of
  `--policy.acting_ema.*` over its update count. The policy acts with it and saves it. None with
  `acting_ema.enable=false`.

They are stored on the policy, as the submodules `target_model` and `ema_model` and the buffer
`ema_updates` (the acting EMA's update count), so that `.to()`, DDP and `state_dict()` see them
under the names of the checkpoint layout (`policy/checkpoint.py`); this object reads them from
there (`.to()` replaces buffers).

With `no_grad_thread` on a CPU their work runs on the no-grad thread (`policy/no_grad_thread.py`)
beside the caller's: theta^-'s pass beside the online pass, theta^-'s update beside the acting EMA's.
That work never outlives the call that started it: `update()` returns with both averages moved, and
`target_velocity`'s block exits with the target's pass done. So between the policy's calls the
weights are settled, and whatever reads them (acting, saving, `state_dict()`, LeRobot's
`--ema.enable` reading `policy.parameters()` right after `update()`) reads what the same calls on
one thread leave.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from concurrent.futures import Future
from contextlib import contextmanager

import torch
from torch import Tensor, nn

from ..model.ema import update_ema_, warmup_decay
from .checkpoint import EMA_UPDATES_KEY
from .no_grad_thread import beside


def frozen_copy(model: nn.Module) -> nn.Module:
    """A copy of `model` that no gradient reaches, in eval mode."""
    return copy.deepcopy(model).requires_grad_(False).eval()


class WeightAverages:
    """theta^- and the acting EMA of `policy.model` (see the module docstring).

    policy: the module the averages are registered on; `config`: its `KANWeFlowConfig`, read at
    each call (`consistency_target_decay`, `acting_ema`, `no_grad_thread`).
    """

    def __init__(self, policy: nn.Module, config):
        self._policy = policy
        self._config = config
        policy.target_model = frozen_copy(policy.model) if config.consistency_target == "ema" else None
        policy.ema_model = frozen_copy(policy.model) if config.acting_ema.enable else None
        if policy.ema_model is not None:
            policy.register_buffer(EMA_UPDATES_KEY, torch.zeros((), dtype=torch.long))

    @property
    def target(self) -> nn.Module | None:
        return self._policy.target_model

    @property
    def ema(self) -> nn.Module | None:
        return self._policy.ema_model

    def modules(self) -> tuple[nn.Module, ...]:
        return tuple(average for average in (self.target, self.ema) if average is not None)

    def _on_thread(self, device: torch.device) -> bool:
        return self._config.no_grad_thread and device.type == "cpu"

    @torch.no_grad()
    def update(self) -> None:
        """Move both averages one step towards the online weights; returns once both have moved."""
        online, target, ema = self._policy.model, self.target, self.ema
        device = next(online.parameters()).device
        if target is None:
            self._update_ema(online, ema)
            return
        decay = self._config.consistency_target_decay
        with beside(update_ema_, target, online, decay, on_thread=self._on_thread(device)) as target_moved:
            self._update_ema(online, ema)
        target_moved.result()

    def _update_ema(self, online: nn.Module, ema: nn.Module | None) -> None:
        if ema is None:
            return
        updates = getattr(self._policy, EMA_UPDATES_KEY)
        schedule = self._config.acting_ema
        decay = warmup_decay(
            int(updates),
            update_after_step=schedule.update_after_step,
            inv_gamma=schedule.inv_gamma,
            power=schedule.power,
            min_decay=schedule.min_decay,
            max_decay=schedule.max_decay,
        )
        update_ema_(ema, online, decay)
        updates += 1

    @contextmanager
    def target_velocity(
        self, observations: dict[str, Tensor], actions: Tensor, time: Tensor
    ) -> Iterator[Future]:
        """theta^-'s velocity v^target(a_r, r | obs) without autograd, beside the caller's block (the
        online pass); yields its Future, done when the block exits. actions (B, T, A), time (B,) ->
        (B, T, A)."""
        target = self.target
        if target is None:
            raise ValueError("target_velocity: consistency_target='online' keeps no target network.")

        def velocity() -> Tensor:
            return target.velocity(actions, time, target.encode(observations))

        with beside(velocity, on_thread=self._on_thread(actions.device)) as pending:
            yield pending
