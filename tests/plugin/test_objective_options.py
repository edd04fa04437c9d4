"""The objective's options at the policy level: time-sampling rule, consistency target, reduction, and
loss logs that LeRobot's own training step prints readably."""

import math
import re

import pytest
import tiny_policy
import torch

from lerobot_kanweflow import KANWeFlowConfig, KANWeFlowPolicy

POINTS, STATE, ACTION_DIM = 32, 9, 4
TERMS = ("cfm_loss", "endpoint_loss", "velocity_loss", "acr_loss")


def make_policy(**overrides) -> KANWeFlowPolicy:
    return tiny_policy.make_policy(points=POINTS, **overrides).train()


def training_batch(batch=4, seed=0, n_obs=2, horizon=4):
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": torch.rand(batch, n_obs, STATE, generator=g) * 2 - 1,
        "observation.pointcloud": torch.rand(batch, n_obs, POINTS, 3, generator=g) * 2 - 1,
        "action": torch.rand(batch, horizon, ACTION_DIM, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(batch, horizon, dtype=torch.bool),
    }


def record_velocity_calls(policy):
    """(module name, time input, output) of every velocity-network call of the online and target models."""
    calls = []
    for name, model in (("online", policy.model), ("target", policy.target_model)):
        if model is None:
            continue
        model.velocity_net.register_forward_hook(
            lambda module, inputs, output, name=name: calls.append((name, inputs[1].detach().clone(), output))
        )
    return calls


@pytest.mark.parametrize(
    "field, value",
    [("time_sampling", "uniform"), ("consistency_target", "frozen"), ("loss_reduction", "sum")],
)
def test_bad_objective_options_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        KANWeFlowConfig(**{field: value})


def test_objective_defaults_are_the_papers_rule_with_an_ema_target_and_per_element_means():
    config = KANWeFlowConfig()
    assert (config.time_sampling, config.consistency_target, config.loss_reduction) == (
        "paper",
        "ema",
        "mean",
    )


@pytest.mark.parametrize("time_sampling", ["paper", "flowpolicy"])
def test_the_time_sampling_rule_reaches_the_network(time_sampling):
    policy = make_policy(time_sampling=time_sampling)
    calls = record_velocity_calls(policy)
    torch.manual_seed(1)
    policy.forward(training_batch(batch=1024))
    t = next(times for name, times, _ in calls if name == "online")
    # mu_i never draws t within dt of a segment end; FlowPolicy's U[eps, 1) does (about 2% of t).
    near_an_end = ((t > 0.49) & (t <= 0.5)) | (t > 0.99)
    assert near_an_end.any() == (time_sampling == "flowpolicy")
    assert t.min() >= policy.config.time_eps and t.max() <= 1.0


def test_online_target_differentiates_the_online_model_through_both_branches():
    policy = make_policy(consistency_target="online")
    calls = record_velocity_calls(policy)
    loss, _ = policy.forward(training_batch())
    assert [name for name, _, _ in calls] == ["online", "online"]
    (online_t, _), (target_t, target_output) = [(t, out) for _, t, out in calls]
    torch.testing.assert_close(target_t, online_t + policy.config.delta_t)
    (grad,) = torch.autograd.grad(loss, target_output)
    assert grad.abs().sum() > 0


def test_ema_target_runs_the_target_model_without_gradients():
    policy = make_policy()
    calls = record_velocity_calls(policy)
    policy.forward(training_batch())
    # The two passes may run at the same time (`no_grad_thread`), so in either order.
    outputs = {name: output for name, _, output in calls}
    assert sorted(name for name, _, _ in calls) == ["online", "target"]
    assert outputs["online"].requires_grad and not outputs["target"].requires_grad


