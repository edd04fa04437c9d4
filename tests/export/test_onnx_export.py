"""`kanweflow-export` + `inference.backend="onnxruntime"`: the ONNX act path acts like eager PyTorch.

One tiny policy reading every modality (state, cloud, camera image) is saved as a checkpoint and exported
once by the command-line tool; the tests load it back with either backend and compare what the
policy's own entry points return for the same observations and noise.
"""

import sys

import pytest
import torch
from lerobot_cli import run
from tiny_policy import TINY_POLICY_KWARGS

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_kanweflow import KANWeFlowConfig, KANWeFlowPolicy
from lerobot_kanweflow.configuration_kanweflow import InferenceConfig

pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

from lerobot_kanweflow.export.onnx_export import Int8DeviationError, int8_deviation, quantize_onnx  # noqa: E402
from lerobot_kanweflow.export.onnx_runtime import OnnxRuntimeChunk  # noqa: E402

FEATURES = {
    "observation.state": PolicyFeature(FeatureType.STATE, (9,)),
    "observation.pointcloud": PolicyFeature(FeatureType.STATE, (32, 3)),
    "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 24, 24)),
}
TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A saved tiny policy (state + cloud + image) and the model.onnx `kanweflow-export` wrote next to it."""
    torch.manual_seed(0)
    config = KANWeFlowConfig(**TINY_POLICY_KWARGS, image_resize_shape=(16, 16))
    config.input_features = dict(FEATURES)
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    directory = tmp_path_factory.mktemp("export") / "pretrained_model"
    KANWeFlowPolicy(config).save_pretrained(directory)
    run([sys.executable, "-m", "lerobot_kanweflow.scripts.kanweflow_export", f"--policy.path={directory}"])
    assert (directory / "model.onnx").is_file()
    return directory


def load(directory, backend: str, **overrides) -> KANWeFlowPolicy:
    """The checkpoint as `--policy.path=DIR --policy.inference.backend=<backend>` loads it; `overrides` are
    fields of the inference group, or of the config itself."""
    config = PreTrainedConfig.from_pretrained(directory)
    config.inference.backend = backend
    for key, value in overrides.items():
        setattr(config.inference if hasattr(config.inference, key) else config, key, value)
    config.pretrained_path = directory
    return KANWeFlowPolicy.from_pretrained(directory, config=config)


def observations(batch: int, seed: int = 0, n_obs: int = 2) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {key: torch.rand(batch, n_obs, *ft.shape, generator=g) * 2 - 1 for key, ft in FEATURES.items()}


def noise(batch: int, seed: int = 1) -> torch.Tensor:
    return torch.randn(batch, 4, 4, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("batch", [1, 8])
def test_exported_chunks_equal_eager_ones(checkpoint, batch):
    eager, exported = load(checkpoint, "torch"), load(checkpoint, "onnxruntime")
    obs, start = observations(batch), noise(batch)
    expected = eager.predict_action_chunk(obs, noise=start)
    got = exported.predict_action_chunk(obs, noise=start)
    assert exported.chunk_backend.runtime is not None  # the chunk really came from ONNX Runtime
    assert got.shape == expected.shape == (batch, 3, 4)
    torch.testing.assert_close(got, expected, atol=TOLERANCE, rtol=0)
    # Every modality reaches the exported graph: changing any one input changes the actions.
    for key in FEATURES:
        changed = dict(obs)
        changed[key] = -obs[key]
        assert (exported.predict_action_chunk(changed, noise=start) - got).abs().max() > 1e-3, key


def test_select_action_with_the_onnx_backend_matches_torch(checkpoint):
    eager, exported = load(checkpoint, "torch"), load(checkpoint, "onnxruntime")
    steps = observations(1, seed=3, n_obs=7)
    for step in range(7):
        frame = {key: value[:, step] for key, value in steps.items()}
        start = noise(1, seed=10 + step)
        torch.testing.assert_close(
            exported.select_action(frame, noise=start),
            eager.select_action(frame, noise=start),
            atol=TOLERANCE,
            rtol=0,
        )


def test_a_cloud_of_another_size_is_accepted_as_in_eager(checkpoint):
    eager, exported = load(checkpoint, "torch"), load(checkpoint, "onnxruntime")
    obs = observations(2)
    obs["observation.pointcloud"] = obs["observation.pointcloud"][:, :, :11]
    torch.testing.assert_close(
        exported.predict_action_chunk(obs, noise=noise(2)),
        eager.predict_action_chunk(obs, noise=noise(2)),
        atol=TOLERANCE,
        rtol=0,
    )


def test_an_export_of_other_weights_is_refused(checkpoint):
    exported = load(checkpoint, "onnxruntime")
    with torch.no_grad():
        next(exported.acting_model.velocity_net.parameters()).add_(1e-3)
    with pytest.raises(ValueError, match="different policy .*weights.*kanweflow-export"):
        exported.predict_action_chunk(observations(1), noise=noise(1))


def test_an_export_for_other_windows_is_refused(checkpoint):
    exported = load(checkpoint, "onnxruntime", num_inference_steps=2)
    with pytest.raises(ValueError, match="num_inference_steps"):
        exported.predict_action_chunk(observations(1), noise=noise(1))


def test_a_missing_file_names_the_command_to_write_it(checkpoint, tmp_path):
    policy = load(checkpoint, "onnxruntime", onnx_path=str(tmp_path / "absent.onnx"))
    with pytest.raises(FileNotFoundError, match="kanweflow-export --policy.path"):
        policy.predict_action_chunk(observations(1), noise=noise(1))


def test_int8_export_keeps_the_checks_and_stays_close(checkpoint, tmp_path):
    # A tolerance far above any deviation: this test measures the file itself, on this CPU, against eager.
    quantized = quantize_onnx(checkpoint / "model.onnx", tmp_path / "model.int8.onnx", tolerance=10.0)
    policy = load(checkpoint, "onnxruntime", onnx_path=str(quantized))
    obs, start = observations(8), noise(8)
    got = policy.predict_action_chunk(obs, noise=start)
    metadata = policy.chunk_backend.runtime.metadata
    assert metadata["quantization"] == "int8"
    difference = (got - load(checkpoint, "torch").predict_action_chunk(obs, noise=start)).abs().max()
    # 8-bit weights change the actions (it is not the float graph) but not by more than a small part of [-1, 1].
    assert 0 < difference < 0.2
    # The deviation the exporter's own check found is recorded, and is of the same size as the one seen here.
    assert 0 < float(metadata["int8_max_deviation"]) < 0.2


def test_int8_export_refuses_a_graph_past_the_tolerance_and_writes_nothing(checkpoint, tmp_path):
    output = tmp_path / "model.int8.onnx"
    with pytest.raises(
        Int8DeviationError, match=r"differ from the float graph's by up to 0\.\d+ .*int8_tolerance=1e-06"
    ):
        quantize_onnx(checkpoint / "model.onnx", output, tolerance=1e-6)
    assert list(tmp_path.iterdir()) == []


def test_int8_deviation_measures_the_largest_action_difference(checkpoint, tmp_path):
    """Known references: a file against itself differs by exactly 0; against a copy that adds 0.25 to one
    action entry after the graph's last node, by 0.25."""
    import numpy as np
    import onnx
    from onnx import helper, numpy_helper

    assert int8_deviation(checkpoint / "model.onnx", checkpoint / "model.onnx") == 0.0
    model = onnx.load(checkpoint / "model.onnx")
    (output,) = model.graph.output
    for node in model.graph.node:
        node.output[:] = ["unshifted" if name == output.name else name for name in node.output]
    shift = np.zeros((1, 1, 4), np.float32)
    shift[0, 0, 2] = 0.25
    model.graph.initializer.append(numpy_helper.from_array(shift, "shift"))
    model.graph.node.append(helper.make_node("Add", ["unshifted", "shift"], [output.name]))
    shifted = tmp_path / "shifted.onnx"
    onnx.save(model, shifted)
    assert int8_deviation(checkpoint / "model.onnx", shifted) == pytest.approx(0.25, abs=1e-6)


