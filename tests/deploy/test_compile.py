"""The compile hook: the one-step act path traces as one graph; `compile_model` compiles it (fullgraph)."""

import pytest
import torch
from tiny_policy import TINY_POLICY_KWARGS

from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_kanweflow import KANWeFlowConfig, KANWeFlowPolicy
from lerobot_kanweflow.configuration_kanweflow import InferenceConfig

STATE, POINTS, ACTION_DIM, IMAGE = 9, 64, 4, 32


def make_policy(**overrides) -> KANWeFlowPolicy:
    torch.manual_seed(0)
    config = KANWeFlowConfig(**{**TINY_POLICY_KWARGS, "image_resize_shape": (IMAGE, IMAGE), **overrides})
    config.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE,)),
        "observation.pointcloud": PolicyFeature(FeatureType.STATE, (POINTS, 3)),
        "observation.images.corner2": PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE)),
    }
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    return KANWeFlowPolicy(config).eval()


def window(batch: int = 1, n_obs: int = 2) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        "observation.state": torch.rand(batch, n_obs, STATE, generator=g) * 2 - 1,
        "observation.pointcloud": torch.rand(batch, n_obs, POINTS, 3, generator=g) * 2 - 1,
        "observation.images.corner2": torch.rand(batch, n_obs, 3, IMAGE, IMAGE, generator=g),
    }


@pytest.mark.parametrize("start_time", [None, 0.5], ids=["from-noise", "rtc"])
def test_the_act_path_traces_without_graph_breaks(start_time):
    policy = make_policy()
    start = torch.randn(1, policy.config.horizon, ACTION_DIM)
    with torch.no_grad():
        policy.chunk_backend(window(), start, start_time)  # eager first: what a running policy has cached
        explanation = torch._dynamo.explain(policy.chunk_backend.compute)(window(), start, start_time)
    assert explanation.graph_break_count == 0, explanation.break_reasons
    assert explanation.graph_count == 1


def test_compile_model_wraps_the_act_path():
    """`lerobot-rollout --use_torch_compile=true` sets `config.compile_model` when the config has one, the
    name LeRobot's policies give it."""
    assert not hasattr(make_policy().chunk_backend.compute, "_torchdynamo_orig_callable")
    compiled = make_policy(compile_model=True)
    assert hasattr(compiled.chunk_backend.compute, "_torchdynamo_orig_callable")


def test_compile_settings_are_validated():
    with pytest.raises(ValueError, match="`compile_mode`"):
        KANWeFlowConfig(compile_mode="fastest")
    with pytest.raises(ValueError, match="inference.rtc_start_time"):
        make_policy(inference=InferenceConfig(rtc_start_time=1.0))


@pytest.mark.slow
def test_compiled_chunks_equal_eager_chunks():
    """Inductor compilation (minutes for the paper-size model on a CPU; seconds for this one)."""
    eager, compiled = make_policy(), make_policy(compile_model=True)
    noise = torch.randn(2, eager.config.horizon, ACTION_DIM)
    prev = torch.rand(2, 3, ACTION_DIM) * 2 - 1
    for kwargs in ({}, {"inference_delay": 1, "prev_chunk_left_over": prev}):
        expected = eager.predict_action_chunk(window(2), noise=noise, **kwargs)
        torch.testing.assert_close(
            compiled.predict_action_chunk(window(2), noise=noise, **kwargs), expected, rtol=1e-4, atol=1e-5
        )
