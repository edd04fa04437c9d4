"""`kanweflow-export`: write a policy's act path as an ONNX file for `--policy.inference.backend=onnxruntime`.

    kanweflow-export --policy.path=outputs/train/.../pretrained_model
    kanweflow-export --policy.path=DIR --output=policy.onnx --quantize=int8

The graph (`act_graph.ActGraph`) maps normalised observations (one input per observation feature,
named by its key, (B, n_obs, ...)), the flow's start `noise` (B, horizon, A) and its time `start_time`
(B,) to the normalised chunk `actions` (B, horizon, A): the encoders, `num_inference_steps` Euler steps
over [start_time, 1] and the clip. `start_time` is `time_eps` for a chunk from pure noise and
`inference.rtc_start_time` for a Real-Time Chunking start (the partially noised previous chunk), so both run on
ONNX Runtime. The batch size and the cloud's point count are dynamic. LeRobot's pre/post-processors
(normalisation, the depth-to-cloud step) stay outside, as for the torch backend, so the same pipelines
serve both. The file records in its metadata the format (`FORMAT`; files of an older layout are
refused with the advice to re-export), the observation keys and shapes, the window sizes, `time_eps`
and a digest of the weights, which the runtime checks.

`--quantize=int8` writes ONNX Runtime's dynamic int8 quantisation of the weights (activations
quantised per call) instead: a smaller file for small computers, at an accuracy cost that
`python -m benchmarks.speed` measures; it is never the default.
"""

# No `from __future__ import annotations`: lerobot.configs.parser.wrap reads the real config class
# from `export_main`'s annotation.
import json
import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch
from lerobot.configs import parser
from lerobot.configs.policies import PreTrainedConfig
from lerobot.utils.utils import init_logging

from lerobot_kanweflow.configuration_kanweflow import OBS_POINTCLOUD
from lerobot_kanweflow.export.act_graph import ActGraph
from lerobot_kanweflow.export.format import (
    ACTIONS_OUTPUT,
    DEFAULT_FILENAME,
    NOISE_INPUT,
    START_TIME_INPUT,
    export_metadata,
)

QUANTIZATIONS = (None, "int8")
# Example batch of the trace: 2, so that the exporter keeps the batch symbolic (size 1 would be specialised).
_TRACE_BATCH = 2


def _softmax_by_reductions(x: torch.Tensor, dim: int, half_to_float: bool = False) -> torch.Tensor:
    """softmax(x, dim) as max / exp / sum reductions along `dim`.

    The WKV scan takes its softmax over the keys, which are not the last axis (the channels are). ONNX
    Runtime runs an ONNX Softmax on another axis by transposing it last and normalising thousands of
    4-element rows; reductions along `dim` stay vectorised over the contiguous channels instead.
    """
    shifted = x - x.amax(dim=dim, keepdim=True)
    weights = shifted.exp()
    return weights / weights.sum(dim=dim, keepdim=True)


