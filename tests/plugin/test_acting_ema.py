"""The acting EMA (`--policy.acting_ema.*`): DP3/FlowPolicy's `ema_model`, what the policy acts with and
saves.

References: the decay schedule of diffusers' `EMAModel` (DP3's and FlowPolicy's `update_after_step 0,
inv_gamma 1, power 0.75, max 0.9999`) written out by hand, and a plain per-parameter loop of
ema = decay * ema + (1 - decay) * online.
"""

import pytest
import torch
from safetensors.torch import load_file
from tiny_policy import fixed_noise, make_policy, observations, training_batch

from lerobot_kanweflow import KANWeFlowPolicy
from lerobot_kanweflow.configuration_kanweflow import ActingEMAConfig
from lerobot_kanweflow.model.ema import warmup_decay


def train_steps(policy, steps: int, seed: int = 0, lr: float = 1e-2):
    optimizer = torch.optim.SGD(policy.get_optim_params(), lr=lr)
    policy.train()
    for step in range(steps):
        loss, _ = policy.forward(training_batch(seed=seed + step))
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        policy.update()
    return optimizer


def test_the_decay_schedule_is_the_anchors_warm_up():
    # s = k - 1: the first two updates copy the online weights, then 1 - (1 + s)^-0.75.
    assert [warmup_decay(k) for k in (0, 1)] == [0.0, 0.0]
    assert warmup_decay(2) == pytest.approx(1 - 2**-0.75)  # 0.405
    assert warmup_decay(10) == pytest.approx(1 - 10**-0.75)  # 0.822
    assert warmup_decay(10_001) == pytest.approx(0.999, abs=1e-6)  # the anchors' "0.999 at 10K steps"
    assert warmup_decay(10**9) == 0.9999  # clipped to max_decay
    late = {"update_after_step": 5, "inv_gamma": 2.0, "power": 0.5, "min_decay": 0.3}
    assert warmup_decay(6, **late) == 0.0
    assert warmup_decay(7, **late) == pytest.approx(max(0.3, 1 - 1.5**-0.5))
    # The config's defaults are the schedule's.
    defaults = ActingEMAConfig()
    assert (
        defaults.update_after_step,
        defaults.inv_gamma,
        defaults.power,
        defaults.min_decay,
        defaults.max_decay,
    ) == (0, 1.0, 0.75, 0.0, 0.9999)


def test_the_ema_follows_a_plain_loop_over_the_parameters():
    policy = make_policy()
    expected = {name: p.detach().clone() for name, p in policy.model.named_parameters()}
    optimizer = torch.optim.SGD(policy.get_optim_params(), lr=1e-2)
    policy.train()
    for k in range(5):
        loss, _ = policy.forward(training_batch(seed=k))
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        policy.update()
        s = k - 1
        decay = 0.0 if s <= 0 else 1 - (1 + s) ** -0.75
        for name, p in policy.model.named_parameters():
            expected[name] = decay * expected[name] + (1 - decay) * p.detach()
    assert int(policy.ema_updates) == 5
    ema = dict(policy.ema_model.named_parameters())
    for name, value in expected.items():
        torch.testing.assert_close(ema[name], value, rtol=0, atol=1e-6)
    # Five real steps: the average is not the online weights any more.
    assert any(not torch.equal(ema[n], p) for n, p in policy.model.named_parameters())


def test_the_policy_acts_with_the_ema_and_with_the_online_weights_when_it_is_off():
    policy = make_policy()
    train_steps(policy, 4)
    policy.eval()
    obs, noise = observations(), fixed_noise()
    start, stop = policy.config.executed_window

    def one_step(model):
        with torch.no_grad():
            eps = policy.config.time_eps
            velocity = model.velocity(noise, torch.full((2,), eps), model.encode(obs))
            return (noise + (1 - eps) * velocity).clamp(-1, 1)[:, start:stop]

    chunk = policy.predict_action_chunk(obs, noise=noise)
    torch.testing.assert_close(chunk, one_step(policy.ema_model), rtol=0, atol=1e-6)
    assert not torch.allclose(chunk, one_step(policy.model), atol=1e-4)

    off = make_policy(acting_ema=ActingEMAConfig(enable=False))
    assert off.ema_model is None and off.acting_model is off.model
    assert not any(k.startswith("ema_model.") or k == "ema_updates" for k in off.state_dict())


def test_a_lerobot_checkpoint_keeps_the_ema_as_the_model_and_the_online_weights_as_training_state(tmp_path):
    from lerobot.common.train_utils import save_checkpoint
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    policy = make_policy()
    optimizer = train_steps(policy, 4)
    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id="local/unused"), policy=policy.config, output_dir=tmp_path / "run"
    )
    checkpoint = tmp_path / "run" / "checkpoints" / "000004"
    save_checkpoint(checkpoint, 4, cfg, policy, optimizer)

    state = policy.state_dict()
    model_file = load_file(str(checkpoint / "pretrained_model" / "model.safetensors"))
    ema = {k.removeprefix("ema_"): v for k, v in state.items() if k.startswith("ema_model.")}
    assert model_file.keys() == ema.keys()
    assert all(torch.equal(model_file[k], v) for k, v in ema.items())  # the acting weights, under `model.`
    online_file = load_file(str(checkpoint / "training_state" / "kanweflow_online_weights.safetensors"))
    online = {k: v for k, v in state.items() if k.startswith("model.")}
    assert online_file.keys() == {*online, "ema_updates"} and int(online_file["ema_updates"]) == 4
    assert all(torch.equal(online_file[k], v) for k, v in online.items())
    target_file = load_file(str(checkpoint / "training_state" / "kanweflow_ema_target.safetensors"))
    assert all(torch.equal(target_file[k], v) for k, v in state.items() if k.startswith("target_model."))

    # `--resume=true` loads `<checkpoint>/pretrained_model`: every tensor of the three copies comes back.
    resumed = KANWeFlowPolicy.from_pretrained(checkpoint / "pretrained_model").state_dict()
    assert resumed.keys() == state.keys()
    assert not [k for k in state if not torch.equal(state[k], resumed[k])]


def test_a_policy_folder_without_training_state_acts_with_its_saved_weights(tmp_path):
    """A Hub download holds the acting weights only: online, target and EMA all start from them."""
    policy = make_policy()
    train_steps(policy, 4)
    policy.save_pretrained(tmp_path / "policy")
    loaded = KANWeFlowPolicy.from_pretrained(tmp_path / "policy")
    acting = dict(policy.ema_model.state_dict())
    for copy in (loaded.model, loaded.target_model, loaded.ema_model):
        assert all(torch.equal(v, acting[k]) for k, v in copy.state_dict().items())
    assert int(loaded.ema_updates) == 0
    obs, noise = observations(), fixed_noise()
    assert torch.equal(
        policy.eval().predict_action_chunk(obs, noise=noise), loaded.predict_action_chunk(obs, noise=noise)
    )


@pytest.mark.parametrize(
    "field, value",
    [("update_after_step", -1), ("inv_gamma", 0.0), ("power", -1.0), ("max_decay", 1.0), ("min_decay", 0.5)],
)
def test_bad_ema_settings_name_the_field(field, value):
    kwargs = {field: value, **({"max_decay": 0.4} if field == "min_decay" else {})}
    with pytest.raises(ValueError, match=f"acting_ema.{field}"):
        ActingEMAConfig(**kwargs)