@pytest.mark.parametrize("tolerance", [0.0, -0.1])
def test_int8_tolerance_must_be_positive(checkpoint, tmp_path, tolerance):
    with pytest.raises(ValueError, match="int8_tolerance"):
        quantize_onnx(checkpoint / "model.onnx", tmp_path / "model.int8.onnx", tolerance=tolerance)


def test_an_infinite_velocity_is_reported_although_actions_are_clipped(checkpoint):
    policy = load(checkpoint, "torch")
    with torch.no_grad():
        policy.acting_model.velocity_net.head[-1].bias.fill_(float("inf"))
    with pytest.raises(RuntimeError, match="non-finite actions"):
        policy.predict_action_chunk(observations(1), noise=noise(1))


@pytest.mark.parametrize(
    "field, value, match",
    [("backend", "tensorrt", "inference.backend"), ("onnx_threads", 0, "inference.onnx_threads")],
)
def test_config_rejects_bad_backend_settings(field, value, match):
    with pytest.raises(ValueError, match=match):
        InferenceConfig(**{field: value})


def test_runtime_refuses_a_file_that_is_not_an_export(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("Identity", ["x"], ["y"])],
        "identity",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])],
    )
    path = tmp_path / "other.onnx"
    # An explicit released opset: onnx's default can be newer than the installed ONNX Runtime accepts.
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    with pytest.raises(ValueError, match="not a kanweflow-export file"):
        OnnxRuntimeChunk(path)


