"""`python -m benchmarks.diagnostics.expert_gap`: a saved policy acting as lerobot-eval runs it, the expert asked at every step."""

import numpy as np
import pytest
import torch

pytest.importorskip("metaworld")

from tiny_policy import POINTS, save_checkpoint  # noqa: E402

from benchmarks.diagnostics import expert_gap  # noqa: E402
from lerobot_kanweflow.envs.configs import MetaworldPointCloudEnvConfig  # noqa: E402

TASK = "push-wall-v3"


def small_env(episode_length: int):
    config = MetaworldPointCloudEnvConfig(
        task=TASK, episode_length=episode_length, num_points=POINTS, image_size=64
    )
    return config, config.make_task_env(TASK), config.make_expert(TASK)


def test_the_expert_following_itself_has_no_gap_and_its_own_success():
    config, env, expert = small_env(episode_length=200)
    try:
        episode = expert_gap.follow(
            env, lambda _: np.clip(expert(env), -1, 1), expert, seed=1000, near_m=0.04
        )
    finally:
        env.close()
    assert episode["success"] and episode["object_moved"]
    assert episode["gap_far"] == 0.0 and episode["gap_near"] == 0.0 and episode["grip_agreement"] == 1.0
    assert episode["closest_xy_m"] <= 0.04


def test_a_still_hand_leaves_the_expert_by_what_the_expert_wants_at_each_step():
    # The reference: a plain loop of zero actions, asking the expert at each step. The hand stays far
    # from the object, nothing moves, and the gap is the mean magnitude of the expert's actions.
    config, env, expert = small_env(episode_length=5)
    try:
        env.reset(seed=1000)
        wanted = []
        for _ in range(5):
            wanted.append(np.clip(expert(env), -1, 1))
            env.step(np.zeros(4, np.float32))
        episode = expert_gap.follow(env, lambda _: np.zeros(4, np.float32), expert, seed=1000, near_m=0.04)
    finally:
        env.close()
    wanted = np.stack(wanted)
    assert episode["steps"] == 5 and not episode["success"] and not episode["object_moved"]
    assert episode["gap_near"] is None
    assert episode["gap_far"] == pytest.approx(np.abs(wanted[:, :3]).mean(axis=1).mean(), rel=1e-6)
    assert episode["grip_agreement"] == pytest.approx((np.sign(wanted[:, 3]) == 0).mean())


def test_the_checkpoint_acts_as_lerobot_eval_runs_it(tmp_path):
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.scripts.lerobot_eval import rollout

    from lerobot_kanweflow import KANWeFlowPolicy

    save_checkpoint(tmp_path)
    config, env, expert = small_env(episode_length=7)
    act, reset = expert_gap.checkpoint_actor(tmp_path, config)
    ours = []
    try:
        torch.manual_seed(0)
        reset()
        expert_gap.follow(env, lambda obs: ours.append(act(obs)) or ours[-1], expert, seed=1000, near_m=0.04)
    finally:
        env.close()

    # The reference: LeRobot's own rollout of the same checkpoint on a vector env of one, same seed.
    loaded = KANWeFlowPolicy.from_pretrained(tmp_path).eval()
    pre, post = make_pre_post_processors(loaded.config, pretrained_path=str(tmp_path))
    env_pre, env_post = make_env_pre_post_processors(env_cfg=config, policy_cfg=loaded.config)
    vec = make_env(config, n_envs=1)[TASK][0]
    try:
        torch.manual_seed(0)
        theirs = rollout(vec, loaded, env_pre, env_post, pre, post, seeds=[1000])["action"][0]
    finally:
        vec.close()
    assert len(ours) == 7
    torch.testing.assert_close(torch.from_numpy(np.stack(ours)), theirs[:7], rtol=0, atol=1e-6)


def test_the_command_prints_the_expert_and_the_policy_and_refuses_a_wrong_checkpoint(tmp_path, capsys):
    save_checkpoint(tmp_path)
    results = expert_gap.main(
        [
            f"--checkpoint={tmp_path}",
            f"--task={TASK}",
            "--episodes=2",
            "--episode_length=3",
            f"--num_points={POINTS}",
        ]
    )
    assert [len(results[name]) for name in ("expert", "policy")] == [2, 2]
    assert all(e["steps"] == 3 for e in results["expert"] + results["policy"])
    out = capsys.readouterr().out
    assert "| expert | 0/2 |" in out and "| policy | 0/2 |" in out
    with pytest.raises(SystemExit, match="--checkpoint: no config.json"):
        expert_gap.main([f"--checkpoint={tmp_path / 'missing'}", f"--task={TASK}"])


def test_the_first_moves_correlation_is_pearsons_r_across_episodes():
    wanted = [0.1, -0.5, 0.3, 0.9]

    def episodes(ours):
        return [
            {"first_action": [a, 0.0, 0, 0], "first_wanted": [w, 0.2, 0, 0]}
            for a, w in zip(ours, wanted, strict=True)
        ]

    assert expert_gap.first_move_correlation(episodes([2 * w + 1 for w in wanted]), 0) == pytest.approx(1.0)
    assert expert_gap.first_move_correlation(episodes([-w for w in wanted]), 0) == pytest.approx(-1.0)
    assert expert_gap.first_move_correlation(episodes([1.0, 2.0, 1.0, 2.0]), 0) == pytest.approx(
        np.corrcoef([1.0, 2.0, 1.0, 2.0], wanted)[0, 1]
    )
    assert expert_gap.first_move_correlation(episodes(wanted), 1) is None  # both constant on y