def test_the_online_target_keeps_no_target_copy_and_its_checkpoint_none_either(tmp_path):
    from lerobot_kanweflow import KANWeFlowPolicy

    policy = make_policy(consistency_target="online")
    assert policy.target_model is None
    assert not any(k.startswith("target_model.") for k in policy.state_dict())
    with torch.no_grad():
        for p in policy.model.parameters():
            p.add_(1.0)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    policy.update()
    # Only the acting EMA moves (its first update copies the online weights).
    moved = {k for k, v in policy.state_dict().items() if not torch.equal(v, before[k])}
    assert moved and all(k.startswith("ema_model.") or k == "ema_updates" for k in moved)
    directory = tmp_path / "pretrained_model"
    policy.save_pretrained(directory)
    assert not (tmp_path / "training_state" / "kanweflow_ema_target.safetensors").exists()
    loaded = KANWeFlowPolicy.from_pretrained(directory)
    assert loaded.target_model is None and loaded.state_dict().keys() == policy.state_dict().keys()


def test_paper_reduction_scales_each_term_by_the_elements_its_norm_sums():
    logs = {}
    for reduction in ("mean", "paper"):
        policy = make_policy(loss_reduction=reduction)
        torch.manual_seed(2)
        logs[reduction] = {k: 10 ** policy.forward(training_batch())[1][f"log10_{k}"] for k in TERMS}
    horizon = policy.config.horizon
    for term, elements in (
        ("endpoint_loss", horizon * ACTION_DIM),
        ("velocity_loss", horizon * ACTION_DIM),
        ("acr_loss", ACTION_DIM),
    ):
        assert logs["paper"][term] == pytest.approx(elements * logs["mean"][term], rel=1e-5)


def lerobot_training_step(policy, batch):
    """One step through LeRobot's own `update_policy`, logged by its `MetricsTracker`; the printed line."""
    from accelerate import Accelerator

    from lerobot.scripts.lerobot_train import update_policy
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    meters = {
        "loss": AverageMeter("loss", ":.3f"),
        "grad_norm": AverageMeter("grdn", ":.3f"),
        "lr": AverageMeter("lr", ":0.1e"),
        "update_s": AverageMeter("updt_s", ":.3f"),
    }
    tracker = MetricsTracker(batch_size=4, num_frames=100, num_episodes=2, metrics=meters)
    optimizer = torch.optim.SGD(policy.parameters(), lr=0.0)
    tracker, _ = update_policy(tracker, policy, batch, optimizer, 10.0, Accelerator(cpu=True))
    return str(tracker)


def printed(line: str, key: str) -> float:
    match = re.search(rf"(?:^| ){re.escape(key)}:(\S+)", line)
    assert match, f"{key} not in {line!r}"
    return float(match.group(1))


def test_lerobot_prints_the_small_consistency_terms_readably():
    """Terms of the size they reach during training (docs/objective.md) keep three significant digits
    in the line `lerobot-train` prints; their raw values would print as 0.000 / 0.001."""
    policy = make_policy()
    sizes = {
        "loss": 0.0174,
        "cfm_loss": 4.04e-4,
        "endpoint_loss": 4.03e-4,
        "velocity_loss": 1.27e-3,
        "acr_loss": 0.0170,
    }
    objective_loss = policy.objective.pair_loss
    policy.objective.pair_loss = lambda *args, **kwargs: (objective_loss(*args, **kwargs)[0], dict(sizes))
    line = lerobot_training_step(policy, training_batch())
    for term in TERMS:
        assert 10 ** printed(line, f"log10_{term}") == pytest.approx(sizes[term], rel=2e-3), line


def test_lerobot_prints_the_real_terms_of_a_training_step():
    policy = make_policy()
    raw = {}
    objective_loss = policy.objective.pair_loss

    def recording_loss(*args, **kwargs):
        loss, logs = objective_loss(*args, **kwargs)
        raw.update(logs)
        return loss, logs

    policy.objective.pair_loss = recording_loss
    line = lerobot_training_step(policy, training_batch())
    assert printed(line, "loss") == pytest.approx(raw["loss"], abs=5e-4)
    for term in TERMS:
        assert printed(line, f"log10_{term}") == pytest.approx(math.log10(raw[term]), abs=5e-4), line
