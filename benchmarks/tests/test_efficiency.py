"""The efficiency part (Tables II/III) on tiny arms: parameters, FLOPs and latency statistics."""

from dataclasses import replace

import pytest
import torch
from torch import nn

from benchmarks.arms import ARMS
from benchmarks.paper.efficiency import (
    MIN_CALLS,
    build_policy,
    chunk_fn,
    count_flops,
    efficiency_table,
    timed_latency,
)
from benchmarks.widths import TINY_WIDTHS
from lerobot_kanweflow.configuration_kanweflow import InferenceConfig


def test_flops_of_a_linear_layer_by_hand():
    layer = nn.Linear(10, 20)
    x = torch.randn(3, 10)
    # 3 x 20 outputs, each 10 multiply-adds = 2 FLOPs each: 2 * 3 * 10 * 20.
    assert count_flops(lambda: layer(x)) == 1200


def test_every_network_evaluation_of_a_chunk_is_counted():
    flops = {}
    for steps in (1, 2, 3):
        arm = replace(ARMS["kanweflow"], overrides={"inference": InferenceConfig(num_inference_steps=steps)})
        policy = build_policy(arm, TINY_WIDTHS)
        flops[steps] = count_flops(chunk_fn(policy, "cpu"))
    # Each extra Euler step costs one more velocity-network evaluation, the same amount each time.
    assert flops[2] - flops[1] == flops[3] - flops[2] > 0


def test_tiny_arms_table():
    table = efficiency_table([ARMS["kanweflow"]], TINY_WIDTHS, calls=MIN_CALLS, warmup=1, budget_s=5.0)
    assert table["devices"][0] == "cpu"
    assert len(table["load_average_1min"]) == 2
    ours = table["arms"]["kanweflow"]
    # Parameters are the network used at inference: the policy's EMA target copy is not counted.
    policy = build_policy(ARMS["kanweflow"], TINY_WIDTHS)
    assert ours["params"] == sum(p.numel() for p in policy.model.parameters())
    assert ours["weights_mb"] == pytest.approx(ours["params"] * 4 / 2**20)
    assert ours["network_evaluations_per_chunk"] == 1
    lat = ours["latency"]["cpu"]
    assert lat["calls"] == MIN_CALLS and lat["core_share"] > 0
    assert lat["min_ms"] <= lat["p10_ms"] <= lat["median_ms"] <= lat["p90_ms"]


def test_slow_functions_get_fewer_calls_but_at_least_the_minimum():
    import time

    out = timed_latency(lambda: time.sleep(0.01), calls=1000, warmup=5, budget_s=0.05)
    assert out["calls"] == MIN_CALLS
    assert out["median_ms"] >= 10.0
