"""End to end with LeRobot's own tools: `lerobot-train --policy.type=kanweflow`, then `lerobot-eval`.

Both run as subprocesses exactly as a user would type them (no extra discovery flags), on a tiny
LeRobotDataset the test records itself.
"""

import json
import shutil

import numpy as np
import pytest
import torch
from lerobot_cli import BIN, run, train_flags
from safetensors.torch import load_file, save_file


@pytest.fixture(scope="module")
def trained_checkpoint(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "run"
    run([BIN / "lerobot-train", *train_flags(tiny_dataset, out, steps=6, batch_size=4, save_freq=6)])
    return out / "checkpoints" / "last" / "pretrained_model"


def test_lerobot_train_writes_a_loadable_checkpoint(trained_checkpoint, tiny_dataset):
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_kanweflow import KANWeFlowPolicy

    files = {p.name for p in trained_checkpoint.iterdir()}
    assert {
        "config.json",
        "model.safetensors",
        "train_config.json",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    } <= files
    assert json.loads((trained_checkpoint / "config.json").read_text())["type"] == "kanweflow"

    policy = KANWeFlowPolicy.from_pretrained(trained_checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(trained_checkpoint))
    frame = tiny_dataset[0]
    obs = {k: frame[k] for k in policy.config.input_features}
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 4) and torch.isfinite(action).all()
    # Post-processed actions are in the dataset's action range (normalised actions are clipped to [-1, 1]).
    stats = tiny_dataset.meta.stats["action"]
    assert (action >= torch.as_tensor(stats["min"]) - 1e-4).all() and (
        action <= torch.as_tensor(stats["max"]) + 1e-4
    ).all()


# A fixed action for the oracle checkpoint below, inside Meta-World's action box [-1, 1]^4.
CONSTANT_ACTION = (0.6, -0.4, 0.3, 1.0)
EPISODE_LENGTH, EPISODES = 12, 2


def constant_action_checkpoint(checkpoint, destination):
    """A copy of `checkpoint` whose action statistics have min = max = CONSTANT_ACTION: the unnormaliser
    then maps every network output to CONSTANT_ACTION, so the rollouts are known without the policy's noise."""
    shutil.copytree(checkpoint, destination)
    [state_file] = destination.glob("policy_postprocessor_step_*_unnormalizer_processor.safetensors")
    stats = load_file(str(state_file))
    stats["action.min"], stats["action.max"] = torch.tensor(CONSTANT_ACTION), torch.tensor(CONSTANT_ACTION)
    save_file(stats, str(state_file))
    return destination


def reference_rollout(env_cfg, seed: int) -> tuple[float, bool]:
    """(sum of rewards, success) of one episode of CONSTANT_ACTION in the env, by a plain loop."""
    from lerobot.envs.factory import make_env

    [vector_env] = [env for group in make_env(env_cfg, n_envs=1).values() for env in group.values()]
    try:
        vector_env.reset(seed=[seed])
        total, success = 0.0, False
        for _ in range(EPISODE_LENGTH):
            _, reward, terminated, truncated, info = vector_env.step(
                np.array([CONSTANT_ACTION], dtype=np.float32)
            )
            total += float(reward[0])
            success |= bool(np.asarray(info["is_success"])[0])
            if terminated[0] or truncated[0]:
                break
        return total, success
    finally:
        vector_env.close()


def test_lerobot_eval_reports_the_rewards_of_the_actions_the_checkpoint_takes(trained_checkpoint, tmp_path):
    """`lerobot-eval` loads the plugin checkpoint, runs it through its processors in the point-cloud env and
    reports per-episode rewards and success equal to a plain loop's for the same actions and seeds."""
    pytest.importorskip("metaworld")
    from lerobot_kanweflow.envs.configs import MetaworldPointCloudEnvConfig

    checkpoint = constant_action_checkpoint(trained_checkpoint, tmp_path / "oracle")
    out = tmp_path / "eval"
    run(
        [
            BIN / "lerobot-eval",
            f"--policy.path={checkpoint}",
            "--env.type=metaworld_pointcloud",
            "--env.task=reach-v3",
            f"--env.episode_length={EPISODE_LENGTH}",
            f"--eval.n_episodes={EPISODES}",
            "--eval.batch_size=1",
            "--policy.device=cpu",
            "--seed=1000",
            f"--output_dir={out}",
        ]
    )
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == EPISODES, info["overall"]
    [task] = info["per_task"]
    metrics = task["metrics"]
    env_cfg = MetaworldPointCloudEnvConfig(task="reach-v3", episode_length=EPISODE_LENGTH)
    # With --eval.batch_size=1, episode i is reset with seed `--seed` + i (lerobot_eval.eval_policy).
    expected = [reference_rollout(env_cfg, 1000 + i) for i in range(EPISODES)]
    assert metrics["sum_rewards"] == pytest.approx([total for total, _ in expected], rel=1e-5, abs=1e-5)
    assert metrics["successes"] == [success for _, success in expected]
    assert info["overall"]["pc_success"] == pytest.approx(100 * sum(s for _, s in expected) / EPISODES)
