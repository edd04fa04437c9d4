"""What computes a chunk when the policy acts (`inference.backend`), chosen once when the policy is built.

Both take checked, normalised observations {key: (B, n_obs, ...)}, the flow's start (B, horizon, A)
and its time (None: noise at t = time_eps; a float: a Real-Time Chunking start) and return the
normalised chunk (B, horizon, A) of the weights the policy acts with (`policy.acting_model`).
"""

from __future__ import annotations

import torch
from torch import Tensor


class TorchChunk:
    """`KANWeFlowModel.sample_chunk` of the acting model: `inference.num_inference_steps` Euler steps,
    then the clip (`inference.clip_actions`).

    With `compile_model` the computation is compiled (fullgraph) on the first chunk, and again
    for the Real-Time Chunking start time, a second constant.
    """

    def __init__(self, policy):
        self._policy = policy
        config = policy.config
        self.compute = (
            torch.compile(self._sample, fullgraph=True, mode=config.compile_mode)
            if config.compile_model
            else self._sample
        )

    def _sample(self, observations: dict[str, Tensor], start: Tensor, start_time: float | None) -> Tensor:
        policy = self._policy
        return policy.acting_model.sample_chunk(
            observations,
            start,
            policy.objective,
            policy.config.inference.num_inference_steps,
            policy.config.inference.clip_actions,
            start_time=start_time,
        )

    def __call__(self, observations: dict[str, Tensor], start: Tensor, start_time: float | None) -> Tensor:
        return self.compute(observations, start, start_time)


class OnnxRuntimeChunk:
    """The act path exported by `kanweflow-export`, on ONNX Runtime (the `export` extra).

    The file is opened on the first chunk, once the policy holds its weights (`from_pretrained` loads
    them after building the policy), and refused if it was exported from other weights or observations.
    """

    def __init__(self, policy):
        self._policy = policy
        self.runtime = None

    def __call__(self, observations: dict[str, Tensor], start: Tensor, start_time: float | None) -> Tensor:
        if self.runtime is None:
            from lerobot_kanweflow.export.onnx_runtime import OnnxRuntimeChunk as Runtime

            self.runtime = Runtime.for_policy(self._policy)
        return self.runtime(observations, start, start_time)


BACKENDS = {"torch": TorchChunk, "onnxruntime": OnnxRuntimeChunk}


def make_chunk_backend(policy) -> TorchChunk | OnnxRuntimeChunk:
    """The backend `policy.config.inference.backend` names."""
    return BACKENDS[policy.config.inference.backend](policy)
