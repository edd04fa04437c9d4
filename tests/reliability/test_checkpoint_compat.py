"""The committed checkpoint `tests/artifacts/kanweflow_tiny/` (written by an earlier version of the code,
see `tests/artifacts/README.md`) still loads, through LeRobot's own loaders, and still acts the same.
Its `config.json` has the field names of before the config groups and renames (`calibration`,
`target_ema_decay`, ...): loading it exercises `config_compat`'s migration.

Reference: the actions saved next to it when it was written (fixed observation and flow noise).
Tolerance 1e-6 (post-processed action units, ranges ~2-3): the float32 round-off a different BLAS
build or thread count may cause, while any change to the architecture, the state-dict layout, the
(un)normalisation or the one-step decoder moves actions by far more.
"""

import json
from pathlib import Path

import pytest
import torch
from draccus.utils import ParsingError
from safetensors.torch import load_file

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.utils.import_utils import register_third_party_plugins

from lerobot_kanweflow.config_compat import OLD_INFERENCE_NAMES, OLD_NAMES

ARTIFACT = Path(__file__).resolve().parents[1] / "artifacts" / "kanweflow_tiny"


def load_policy():
    """As LeRobot's CLIs do: discover installed plugins, then resolve `type: kanweflow` from config.json."""
    register_third_party_plugins()
    config = PreTrainedConfig.from_pretrained(ARTIFACT)
    return get_policy_class(config.type).from_pretrained(ARTIFACT, config=config)


def load_config(directory: Path, config: dict) -> PreTrainedConfig:
    """`config` written as `directory`/config.json and read back as LeRobot's CLIs read it."""
    directory.mkdir(exist_ok=True)
    (directory / "config.json").write_text(json.dumps(config))
    register_third_party_plugins()
    return PreTrainedConfig.from_pretrained(directory)


def test_artifact_is_small_and_complete():
    files = {p.name: p.stat().st_size for p in ARTIFACT.iterdir()}
    assert {
        "config.json",
        "model.safetensors",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
        "fixtures.safetensors",
    } <= set(files), sorted(files)
    assert any(
        name.startswith("policy_preprocessor_step_") and name.endswith(".safetensors") for name in files
    )
    assert sum(files.values()) < 300 * 1024, files


def test_compat_checkpoint_loads_and_gives_the_saved_actions_for_the_saved_noise():
    policy = load_policy().eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ARTIFACT))
    fixtures = load_file(str(ARTIFACT / "fixtures.safetensors"))
    observation = {k: v for k, v in fixtures.items() if k.startswith("observation.")}
    expected = fixtures["expected_actions"]  # (n_action_steps, B, A)

    policy.reset()
    got = torch.stack(
        [
            post(policy.select_action(pre(dict(observation)), noise=fixtures["noise"]))
            for _ in range(expected.shape[0])
        ]
    )
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-6)


