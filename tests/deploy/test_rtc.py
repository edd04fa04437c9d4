"""Real-Time Chunking for a one-step flow: the kept prefix, the flow's start, the history, smoother boundaries."""

import math

import pytest
import tiny_policy
import torch
from torch import nn

from lerobot.policies.rtc import ActionQueue
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.rollout.inference.rtc import _normalize_prev_actions_length, supports_rtc_inference

from lerobot_kanweflow import KANWeFlowPolicy

STATE, POINTS, ACTION_DIM = 9, 64, 4
EXECUTION_HORIZON = 10  # LeRobot's RTCConfig default: the engine pads the leftover to this many rows


def make_policy(**overrides) -> KANWeFlowPolicy:
    return tiny_policy.make_policy(points=POINTS, **overrides)


def frame(seed: int) -> dict[str, torch.Tensor]:
    """One observation (1, ...) as LeRobot's RTC engine passes it (no time dim)."""
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": torch.rand(1, STATE, generator=g) * 2 - 1,
        "observation.pointcloud": torch.rand(1, POINTS, 3, generator=g) * 2 - 1,
    }


def leftover(rows: int, seed: int = 1) -> torch.Tensor:
    """A previous chunk's unexecuted actions (rows, A), padded with zero rows as LeRobot's engine pads them."""
    g = torch.Generator().manual_seed(seed)
    actions = torch.rand(rows, ACTION_DIM, generator=g) * 2 - 1
    return _normalize_prev_actions_length(actions, target_steps=EXECUTION_HORIZON)


def record_network_inputs(policy) -> list[tuple[torch.Tensor, torch.Tensor]]:
    inputs = []
    policy.acting_model.velocity_net.register_forward_pre_hook(
        lambda _, args: inputs.append((args[0].clone(), args[1].clone()))
    )
    return inputs


def test_lerobot_accepts_the_policy_for_rtc():
    assert supports_rtc_inference(make_policy())


@pytest.mark.parametrize("delay", [0, 1, 2, 3, 5])
def test_rtc_keeps_the_executed_prefix_exactly_with_one_network_evaluation(delay):
    policy = make_policy()
    calls = record_network_inputs(policy)
    prev = leftover(rows=3)
    chunk = policy.predict_action_chunk(frame(0), inference_delay=delay, prev_chunk_left_over=prev)
    assert chunk.shape == (1, policy.config.n_action_steps, ACTION_DIM)
    kept = min(delay, 3)
    assert torch.equal(chunk[0, :kept], prev[:kept])
    assert len(calls) == 1


def test_rtc_does_not_keep_the_engines_zero_padding():
    policy = make_policy()
    prev = leftover(rows=2)  # rows 2.. are padding
    chunk = policy.predict_action_chunk(frame(0), inference_delay=3, prev_chunk_left_over=prev)
    assert torch.equal(chunk[0, :2], prev[:2])
    assert (chunk[0, 2] != 0).all()


def test_rtc_flow_starts_from_the_partially_noised_previous_chunk():
    policy = make_policy()
    inputs = record_network_inputs(policy)
    cfg = policy.config
    noise = torch.randn(1, cfg.horizon, ACTION_DIM)
    prev = leftover(rows=2)
    policy.predict_action_chunk(frame(0), noise=noise, inference_delay=1, prev_chunk_left_over=prev)
    # horizon 4, executed window [1, 4): chunk step 0 is before the window (first leftover action),
    # steps 1, 2 take the two leftover actions, step 3 is past them (last leftover action).
    assert cfg.horizon == 4 and cfg.executed_window == (1, 4)
    guess = torch.stack([prev[0], prev[0], prev[1], prev[1]])[None]
    t0 = cfg.inference.rtc_start_time
    start, time = inputs[0]
    torch.testing.assert_close(start, (1 - t0) * noise + t0 * guess, rtol=0, atol=1e-6)
    assert torch.equal(time, torch.full((1,), t0))

    policy.predict_action_chunk(frame(0), noise=noise)  # no previous chunk: pure noise at t = eps
    start, time = inputs[1]
    assert torch.equal(start, noise) and torch.equal(time, torch.full((1,), cfg.time_eps))


def test_rtc_prefix_must_match_the_action_dim():
    with pytest.raises(ValueError, match="prev_chunk_left_over"):
        make_policy().predict_action_chunk(
            frame(0), inference_delay=1, prev_chunk_left_over=torch.ones(3, ACTION_DIM + 1)
        )


def test_frames_build_the_observation_history_like_select_action():
    """A frame joins the history (the first fills it); the same frame again (the RTC engine planning
    twice in one control tick) does not; the chunk is the one of the stacked window."""
    policy = make_policy()
    noise = torch.randn(1, policy.config.horizon, ACTION_DIM)
    first, second = frame(0), frame(1)

    def window(*frames):
        return {k: torch.stack([f[k] for f in frames], dim=1) for k in first}

    assert torch.equal(
        policy.predict_action_chunk(first, noise=noise),
        policy.predict_action_chunk(window(first, first), noise=noise),
    )
    assert torch.equal(
        policy.predict_action_chunk(second, noise=noise),
        policy.predict_action_chunk(window(first, second), noise=noise),
    )
    # The same frame again: planning twice in one tick leaves the history (first, second).
    assert torch.equal(
        policy.predict_action_chunk(second, noise=noise),
        policy.predict_action_chunk(window(first, second), noise=noise),
    )
    policy.reset()
    assert torch.equal(
        policy.predict_action_chunk(second, noise=noise),
        policy.predict_action_chunk(window(second, second), noise=noise),
    )


