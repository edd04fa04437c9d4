"""The ONNX Runtime backend of `KANWeFlowPolicy` (`--policy.inference.backend=onnxruntime`).

`OnnxRuntimeChunk(path)(observations, noise, start_time)` returns what `KANWeFlowModel.sample_chunk`
returns for the weights the file was exported from (`kanweflow-export`), as a torch tensor on the
noise's device, from pure noise (start_time None) or from a Real-Time Chunking start.
`OnnxRuntimeChunk.for_policy(policy)` opens the file the policy's config names and refuses one that
was exported for other observations, windows or weights, so a stale export cannot act silently; a
file of an older export layout is refused with the advice to re-export.

Providers: CUDA when the policy's device is CUDA and the installed onnxruntime has it (the GPU build,
`onnxruntime-gpu`), else the CPU. Inputs and outputs go through host memory (a few KB per chunk).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lerobot_kanweflow.export.format import (
    ACTIONS_OUTPUT,
    DEFAULT_FILENAME,
    FORMAT,
    NOISE_INPUT,
    OLDER_FORMATS,
    START_TIME_INPUT,
    export_metadata,
)


def session_options(threads: int | None = None, spinning: bool = False):
    """All graph optimisations; `threads` intra-op threads (None: ONNX Runtime's default, one per core).

    By default idle worker threads sleep instead of spinning: on a computer whose cores are shared (a
    robot's camera and control processes) spinning threads cost more than they save (docs/speed.md).
    """
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    if threads is not None:
        options.intra_op_num_threads = threads
    return options


def providers_for(device: str | torch.device | None) -> list[str]:
    import onnxruntime as ort

    wanted = ["CUDAExecutionProvider"] if torch.device(device or "cpu").type == "cuda" else []
    available = set(ort.get_available_providers())
    chosen = [p for p in wanted if p in available] + ["CPUExecutionProvider"]
    if wanted and chosen[0] != wanted[0]:
        logging.warning(
            "onnxruntime has no %s (install onnxruntime-gpu); running the chunk on the CPU.", wanted[0]
        )
    return chosen


class OnnxRuntimeChunk:
    """An exported act graph: (observations {key: (B, n_obs, ...)}, noise (B, horizon, A), start time) -> (B, horizon, A)."""

    def __init__(
        self,
        path: str | Path,
        threads: int | None = None,
        device: str | torch.device | None = None,
        spinning: bool = False,
        profile_prefix: str | None = None,
    ):
        """`profile_prefix`: write ONNX Runtime's per-node profile (JSON) there; `session.end_profiling()` ends it."""
        try:
            import onnxruntime as ort
        except ImportError as error:
            raise ImportError(
                "inference.backend='onnxruntime' needs onnxruntime: pip install 'lerobot_policy_kanweflow[export]'"
            ) from error
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(
                f"inference.onnx_path: no ONNX file at {self.path}; write one with `kanweflow-export --policy.path=<checkpoint>`."
            )
        options = session_options(threads, spinning)
        if profile_prefix is not None:
            options.enable_profiling = True
            options.profile_file_prefix = profile_prefix
        self.session = ort.InferenceSession(
            str(self.path), sess_options=options, providers=providers_for(device)
        )
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        found = self.metadata.get("format")
        if found in OLDER_FORMATS:
            raise ValueError(
                f"inference.onnx_path: {self.path} was written by an older kanweflow-export ({found}; {OLDER_FORMATS[found]}); "
                "re-run `kanweflow-export --policy.path=<checkpoint>`."
            )
        if found != FORMAT:
            raise ValueError(
                f"inference.onnx_path: {self.path} is not a kanweflow-export file (format {found!r})."
            )
        self.observation_keys = json.loads(self.metadata["observation_keys"])
        self.time_eps = float(self.metadata["time_eps"])

    @classmethod
    def for_policy(cls, policy) -> OnnxRuntimeChunk:
        """Open the file `policy.config` names (`inference.onnx_path`, else `model.onnx` in the checkpoint directory)
        and check that it was exported from this policy's observations, windows and weights."""
        config = policy.config
        path = config.inference.onnx_path
        if path is None:
            if config.pretrained_path is None or not Path(config.pretrained_path).is_dir():
                raise ValueError(
                    "inference.backend='onnxruntime' needs `inference.onnx_path` (the file `kanweflow-export` wrote) when the "
                    "policy was not loaded from a local checkpoint directory (`--policy.path=DIR`)."
                )
            path = Path(config.pretrained_path) / DEFAULT_FILENAME
        runtime = cls(path, threads=config.inference.onnx_threads, device=config.device)
        expected = export_metadata(policy)
        stale = sorted(k for k in expected if k != "format" and runtime.metadata.get(k) != expected[k])
        if stale:
            what = "weights" if stale == ["weights_sha256"] else ", ".join(stale)
            raise ValueError(
                f"inference.onnx_path: {runtime.path} was exported from a different policy ({what} differ); re-run "
                "`kanweflow-export --policy.path=<this checkpoint>`."
            )
        return runtime

    def __call__(
        self, observations: dict[str, Tensor], noise: Tensor, start_time: float | None = None
    ) -> Tensor:
        """observations {key: (B, n_obs, ...)}, noise (B, horizon, A) at `start_time` (None: time_eps, pure
        noise) -> chunk (B, horizon, A)."""
        feeds = {key: _as_graph_input(observations[key]) for key in self.observation_keys}
        feeds[NOISE_INPUT] = _as_graph_input(noise)
        start = self.time_eps if start_time is None else start_time
        feeds[START_TIME_INPUT] = np.full((noise.shape[0],), start, dtype=np.float32)
        (actions,) = self.session.run([ACTIONS_OUTPUT], feeds)
        return torch.from_numpy(actions).to(device=noise.device, dtype=noise.dtype)


def _as_graph_input(tensor: Tensor) -> np.ndarray:
    """float32, or int64 for an integer input (the task index), as the graph was traced."""
    dtype = torch.float32 if tensor.is_floating_point() else torch.int64
    return tensor.detach().to("cpu", dtype).contiguous().numpy()
