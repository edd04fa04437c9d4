"""`lerobot-rollout` on the sim robot with a tiny checkpoint trained by `lerobot-train`: sync and RTC.

The subprocesses run the command a user types (LeRobot's `main()` through `rollout_probe.py`, which
counts chunks and network evaluations); the in-process runs drive LeRobot's own inference engines
tick by tick (as its base strategy does) and count the network evaluations and the actions sent.
"""

import math
import time
from threading import Event

import pytest
from deploy_helpers import image_checkpoint, rollout

pytest.importorskip("metaworld")


def test_lerobot_rollout_sync(tmp_path):
    log, counts = rollout(image_checkpoint(), tmp_path)
    assert counts["chunks"] > 0 and counts["network"] == counts["chunks"], counts
    # The default teardown drives the robot back to its start pose through `.pos` targets.
    assert "Returning robot to initial position" in log
    assert "Could not return to initial position" not in log, log[-6000:]


def test_lerobot_rollout_rtc(tmp_path):
    log, counts = rollout(
        image_checkpoint(),
        tmp_path,
        "--inference.type=rtc",
        "--inference.queue_threshold=1",
        "--return_to_initial_position=false",
    )
    assert counts["chunks"] > 0 and counts["network"] == counts["chunks"], counts
    assert "RTC inference thread started" in log
    assert "RTC inference error" not in log and "Fatal error in RTC thread" not in log, log[-6000:]


def rollout_context(checkpoint, tmp_path, inference, task: str = ""):
    from deploy_helpers import sim_robot_config

    from lerobot.configs import PreTrainedConfig
    from lerobot.rollout import RolloutConfig, build_rollout_context

    policy_config = PreTrainedConfig.from_pretrained(checkpoint)
    policy_config.pretrained_path = str(checkpoint)
    cfg = RolloutConfig(
        robot=sim_robot_config(tmp_path, use_depth=False),
        policy=policy_config,
        inference=inference,
        fps=10,
        device="cpu",
        task=task,
    )
    return build_rollout_context(cfg, Event())


def count_calls(ctx):
    """Count network evaluations, `predict_action_chunk` calls and actions sent during a run."""
    policy, robot = ctx.policy.policy, ctx.hardware.robot_wrapper.inner
    counts = {"network": 0, "chunks": 0, "actions": 0}

    def counted(key, function):
        def wrapper(*args, **kwargs):
            counts[key] += 1
            return function(*args, **kwargs)

        return wrapper

    policy.acting_model.velocity_net.register_forward_hook(
        lambda *_: counts.__setitem__("network", counts["network"] + 1)
    )
    policy.predict_action_chunk = counted("chunks", policy.predict_action_chunk)
    robot.send_action = counted("actions", robot.send_action)
    return counts


def run_ticks(ctx, ticks: int, fps: float = 10.0):
    """LeRobot's base-strategy control loop for a fixed number of ticks."""
    from lerobot.rollout.strategies.core import send_next_action
    from lerobot.utils.action_interpolator import ActionInterpolator

    engine, robot = ctx.policy.inference, ctx.hardware.robot_wrapper
    interpolator = ActionInterpolator(multiplier=1)
    engine.reset()
    engine.start()
    engine.resume()
    try:
        for _ in range(ticks):
            start = time.perf_counter()
            obs = robot.get_observation()
            engine.notify_observation(obs)
            send_next_action(obs, obs, ctx, interpolator)
            time.sleep(max(0.0, 1 / fps - (time.perf_counter() - start)))
    finally:
        engine.stop()
        robot.inner.disconnect()


def test_sync_inference_evaluates_the_network_once_per_chunk(tmp_path):
    from lerobot.rollout.inference import SyncInferenceConfig

    ctx = rollout_context(image_checkpoint(), tmp_path, SyncInferenceConfig())
    counts = count_calls(ctx)
    run_ticks(ctx, ticks=10)
    n_action_steps = ctx.policy.policy.config.n_action_steps
    assert counts["actions"] == 10
    assert counts["chunks"] == counts["network"] == math.ceil(10 / n_action_steps)


def test_rtc_inference_evaluates_the_network_once_per_chunk(tmp_path):
    from lerobot.rollout.inference import RTCInferenceConfig

    ctx = rollout_context(image_checkpoint(), tmp_path, RTCInferenceConfig(queue_threshold=1))
    counts = count_calls(ctx)
    run_ticks(ctx, ticks=15)
    assert counts["chunks"] >= 2 and counts["actions"] >= 5, counts
    assert counts["network"] == counts["chunks"], counts


def test_a_task_conditioned_policy_acts_on_the_rollout_task_and_refuses_another(tmp_path):
    """`lerobot-rollout --task=...` reaches the policy's task step, sync and RTC: the trained task acts, another
    is refused."""
    from deploy_helpers import task_conditioned_image_checkpoint

    from lerobot.rollout.inference import RTCInferenceConfig, SyncInferenceConfig

    checkpoint = task_conditioned_image_checkpoint()
    ctx = rollout_context(checkpoint, tmp_path / "known", SyncInferenceConfig(), task="reach")
    counts = count_calls(ctx)
    run_ticks(ctx, ticks=4)
    assert counts["actions"] == 4 and counts["network"] >= 1, counts
    ctx = rollout_context(checkpoint, tmp_path / "rtc", RTCInferenceConfig(queue_threshold=1), task="reach")
    counts = count_calls(ctx)
    run_ticks(ctx, ticks=8)
    assert counts["network"] >= 1 and counts["actions"] >= 3, counts
    ctx = rollout_context(checkpoint, tmp_path / "unknown", SyncInferenceConfig(), task="push")
    with pytest.raises(
        ValueError, match=r"'push' is not one this policy was trained on; it knows \['reach'\]"
    ):
        run_ticks(ctx, ticks=1)


@pytest.mark.slow
def test_lerobot_rollout_with_torch_compile(tmp_path):
    """`--use_torch_compile=true`: compile_model plus LeRobot's own wrapper; minutes of compiling on a CPU."""
    rollout(image_checkpoint(), tmp_path, "--use_torch_compile=true", "--return_to_initial_position=false")