class ChunkOffsetFlowMap(nn.Module):
    """A velocity field whose one Euler step to t = 1 is the exact flow map of known Gaussian chunks.

    Data: a_1 = m + c 1_T per action dim, one offset c ~ N(0, s^2) shared by the T steps of a chunk (a
    smooth chunk; chunks differ by their offset, as samples of a multimodal policy do). Its covariance
    s^2 1 1^T has eigenvalue lam = T s^2 along u = 1_T / sqrt(T) and 0 across, and the straight path
    a_t = (1 - t) a_0 + t a_1 has the Gaussian marginal N(t m, (1 - t)^2 I + t^2 Sigma). The flow map from
    t to 1 keeps only the u-component, scaled by sqrt(lam) / sigma_t, sigma_t^2 = (1 - t)^2 + t^2 lam:
        f(a_t, t) = m + u sqrt(lam) / sigma_t u^T (a_t - t m),   v(a_t, t) = (f - a_t) / (1 - t).
    Without RTC, consecutive chunks have independent offsets: the boundary jump has variance 2 s^2.
    With RTC from the previous chunk c_old at t0, a_t0 is again distributed as the path marginal, so the
    new chunk is an exact sample whose offset has correlation rho = t0 sqrt(lam) / sigma_t0 with c_old:
    the jump variance is 2 s^2 (1 - rho). The observation is ignored, so the answer does not depend on it.
    """

    def __init__(self, mean: torch.Tensor, std: float, horizon: int):
        super().__init__()
        self.register_buffer("mean", mean)
        self.lam = horizon * std**2
        self.u = torch.full((horizon,), horizon**-0.5)

    def forward(self, a_t, t, condition):
        t3 = t[:, None, None]
        along_u = torch.einsum("t,bta->ba", self.u, a_t - t3 * self.mean)
        sigma = torch.sqrt((1 - t) ** 2 + t**2 * self.lam)
        f = (
            self.mean
            + self.u[None, :, None] * (math.sqrt(self.lam) / sigma)[:, None, None] * along_u[:, None, :]
        )
        return (f - a_t) / (1 - t3)

    def expected_jump_ratio(self, t0: float) -> float:
        rho = t0 * math.sqrt(self.lam) / math.sqrt((1 - t0) ** 2 + t0**2 * self.lam)
        return math.sqrt(1 - rho)


def run_chunks_on_the_robot(policy, robot, rtc: bool, chunks: int, delay: int, seed: int) -> torch.Tensor:
    """LeRobot's RTC engine loop at a fixed inference delay, on the sim robot: returns the boundary jumps.

    Each chunk is planned from the robot's current observation when one action is left in LeRobot's
    `ActionQueue`; the robot executes `delay` queued actions while it is computed, then the queue
    merges it (dropping its first `delay` steps), as `RTCInferenceEngine` does. Jump: the first action
    of the new chunk the robot executes minus the last one it executed before, (chunks - 1, A).
    """
    from lerobot_kanweflow.robots.metaworld_sim_robot import STATE_NAMES

    torch.manual_seed(seed)
    policy.reset()
    queue = ActionQueue(RTCConfig(execution_horizon=EXECUTION_HORIZON))
    executed, boundaries = [], []

    def execute(action):
        if action is not None:
            robot.send_action(dict(zip(robot.action_features, action.tolist(), strict=True)))
            executed.append(action)

    for _ in range(chunks):
        obs = robot.get_observation()
        observation = {
            "observation.state": torch.tensor([[obs[k] for k in STATE_NAMES]]),
            "observation.pointcloud": torch.from_numpy(obs["pointcloud"])[None],
        }
        prev, index_before = queue.get_left_over(), queue.get_action_index()
        if prev is not None:
            prev = _normalize_prev_actions_length(prev, target_steps=EXECUTION_HORIZON)
        chunk = policy.predict_action_chunk(
            observation, inference_delay=delay, prev_chunk_left_over=prev if rtc else None
        )[0]
        for _ in range(delay):
            execute(queue.get())
        queue.merge(chunk, chunk, delay, index_before)
        boundaries.append(len(executed))
        while queue.qsize() > 1:
            execute(queue.get())
    executed = torch.stack(executed)
    return torch.stack([executed[b] - executed[b - 1] for b in boundaries[1:]])


def test_chunk_boundaries_are_smoother_with_rtc_on_the_sim_robot(tmp_path):
    pytest.importorskip("metaworld")
    from deploy_helpers import sim_robot_config

    from lerobot.robots import make_robot_from_config

    policy = make_policy()
    horizon = policy.config.horizon
    field = ChunkOffsetFlowMap(mean=torch.tensor([0.2, -0.1, 0.0, 0.3]), std=0.4, horizon=horizon)
    policy.acting_model.velocity_net = field
    robot = make_robot_from_config(
        sim_robot_config(tmp_path, use_rgb=False, use_depth=False, pointcloud=True)
    )
    robot.connect()
    try:
        plain = run_chunks_on_the_robot(policy, robot, rtc=False, chunks=41, delay=1, seed=0)
        smooth = run_chunks_on_the_robot(policy, robot, rtc=True, chunks=41, delay=1, seed=0)
    finally:
        robot.disconnect()

    def rms(jumps):
        return jumps.square().mean().sqrt().item()

    ratio = rms(smooth) / rms(plain)
    expected = field.expected_jump_ratio(
        policy.config.inference.rtc_start_time
    )  # 0.61 for s = 0.4, T = 4, t0 = 0.5
    # 160 jumps per run: each RMS has a relative standard error of about 6%, the ratio about 8%.
    assert ratio < 0.8, (ratio, expected)
    assert abs(ratio - expected) < 0.15, (ratio, expected)


def test_a_negative_inference_delay_is_refused():
    with pytest.raises(ValueError, match="inference_delay"):
        make_policy().predict_action_chunk(frame(0), inference_delay=-1)
