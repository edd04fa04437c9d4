"""A policy's act path as an ONNX file for `--policy.inference.backend=onnxruntime` (`kanweflow-export`,
`scripts/kanweflow_export.py`).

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

`--quantize=int8` writes ONNX Runtime's dynamic 8-bit quantisation of the weights (activations
quantised per call) instead: a smaller file for small computers, at an accuracy cost that
`python -m benchmarks.speed` measures; it is never the default. Before writing it, the exporter runs
the float and the quantised graph on the same sample observations on this computer and refuses the
file if their actions differ by more than `--int8_tolerance`, so a CPU whose integer kernels
misbehave cannot produce a silently different policy.
"""

import json
import tempfile
from pathlib import Path

import torch

from lerobot_kanweflow.constants import OBS_POINTCLOUD, OBS_TASK_INDEX
from lerobot_kanweflow.export.act_graph import ActGraph
from lerobot_kanweflow.export.format import (
    ACTIONS_OUTPUT,
    DEFAULT_FILENAME,
    NOISE_INPUT,
    START_TIME_INPUT,
    export_metadata,
)
from lerobot_kanweflow.export.onnx_runtime import OnnxRuntimeChunk

QUANTIZATIONS = (None, "int8")
# Largest |int8 action - float action| that `quantize_onnx` accepts, in normalised action units (the
# chunk lies in [-1, 1]): a twentieth of the range.
INT8_TOLERANCE = 0.1
# Sample observations the int8 check runs (one batch, seeded).
_CHECK_BATCH = 16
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


def sample_observations(
    shapes: dict[str, list[int]], n_obs: int, batch_size: int, generator: torch.Generator, num_tasks: int = 0
) -> dict[str, torch.Tensor]:
    """Normalised observations {key: (B, n_obs, *shape)}: uniform in [-1, 1], the task index (with task
    conditioning, `num_tasks` known tasks) an int64 uniform over the vocabulary."""
    return {
        key: (
            torch.randint(num_tasks, (batch_size, 1, 1), generator=generator).expand(batch_size, n_obs, 1)
            if key == OBS_TASK_INDEX
            else torch.rand(batch_size, n_obs, *shape, generator=generator) * 2 - 1
        )
        for key, shape in shapes.items()
    }


def example_inputs(policy, batch_size: int = _TRACE_BATCH) -> tuple[torch.Tensor, ...]:
    """Random normalised observations (in `observation_keys` order), noise and start times for tracing."""
    config = policy.config
    generator = torch.Generator().manual_seed(0)
    shapes = {key: list(config.observation_features[key].shape) for key in policy.observation_keys}
    observations = sample_observations(
        shapes, config.n_obs_steps, batch_size, generator, len(config.tasks or ())
    )
    inputs = [observations[key] for key in policy.observation_keys]
    inputs.append(
        torch.randn(batch_size, config.horizon, config.action_feature.shape[0], generator=generator)
    )
    inputs.append(torch.full((batch_size,), config.time_eps))
    return tuple(inputs)


def export_onnx(
    policy, output: str | Path, quantize: str | None = None, int8_tolerance: float = INT8_TOLERANCE
) -> Path:
    """Write `policy`'s act path to `output` (see the module docstring); returns the path.

    With `quantize="int8"` the file is written only if the int8 graph's actions stay within
    `int8_tolerance` of the float graph's (`quantize_onnx`)."""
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
        return quantize_onnx(float_path, output, int8_tolerance)


class Int8DeviationError(ValueError):
    """The quantised graph's actions strayed from the float graph's past the tolerance; nothing was written."""


def quantize_onnx(float_path: str | Path, output: str | Path, tolerance: float = INT8_TOLERANCE) -> Path:
    """Write ONNX Runtime's dynamic 8-bit quantisation of an exported file (8-bit weights, activations
    quantised per call), keeping its metadata; returns `output`.

    Unsigned 8-bit weights and activations (u8/u8): with signed weights (u8/s8) ONNX Runtime's x86
    kernels on CPUs without VNNI multiply-add pairs into saturating 16-bit sums, which moves the
    actions by a large part of their range; u8/u8 takes a path without that saturation on every x86
    CPU at the same file size. Whatever the CPU does, the file is checked here: the largest
    |action difference| on sample observations (`int8_deviation`) must be at most `tolerance`, else
    `Int8DeviationError` and `output` is left untouched. The deviation found is kept in the metadata.
    """
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    if not tolerance > 0:
        raise ValueError(f"int8_tolerance must be positive, got {tolerance!r}")
    output = Path(output)
    metadata = {
        prop.key: prop.value for prop in onnx.load(float_path, load_external_data=False).metadata_props
    }
    with tempfile.TemporaryDirectory() as tmp:
        quantized_path = Path(tmp) / output.name
        # Dynamic quantisation always makes the activations unsigned 8-bit.
        quantize_dynamic(float_path, quantized_path, weight_type=QuantType.QUInt8)
        deviation = int8_deviation(float_path, quantized_path)
        if deviation > tolerance:
            raise Int8DeviationError(
                f"--quantize=int8: on this CPU the int8 graph's actions differ from the float graph's by up to "
                f"{deviation:.3f} (normalised actions, range [-1, 1]) on {_CHECK_BATCH} sample observations, past "
                f"--int8_tolerance={tolerance}; {output} was not written. Act with the float export, or accept "
                "the deviation with a larger --int8_tolerance."
            )
        quantized = onnx.load(quantized_path)
    onnx.helper.set_model_props(
        quantized, {**metadata, "quantization": "int8", "int8_max_deviation": f"{deviation:.6f}"}
    )
    _save(quantized, output)
    return output


def int8_deviation(float_path: str | Path, quantized_path: str | Path, seed: int = 0) -> float:
    """Largest |action difference| between two exports of one policy, run on this CPU on `_CHECK_BATCH`
    sample inputs built from the float file's metadata (`sample_observations`), standard normal noise
    (B, horizon, A), the flow started at `time_eps`."""
    reference = OnnxRuntimeChunk(float_path)
    quantized = OnnxRuntimeChunk(quantized_path)
    metadata = reference.metadata
    shapes = json.loads(metadata["observation_shapes"])
    n_obs = int(metadata["n_obs_steps"])
    generator = torch.Generator().manual_seed(seed)
    shapes = {key: shapes[key] for key in reference.observation_keys}
    num_tasks = len(json.loads(metadata.get("tasks", "[]")))
    observations = sample_observations(shapes, n_obs, _CHECK_BATCH, generator, num_tasks)
    noise = torch.randn(
        _CHECK_BATCH, int(metadata["horizon"]), int(metadata["action_dim"]), generator=generator
    )
    return (quantized(observations, noise) - reference(observations, noise)).abs().max().item()


def _save(model, path: Path) -> None:
    """Write to a temporary name first: an interrupted export never leaves a truncated file at `path`."""
    import onnx

    partial = path.with_name(path.name + ".partial")
    onnx.save(model, partial)
    partial.replace(path)


def default_output(checkpoint: str | Path, quantize: str | None = None) -> Path:
    return Path(checkpoint) / (DEFAULT_FILENAME if quantize is None else f"model.{quantize}.onnx")
