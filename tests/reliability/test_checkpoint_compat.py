"""The committed checkpoint `tests/artifacts/kanweflow_tiny/` (written by an earlier version of the code,
see `tests/artifacts/README.md`) still loads, through LeRobot's own loaders, and still acts the same.
Its `config.json` has the flat field names of before the config groups (`inference_backend`,
`calibration`, ...): loading it exercises `config_compat`.

Reference: the actions saved next to it when it was written (fixed observation and flow noise).
Tolerance 1e-6 (post-processed action units, ranges ~2-3): the float32 round-off a different BLAS
build or thread count may cause, while any change to the architecture, the state-dict layout, the
(un)normalisation or the one-step decoder moves actions by far more.
"""

from pathlib import Path

import torch
from safetensors.torch import load_file

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.utils.import_utils import register_third_party_plugins

ARTIFACT = Path(__file__).resolve().parents[1] / "artifacts" / "kanweflow_tiny"


def load_policy():
    """As LeRobot's CLIs do: discover installed plugins, then resolve `type: kanweflow` from config.json."""
    register_third_party_plugins()
    config = PreTrainedConfig.from_pretrained(ARTIFACT)
    return get_policy_class(config.type).from_pretrained(ARTIFACT, config=config)


def test_artifact_is_small_and_complete():
    files = {p.name: p.stat().st_size for p in ARTIFACT.iterdir()}
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json",
            "fixtures.safetensors"} <= set(files), sorted(files)
    assert any(name.startswith("policy_preprocessor_step_") and name.endswith(".safetensors") for name in files)
    assert sum(files.values()) < 300 * 1024, files


def test_compat_checkpoint_loads_and_gives_the_saved_actions_for_the_saved_noise():
    policy = load_policy().eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ARTIFACT))
    fixtures = load_file(str(ARTIFACT / "fixtures.safetensors"))
    observation = {k: v for k, v in fixtures.items() if k.startswith("observation.")}
    expected = fixtures["expected_actions"]  # (n_action_steps, B, A)

    policy.reset()
    got = torch.stack([post(policy.select_action(pre(dict(observation)), noise=fixtures["noise"]))
                       for _ in range(expected.shape[0])])
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-6)


def test_compat_checkpoint_restores_online_and_target_weights_exactly():
    policy = load_policy()
    saved = load_file(str(ARTIFACT / "model.safetensors"))
    state = policy.state_dict()
    # The artifact predates the acting EMA: it starts as the saved (online) weights, with no update yet.
    ema = {k: v for k, v in state.items() if k.startswith("ema_model.") or k == "ema_updates"}
    assert saved.keys() == state.keys() - ema.keys()
    assert all(torch.equal(saved[k], state[k]) for k in saved)
    assert all(torch.equal(v, saved[k.removeprefix("ema_")]) for k, v in ema.items() if k != "ema_updates")
    assert int(ema["ema_updates"]) == 0
    # The artifact's target differs from its online model, so a loader that rebuilt one from the other fails here.
    assert any(not torch.equal(saved[k], saved["target_" + k]) for k in saved if k.startswith("model."))



def test_the_flat_names_of_old_configs_land_in_their_groups_and_are_not_saved_again(tmp_path):
    """The artifact's flat `calibration`/`cam_reduction`, plus the flat deployment names configs had
    before the groups and the renamed `target_pass_thread` (as `config.json` of such a checkpoint
    lists them), load into their new places."""
    import json

    flat = json.loads((ARTIFACT / "config.json").read_text())
    assert {"calibration", "cam_reduction"} <= flat.keys()
    flat.update(inference_backend="onnxruntime", onnx_path="exported.onnx", onnx_threads=3, compile_model=True,
                compile_mode="max-autotune", rtc_start_time=0.3, depth_calibration=None, depth_num_points=256,
                depth_sampling="random", depth_max_empty_frames=5, target_pass_thread=False)
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "config.json").write_text(json.dumps(flat))
    register_third_party_plugins()
    config = PreTrainedConfig.from_pretrained(tmp_path / "old")
    assert config.channel_calibration == flat["calibration"]
    assert config.channel_affinity_reduction == flat["cam_reduction"] != 4  # not the default: really read
    inference = config.inference
    assert (inference.backend, inference.onnx_path, inference.onnx_threads) == ("onnxruntime", "exported.onnx", 3)
    assert (inference.torch_compile, inference.torch_compile_mode, inference.rtc_start_time) == (True, "max-autotune", 0.3)
    (tmp_path / "new").mkdir()
    depth = config.depth
    assert (depth.calibration, depth.num_points, depth.sampling, depth.max_empty_frames) == (None, 256, "random", 5)
    assert config.no_grad_thread is False
    config._save_pretrained(tmp_path / "new")
    rewritten = json.loads((tmp_path / "new" / "config.json").read_text())
    assert not {"calibration", "cam_reduction", "inference_backend", "rtc_start_time", "compile_model",
                "depth_num_points", "target_pass_thread"} & rewritten.keys()
    assert rewritten["inference"]["rtc_start_time"] == 0.3 and rewritten["type"] == "kanweflow"


def test_an_old_flat_value_is_validated_in_its_group(tmp_path):
    import json

    import pytest

    flat = {**json.loads((ARTIFACT / "config.json").read_text()), "inference_backend": "tensorrt"}
    (tmp_path / "config.json").write_text(json.dumps(flat))
    register_third_party_plugins()
    with pytest.raises(ValueError, match="inference.backend"):
        PreTrainedConfig.from_pretrained(tmp_path)
