"""The policy's optimizer preset: LeRobot's AdamW with the fused kernel, same updates as the loop."""

import torch
from tiny_policy import TINY_POLICY_KWARGS

from lerobot.optim.optimizers import OptimizerConfig

from lerobot_kanweflow import KANWeFlowConfig
from lerobot_kanweflow.optim import FusedAdamWConfig


def test_preset_is_fused_adamw_with_the_paper_hyperparameters():
    preset = KANWeFlowConfig(**TINY_POLICY_KWARGS).get_optimizer_preset()
    assert isinstance(preset, FusedAdamWConfig) and preset.fused
    assert (preset.lr, preset.betas, preset.weight_decay) == (1e-4, (0.95, 0.999), 1e-6)
    # Registered under its own name, so a saved train config (and --resume) finds it again.
    assert OptimizerConfig.get_choice_class("fused_adamw") is FusedAdamWConfig
    optimizer = preset.build([torch.nn.Parameter(torch.zeros(3))])
    assert isinstance(optimizer, torch.optim.AdamW) and optimizer.defaults["fused"]


def test_fused_steps_match_the_per_tensor_loop():
    torch.manual_seed(0)
    params = [torch.randn(5, 7), torch.randn(11)]
    fused = [torch.nn.Parameter(p.clone()) for p in params]
    loop = [torch.nn.Parameter(p.clone()) for p in params]
    config = FusedAdamWConfig(lr=1e-2, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-2)
    fused_opt = config.build(fused)
    loop_opt = torch.optim.AdamW(
        loop, lr=1e-2, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-2, foreach=False
    )
    for _ in range(5):
        grads = [torch.randn_like(p) for p in params]
        for group, opt in ((fused, fused_opt), (loop, loop_opt)):
            for p, g in zip(group, grads, strict=True):
                p.grad = g.clone()
            opt.step()
    for a, b in zip(fused, loop, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)


def test_the_loop_is_one_policy_flag_away():
    preset = KANWeFlowConfig(**TINY_POLICY_KWARGS, optimizer_fused=False).get_optimizer_preset()
    assert not preset.build([torch.nn.Parameter(torch.zeros(3))]).defaults["fused"]
