"""Without the optional extras (`sim`: mujoco, metaworld, gymnasium-robotics; `export`: onnx,
onnxscript, onnxruntime; `async`: grpc; matplotlib) the plugin imports and registers without an error, the
policy builds, saves, loads and acts (with its processors), and the env types say which extra to install."""

import json
import subprocess
import sys
import textwrap

from lerobot_cli import policy_flags

SIM_MODULES = ("mujoco", "metaworld", "gymnasium_robotics")
OPTIONAL_MODULES = (*SIM_MODULES, "onnx", "onnxscript", "onnxruntime", "grpc", "matplotlib")

SCRIPT = textwrap.dedent(
    """
    import sys

    for name in {optional_modules!r}:
        sys.modules[name] = None  # `import name` now raises ImportError, as if it were not installed

    import json
    import logging
    from dataclasses import dataclass

    records = []

    class Keep(logging.Handler):
        def emit(self, record):
            records.append(record)

    logging.basicConfig(level=logging.INFO, handlers=[Keep()], force=True)

    import draccus
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.envs.factory import make_env, make_env_config
    from lerobot.policies.factory import get_policy_class
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    # LeRobot's plugin discovery, as every lerobot-* command runs it.
    register_third_party_plugins()
    errors = [r.getMessage() for r in records if r.levelno >= logging.ERROR]
    imported = [r.getMessage() for r in records if "lerobot_policy_kanweflow" in r.getMessage()]
    assert not errors, errors
    assert imported == ["Imported third-party plugin: lerobot_policy_kanweflow"], imported

    @dataclass
    class Cli:
        policy: PreTrainedConfig

    cfg = draccus.parse(config_class=Cli, args=["--policy.type=kanweflow", *{flags!r}]).policy
    cfg.input_features = {{
        "observation.state": PolicyFeature(FeatureType.STATE, (9,)),
        "observation.pointcloud": PolicyFeature(FeatureType.STATE, (32, 3)),
    }}
    cfg.output_features = {{"action": PolicyFeature(FeatureType.ACTION, (4,))}}
    policy_class = get_policy_class("kanweflow")
    policy_class(cfg).save_pretrained("policy")
    policy = policy_class.from_pretrained("policy").eval()
    preprocessor, postprocessor = make_pre_post_processors(policy.config)
    frame = {{"observation.state": torch.rand(9), "observation.pointcloud": torch.rand(32, 3)}}
    with torch.inference_mode():
        action = postprocessor(policy.select_action(preprocessor(frame)))
    assert action.shape == (1, 4) and torch.isfinite(action).all()

    messages = {{}}
    for env_type, extra in (("metaworld_pointcloud", {{}}), ("adroit_pointcloud", {{"include_depth": True}})):
        env_cfg = make_env_config(env_type, **extra)  # registered, and configurable
        for name, create in (("make_env", lambda: make_env(env_cfg, n_envs=1)),
                             ("make_task_env", lambda: env_cfg.make_task_env(env_cfg.all_tasks()[0]))):
            try:
                create()
            except ImportError as err:
                messages[f"{{env_type}}/{{name}}"] = str(err)
    from lerobot_kanweflow.envs.metaworld_pointcloud import MetaworldPointCloudEnv
    try:
        MetaworldPointCloudEnv("reach-v3")
    except ImportError as err:
        messages["MetaworldPointCloudEnv"] = str(err)
    print(json.dumps(messages))
    """
)


def test_policy_acts_and_envs_name_the_extra_without_simulator_packages(tmp_path):
    script = SCRIPT.format(optional_modules=OPTIONAL_MODULES, flags=policy_flags())
    # Run outside the checkout, as a user's script would: `python -c` puts the working directory on
    # sys.path, and the checkout's `*.egg-info` (left by `pip install -e .`) would be found as a second
    # copy of the distribution, so LeRobot would import the plugin twice.
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=tmp_path
    )
    assert out.returncode == 0, out.stderr[-4000:]
    messages = json.loads(out.stdout.strip().splitlines()[-1])
    assert sorted(messages) == sorted(
        [
            "metaworld_pointcloud/make_env",
            "metaworld_pointcloud/make_task_env",
            "adroit_pointcloud/make_env",
            "adroit_pointcloud/make_task_env",
            "MetaworldPointCloudEnv",
        ]
    )
    for where, message in messages.items():
        assert 'pip install "lerobot_policy_kanweflow[sim]"' in message, (where, message)
        assert "mujoco" in message, (where, message)
    assert "metaworld" in messages["metaworld_pointcloud/make_env"]
    assert "gymnasium_robotics" in messages["adroit_pointcloud/make_env"]
