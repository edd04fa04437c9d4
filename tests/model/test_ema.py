"""update_ema_ against the closed-form lerp."""

import copy

import pytest
import torch
from torch import nn

from lerobot_kanweflow.model.ema import update_ema_


def test_parameters_lerp_and_buffers_copy():
    online = nn.BatchNorm1d(3)
    target = copy.deepcopy(online)
    with torch.no_grad():
        online.weight.fill_(2.0)
        target.weight.fill_(1.0)
        online.running_mean.fill_(5.0)
    update_ema_(target, online, decay=0.95)
    torch.testing.assert_close(target.weight, torch.full((3,), 0.95 * 1.0 + 0.05 * 2.0))
    torch.testing.assert_close(target.running_mean, torch.full((3,), 5.0))


def test_the_update_is_outside_autograd():
    """A target whose parameters still require grad (a plain deepcopy) is updated in place without error
    (an in-place op on such a leaf raises under autograd) and records no graph back to the online weights."""
    online = nn.Linear(3, 2)
    target = copy.deepcopy(online)
    with torch.no_grad():
        online.weight.add_(1.0)
    update_ema_(target, online, decay=0.5)
    assert target.weight.requires_grad and target.weight.is_leaf and target.weight.grad_fn is None
    online.weight.sum().backward()
    assert target.weight.grad is None


def test_mismatched_modules_and_decay_are_rejected():
    with pytest.raises(ValueError, match="target"):
        update_ema_(nn.Linear(2, 2, bias=False), nn.Linear(2, 2), 0.9)
    with pytest.raises(ValueError, match="decay"):
        update_ema_(nn.Linear(2, 2), nn.Linear(2, 2), 1.5)