def rtc_leftover(batch: int, length: int = 3, seed: int = 2) -> torch.Tensor:
    """A previous chunk's unexecuted actions (normalised), (B, length, A), as LeRobot's RTC engine passes them."""
    return torch.rand(batch, length, 4, generator=torch.Generator().manual_seed(seed)) * 2 - 1


@pytest.mark.parametrize("batch", [1, 8])
def test_rtc_chunks_run_on_onnx_runtime_like_eager_ones(checkpoint, batch):
    """A Real-Time Chunking start (the previous chunk's leftover, noised to rtc_start_time) goes through the
    exported graph, one network evaluation per chunk, within the tolerance of eager PyTorch."""
    eager, exported = load(checkpoint, "torch"), load(checkpoint, "onnxruntime", rtc_start_time=0.6)
    eager.config.inference.rtc_start_time = 0.6
    obs, start, leftover = observations(batch, seed=4), noise(batch, seed=5), rtc_leftover(batch)
    evaluations = {"eager": 0, "exported": 0}
    for name, policy in (("eager", eager), ("exported", exported)):
        policy.acting_model.velocity_net.register_forward_hook(
            lambda *_, name=name: evaluations.__setitem__(name, evaluations[name] + 1)
        )
    expected = eager.predict_action_chunk(obs, noise=start, inference_delay=1, prev_chunk_left_over=leftover)
    got = exported.predict_action_chunk(obs, noise=start, inference_delay=1, prev_chunk_left_over=leftover)
    # One evaluation per chunk in eager; none of PyTorch's with the ONNX backend: ONNX Runtime computed it.
    assert evaluations == {"eager": 1, "exported": 0} and exported.chunk_backend.runtime is not None
    torch.testing.assert_close(got, expected, atol=TOLERANCE, rtol=0)
    torch.testing.assert_close(got[:, :1], leftover[:, :1])  # the executed prefix is kept exactly
    # The start time reaches the graph: another one gives other actions.
    exported.config.inference.rtc_start_time = eager.config.inference.rtc_start_time = 0.2
    other = exported.predict_action_chunk(obs, noise=start, prev_chunk_left_over=leftover)
    torch.testing.assert_close(
        other,
        eager.predict_action_chunk(obs, noise=start, prev_chunk_left_over=leftover),
        atol=TOLERANCE,
        rtol=0,
    )
    assert (other - got)[:, 1:].abs().max() > 1e-3


def test_an_export_of_the_old_layout_is_refused_with_the_advice_to_re_export(checkpoint, tmp_path):
    import onnx

    model = onnx.load(checkpoint / "model.onnx")
    props = {p.key: p.value for p in model.metadata_props}
    onnx.helper.set_model_props(model, {**props, "format": "kanweflow-act-onnx/1"})
    old = tmp_path / "old.onnx"
    onnx.save(model, old)
    policy = load(checkpoint, "onnxruntime", onnx_path=str(old))
    with pytest.raises(
        ValueError, match=r"older kanweflow-export .*Real-Time Chunking.*re-run `kanweflow-export"
    ):
        policy.predict_action_chunk(observations(1), noise=noise(1))


@pytest.mark.slow
def test_a_task_conditioned_policy_exports_with_its_task_index(tmp_path):
    """The task index is a graph input: the exported chunks follow the task as eager ones do, and the
    file records the vocabulary, so the int8 check samples known tasks. Slow: a second export."""
    from lerobot_kanweflow.constants import OBS_TASK_INDEX
    from lerobot_kanweflow.export.onnx_export import export_onnx

    torch.manual_seed(0)
    config = KANWeFlowConfig(**TINY_POLICY_KWARGS, task_conditioning=True, tasks=["a", "b", "c"])
    config.input_features = {k: FEATURES[k] for k in ("observation.state", "observation.pointcloud")}
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    directory = tmp_path / "pretrained_model"
    KANWeFlowPolicy(config).save_pretrained(directory)
    export_onnx(load(directory, "torch"), directory / "model.onnx")
    eager, exported = load(directory, "torch"), load(directory, "onnxruntime")
    obs = {k: v for k, v in observations(3).items() if k in config.input_features}
    chunks = []
    for task in range(3):
        obs[OBS_TASK_INDEX] = torch.full((3, 1), task)
        got = exported.predict_action_chunk(obs, noise=noise(3))
        torch.testing.assert_close(
            got, eager.predict_action_chunk(obs, noise=noise(3)), atol=TOLERANCE, rtol=0
        )
        chunks.append(got)
    assert (chunks[1] - chunks[0]).abs().max() > 1e-3 and (chunks[2] - chunks[1]).abs().max() > 1e-3
    assert exported.chunk_backend.runtime.metadata["tasks"] == '["a", "b", "c"]'
    quantized = quantize_onnx(directory / "model.onnx", tmp_path / "model.int8.onnx")
    assert 0 < float(OnnxRuntimeChunk(quantized).metadata["int8_max_deviation"]) < 0.2