def _lerp_by_one_product(start: torch.Tensor, end: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """start + weight * (end - start): three ONNX nodes instead of PyTorch's two-branch `Where` formula
    (which keeps extra precision for weights near 1; RWKV's token-shift mixes are in [0, 1])."""
    return start + weight * (end - start)


_DECOMPOSITIONS = {
    torch.ops.aten.softmax.int: _softmax_by_reductions,
    torch.ops.aten._softmax.default: _softmax_by_reductions,
    torch.ops.aten.lerp.Tensor: _lerp_by_one_product,
}


def example_inputs(policy, batch_size: int = _TRACE_BATCH) -> tuple[torch.Tensor, ...]:
    """Random normalised observations (in `observation_keys` order), noise and start times for tracing."""
    config = policy.config
    generator = torch.Generator().manual_seed(0)
    inputs = [
        torch.rand(batch_size, config.n_obs_steps, *config.observation_features[key].shape, generator=generator) * 2 - 1
        for key in policy.observation_keys
    ]
    inputs.append(torch.randn(batch_size, config.horizon, config.action_feature.shape[0], generator=generator))
    inputs.append(torch.full((batch_size,), config.time_eps))
    return tuple(inputs)


def export_onnx(policy, output: str | Path, quantize: str | None = None) -> Path:
    """Write `policy`'s act path to `output` (see the module docstring); returns the path."""
    if quantize not in QUANTIZATIONS:
        raise ValueError(f"quantize: expected one of {QUANTIZATIONS}, got {quantize!r}")
    import onnx  # the `export` extra

    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    graph = ActGraph(policy).to("cpu").eval()
    inputs = example_inputs(policy)
    with torch.no_grad():
        # One eager call fills the model's module-level caches (WKV scan constants) with real tensors,
        # so that tracing only reads them.
        graph(*inputs)
    batch = torch.export.Dim("batch", min=1)
    dynamic_shapes = []
    for key in policy.observation_keys:
        dims = {0: batch}
        if key == OBS_POINTCLOUD:
            dims[2] = torch.export.Dim("points", min=2)
        dynamic_shapes.append(dims)
    dynamic_shapes += [{0: batch}, {0: batch}]  # noise, start_time
    with torch.no_grad():
        # strict (Dynamo) capture: the non-strict tracer cannot hash symbolic sizes in Python sets.
        program = torch.export.export(graph, inputs, dynamic_shapes=(tuple(dynamic_shapes),), strict=True)
        program = program.run_decompositions(_DECOMPOSITIONS)
        onnx_program = torch.onnx.export(
            program,
            inputs,
            input_names=[*policy.observation_keys, NOISE_INPUT, START_TIME_INPUT],
            output_names=[ACTIONS_OUTPUT],
            dynamo=True,
            optimize=True,
            verbose=False,
        )
    model = onnx_program.model_proto
    onnx.helper.set_model_props(model, export_metadata(policy))
    if quantize is None:
        _save(model, output)
        return output
    with tempfile.TemporaryDirectory() as tmp:
        float_path = Path(tmp) / DEFAULT_FILENAME
        _save(model, float_path)
        return quantize_onnx(float_path, output)


def quantize_onnx(float_path: str | Path, output: str | Path) -> Path:
    """Write ONNX Runtime's dynamic int8 quantisation of an exported file (int8 weights, activations
    quantised per call), keeping its metadata; returns `output`."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    output = Path(output)
    metadata = {prop.key: prop.value for prop in onnx.load(float_path, load_external_data=False).metadata_props}
    with tempfile.TemporaryDirectory() as tmp:
        quantized_path = Path(tmp) / output.name
        quantize_dynamic(float_path, quantized_path, weight_type=QuantType.QInt8)
        quantized = onnx.load(quantized_path)
    onnx.helper.set_model_props(quantized, {**metadata, "quantization": "int8"})
    _save(quantized, output)
    return output


def _save(model, path: Path) -> None:
    """Write to a temporary name first: an interrupted export never leaves a truncated file at `path`."""
    import onnx

    partial = path.with_name(path.name + ".partial")
    onnx.save(model, partial)
    partial.replace(path)


@dataclass
class ExportConfig:
    # `--policy.path=DIR`: the checkpoint (a `pretrained_model` directory) to export.
    policy: PreTrainedConfig | None = None
    # Where to write; None = `model.onnx` (or `model.int8.onnx` with --quantize=int8) in the checkpoint directory.
    output: str | None = None
    # None (float32, the default) or "int8" (dynamic int8 weights; see the module docstring).
    quantize: str | None = None

    def __post_init__(self) -> None:
        path = parser.get_path_arg("policy")
        if not path:
            raise ValueError("kanweflow-export needs `--policy.path=DIR` (a checkpoint's pretrained_model directory).")
        overrides = parser.get_yaml_overrides("policy") + (parser.get_cli_overrides("policy") or [])
        self.policy = PreTrainedConfig.from_pretrained(path, cli_overrides=overrides)
        self.policy.pretrained_path = Path(path)
        if self.policy.type != "kanweflow":
            raise ValueError(f"kanweflow-export exports `kanweflow` policies; {path} holds a {self.policy.type!r} policy.")
        if self.quantize not in QUANTIZATIONS:
            raise ValueError(f"--quantize must be one of {QUANTIZATIONS[1:]} or absent, got {self.quantize!r}")

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


def default_output(checkpoint: str | Path, quantize: str | None = None) -> Path:
    return Path(checkpoint) / (DEFAULT_FILENAME if quantize is None else f"model.{quantize}.onnx")


@parser.wrap()
def export_main(cfg: ExportConfig) -> Path:
    from lerobot_kanweflow.modeling_kanweflow import KANWeFlowPolicy

    checkpoint = cfg.policy.pretrained_path
    policy = KANWeFlowPolicy.from_pretrained(checkpoint, config=cfg.policy)
    output = Path(cfg.output) if cfg.output else default_output(checkpoint, cfg.quantize)
    export_onnx(policy, output, cfg.quantize)
    logging.info("Wrote %s; act with it: --policy.inference.backend=onnxruntime --policy.inference.onnx_path=%s", output, output)
    return output


def main() -> None:
    init_logging()
    export_main()


if __name__ == "__main__":
    main()
