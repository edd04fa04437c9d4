"""The layout of a `kanweflow-export` file: its input/output names and the metadata the runtime checks.

Shared by the exporter (`onnx_export`, which writes it) and the ONNX Runtime backend (`onnx_runtime`,
which refuses a file of another layout or of other observations, windows or weights).
"""

from __future__ import annotations

import hashlib
import json

import torch
from torch import nn

# The flow's start time is a graph input, so Real-Time Chunking starts run on the file too.
FORMAT = "kanweflow-act-onnx/2"
# Layouts the runtime recognises and refuses, with the reason it tells the user.
OLDER_FORMATS = {
    "kanweflow-act-onnx/1": "its flow starts at time_eps only, so Real-Time Chunking starts cannot run on it"
}
DEFAULT_FILENAME = "model.onnx"
NOISE_INPUT = "noise"
START_TIME_INPUT = "start_time"
ACTIONS_OUTPUT = "actions"


def export_metadata(policy) -> dict[str, str]:
    """What the runtime checks against the policy it serves (all values are strings, as ONNX stores them).

    The digest is of the weights the policy acts with (`policy.acting_model`).
    """
    config = policy.config
    return {
        "format": FORMAT,
        "observation_keys": json.dumps(policy.observation_keys),
        "observation_shapes": json.dumps(
            {k: list(config.observation_features[k].shape) for k in policy.observation_keys}
        ),
        "n_obs_steps": str(config.n_obs_steps),
        "horizon": str(config.horizon),
        "action_dim": str(config.action_feature.shape[0]),
        "num_inference_steps": str(config.inference.num_inference_steps),
        "clip_actions": str(config.inference.clip_actions),
        "time_eps": repr(float(config.time_eps)),
        "weights_sha256": weights_digest(policy.acting_model),
        # The vocabulary of a task-conditioned policy: the task index input is a position in it.
        **({"tasks": json.dumps(list(config.tasks))} if config.task_conditioning else {}),
    }


def weights_digest(model: nn.Module) -> str:
    """sha256 over the names, dtypes, shapes and bytes of `model`'s state dict, in name order."""
    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        value = tensor.detach().cpu().contiguous()
        digest.update(f"{name}:{value.dtype}:{tuple(value.shape)}".encode())
        digest.update(value.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()