def test_compat_checkpoint_restores_online_and_target_weights_exactly():
    with pytest.warns(FutureWarning, match="target_ema_decay -> consistency_target_decay"):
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
    lists them), load into their new places, with a warning that names them."""
    flat = json.loads((ARTIFACT / "config.json").read_text())
    assert {"calibration", "cam_reduction"} <= flat.keys()
    flat.update(
        inference_backend="onnxruntime",
        onnx_path="exported.onnx",
        onnx_threads=3,
        compile_model=True,
        compile_mode="max-autotune",
        rtc_start_time=0.3,
        depth_calibration=None,
        depth_num_points=256,
        depth_sampling="random",
        depth_max_empty_frames=5,
        target_pass_thread=False,
    )
    with pytest.warns(FutureWarning, match="calibration -> channel_calibration, cam_reduction -> "):
        config = load_config(tmp_path / "old", flat)
    assert config.channel_calibration == flat["calibration"]
    assert config.channel_affinity_reduction == flat["cam_reduction"] != 4  # not the default: really read
    inference = config.inference
    assert (inference.backend, inference.onnx_path, inference.onnx_threads) == (
        "onnxruntime",
        "exported.onnx",
        3,
    )
    assert (config.compile_model, config.compile_mode) == (True, "max-autotune")
    assert inference.rtc_start_time == 0.3
    depth = config.depth
    assert (depth.calibration, depth.num_points, depth.sampling, depth.max_empty_frames) == (
        None,
        256,
        "random",
        5,
    )
    assert config.no_grad_thread is False
    (tmp_path / "new").mkdir()
    config._save_pretrained(tmp_path / "new")
    rewritten = json.loads((tmp_path / "new" / "config.json").read_text())
    assert not set(OLD_NAMES) & rewritten.keys()
    assert not set(OLD_INFERENCE_NAMES) & rewritten["inference"].keys()
    assert rewritten["inference"]["rtc_start_time"] == 0.3 and rewritten["type"] == "kanweflow"
    assert rewritten["compile_model"] is True and rewritten["compile_mode"] == "max-autotune"


def test_a_config_of_the_grouped_names_before_the_renames_loads_into_the_new_names(tmp_path):
    """`config.json` as the plugin wrote it before the acting settings moved into `inference` and the
    two EMAs got their names: `ema`, `target_ema_decay`, `num_inference_steps` and `clip_actions` at
    the top, `torch_compile`/`torch_compile_mode` inside `inference`."""
    (tmp_path / "now").mkdir()
    load_config(tmp_path / "artifact", json.loads((ARTIFACT / "config.json").read_text()))._save_pretrained(
        tmp_path / "now"
    )
    saved = json.loads((tmp_path / "now" / "config.json").read_text())
    renamed = ("acting_ema", "consistency_target_decay", "compile_model", "compile_mode")
    before = {k: v for k, v in saved.items() if k not in renamed}
    moved = ("num_inference_steps", "clip_actions")
    inference = {k: v for k, v in saved["inference"].items() if k not in moved}
    before.update(
        ema={**saved["acting_ema"], "enable": False, "power": 0.5},
        target_ema_decay=0.9,
        num_inference_steps=3,
        clip_actions=False,
        inference={**inference, "torch_compile": True, "torch_compile_mode": "reduce-overhead"},
    )
    with pytest.warns(FutureWarning, match="inference.torch_compile -> compile_model"):
        config = load_config(tmp_path / "before", before)
    assert (config.acting_ema.enable, config.acting_ema.power) == (False, 0.5)
    assert config.consistency_target_decay == 0.9
    assert (config.inference.num_inference_steps, config.inference.clip_actions) == (3, False)
    assert (config.compile_model, config.compile_mode) == (True, "reduce-overhead")


@pytest.mark.parametrize(
    "old, new, field",
    [
        ({"calibration": "bogus"}, {}, "channel_calibration"),
        # GroupKAN splits every width into `kan_groups`: 3 divides none of these, harmless without GroupKAN.
        ({"calibration": "group_kan"}, {"channel_calibration": "none", "kan_groups": 3}, "kan_groups"),
        ({"rtc_start_time": 0.999}, {}, "inference.rtc_start_time"),
        ({"num_inference_steps": 0}, {}, "inference.num_inference_steps"),
        ({"target_ema_decay": 1.5}, {}, "consistency_target_decay"),
        ({"inference_backend": "tensorrt"}, {}, "inference.backend"),
    ],
)
def test_an_old_name_with_a_bad_value_is_rejected_naming_its_field(tmp_path, old, new, field):
    """An old name's value goes through every check of its new field (and of the fields it constrains)."""
    config = {**json.loads((ARTIFACT / "config.json").read_text()), **new}
    for name in old:
        config.pop(OLD_NAMES[name][0][-1], None)
    config.update(old)
    # draccus reports the config's error as the cause of its own "Couldn't instantiate" error.
    with pytest.raises(ParsingError) as raised:
        load_config(tmp_path, config)
    assert isinstance(raised.value.__cause__, ValueError) and f"`{field}`" in str(raised.value.__cause__)


def test_a_new_name_given_beside_an_old_one_keeps_its_own_value(tmp_path):
    """`lerobot-eval --policy.path=<old checkpoint> --policy.channel_calibration=mlp`: the flag wins over
    the old name in the checkpoint's `config.json`."""
    register_third_party_plugins()
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "config.json").write_text((ARTIFACT / "config.json").read_text())
    with pytest.warns(FutureWarning, match="not used"):
        config = PreTrainedConfig.from_pretrained(
            tmp_path / "old", cli_overrides=["--channel_calibration=mlp"]
        )
    assert config.channel_calibration == "mlp"


def test_the_old_names_are_not_listed_by_help():
    import draccus

    from lerobot_kanweflow import KANWeFlowConfig

    listed = draccus.argparsing.ArgumentParser(KANWeFlowConfig).parser.format_help()
    assert "--channel_calibration" in listed and "--inference.num_inference_steps" in listed
    options = {word.strip("[]") for word in listed.split() if word.startswith(("--", "[--"))}
    assert not options & {f"--{name}" for name in OLD_NAMES}
    assert not options & {f"--inference.{name}" for name in OLD_INFERENCE_NAMES}
