"""The LeRobot policy surface: save/load, action queues, input checks, no mutation of inputs."""

import copy

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from tiny_policy import ACTION_DIM, POINTS, STATE, make_config, make_policy

from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_kanweflow import KANWeFlowConfig, KANWeFlowPolicy


def observation(batch=2, time=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    lead = (batch,) if time is None else (batch, time)
    return {
        "observation.state": torch.rand(*lead, STATE, generator=g) * 2 - 1,
        "observation.pointcloud": torch.rand(*lead, POINTS, 3, generator=g) * 2 - 1,
    }


def training_batch(batch=4, seed=0):
    cfg = make_config()
    data = observation(batch, cfg.n_obs_steps, seed)
    g = torch.Generator().manual_seed(seed + 1)
    data["action"] = torch.rand(batch, cfg.horizon, ACTION_DIM, generator=g) * 2 - 1
    data["action_is_pad"] = torch.zeros(batch, cfg.horizon, dtype=torch.bool)
    return data


def count_network_calls(policy):
    calls = []
    policy.acting_model.velocity_net.register_forward_hook(lambda *_: calls.append(1))
    return calls


def _perturb_online(policy, scale=0.01, seed=0):
    """Make the online weights differ from the EMA target (a fresh policy's target is a copy)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.model.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))


def test_a_saved_policy_holds_only_the_online_weights_and_acts_identically_after_loading(tmp_path):
    policy = make_policy()
    _perturb_online(policy)
    policy.update()
    policy.save_pretrained(tmp_path / "policy")
    saved = load_file(str(tmp_path / "policy" / "model.safetensors"))
    online = {k: v for k, v in policy.state_dict().items() if k.startswith("model.")}
    # Keys and size: the online network alone (the file's JSON header is a few KB).
    assert saved.keys() == online.keys()
    online_bytes = sum(v.numel() * v.element_size() for v in online.values())
    assert (
        online_bytes < (tmp_path / "policy" / "model.safetensors").stat().st_size < online_bytes + 64 * 1024
    )
    assert not (
        tmp_path / "training_state"
    ).exists()  # no checkpoint layout: the target is not written anywhere

    loaded = KANWeFlowPolicy.from_pretrained(tmp_path / "policy")
    loaded_state = loaded.state_dict()
    assert all(torch.equal(v, loaded_state[k]) for k, v in online.items())
    # Without a saved target, the target starts as a copy of the online weights.
    assert all(torch.equal(loaded_state["target_" + k], v) for k, v in online.items())
    obs = observation(2, loaded.config.n_obs_steps)
    noise = torch.randn(2, loaded.config.horizon, ACTION_DIM)
    assert torch.equal(
        policy.predict_action_chunk(obs, noise=noise), loaded.predict_action_chunk(obs, noise=noise)
    )


def test_the_ema_target_round_trips_exactly_through_a_lerobot_checkpoint_and_its_resume_load(tmp_path):
    """LeRobot's own `save_checkpoint`, then the resume path of `lerobot-train`: `from_pretrained` of
    `<checkpoint>/pretrained_model` (what `make_policy` calls) and `load_training_state`."""
    from lerobot.common.train_utils import load_training_state, save_checkpoint
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    policy = make_policy().train()
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    for step in range(2):  # two real steps, so online, target and optimizer state are all non-trivial
        loss, _ = policy.forward(training_batch(seed=step))
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        policy.update()
    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id="local/unused"), policy=policy.config, output_dir=tmp_path / "run"
    )
    checkpoint = tmp_path / "run" / "checkpoints" / "000002"
    save_checkpoint(checkpoint, 2, cfg, policy, optimizer)

    state = policy.state_dict()
    online = {k: v for k, v in state.items() if k.startswith("model.")}
    target = {k: v for k, v in state.items() if k.startswith("target_model.")}
    assert any(not torch.equal(v, online[k.removeprefix("target_")]) for k, v in target.items())
    deployed = load_file(str(checkpoint / "pretrained_model" / "model.safetensors"))
    assert deployed.keys() == online.keys()
    saved_target = load_file(str(checkpoint / "training_state" / "kanweflow_ema_target.safetensors"))
    assert saved_target.keys() == target.keys()

    resumed = KANWeFlowPolicy.from_pretrained(checkpoint / "pretrained_model")
    resumed_state = resumed.state_dict()
    assert resumed_state.keys() == state.keys()
    differing = [k for k in state if not torch.equal(state[k], resumed_state[k])]
    assert not differing, differing[:3]
    fresh_optimizer = torch.optim.AdamW(resumed.get_optim_params(), lr=1e-3)
    step, fresh_optimizer, _ = load_training_state(checkpoint, fresh_optimizer, None)
    assert (
        step == 2 and fresh_optimizer.state_dict()["state"].keys() == optimizer.state_dict()["state"].keys()
    )


def test_select_action_runs_the_network_once_per_n_action_steps_and_reset_clears_queues():
    policy = make_policy()
    calls = count_network_calls(policy)
    n = policy.config.n_action_steps
    for step in range(2 * n + 1):
        action = policy.select_action(observation(seed=step))
        assert action.shape == (2, ACTION_DIM)
        assert len(calls) == step // n + 1
    assert len(policy._queues["action"]) == n - 1
    policy.reset()
    assert all(len(q) == 0 for q in policy._queues.values())
    policy.select_action(observation(seed=99))
    assert len(calls) == 4  # a fresh chunk right after reset


def test_first_observation_fills_the_queue_and_actions_come_from_the_executed_window():
    policy = make_policy()
    first = observation(seed=3)
    noise = torch.randn(2, policy.config.horizon, ACTION_DIM)
    stacked = {k: torch.stack([v, v], dim=1) for k, v in first.items()}
    chunk = policy.predict_action_chunk(stacked, noise=noise)
    actions = [policy.select_action(first, noise=noise)] + [policy.select_action(first) for _ in range(2)]
    assert torch.equal(torch.stack(actions, dim=1), chunk)
    assert chunk.shape == (2, policy.config.n_action_steps, ACTION_DIM)


def test_one_step_chunk_equals_a_hand_computed_euler_step():
    policy = make_policy()
    obs = observation(1, policy.config.n_obs_steps)
    noise = torch.randn(1, policy.config.horizon, ACTION_DIM) * 0.1
    chunk = policy.predict_action_chunk(obs, noise=noise)
    # One network evaluation from the first trained time t = eps: a_1 = a + (1 - eps) v(a, eps) (Section III-E),
    # clipped to the normalised action range [-1, 1] (the projection Pi_a).
    eps = policy.config.time_eps
    with torch.no_grad():
        cond = policy.acting_model.encode(obs)
        velocity = policy.acting_model.velocity(noise, torch.full((1,), eps), cond)
        expected = (noise + (1 - eps) * velocity).clamp(-1, 1)
    start, stop = policy.config.executed_window
    torch.testing.assert_close(chunk, expected[:, start:stop])


def test_forward_and_select_action_do_not_mutate_their_inputs():
    policy = make_policy().train()
    batch = training_batch()
    before = copy.deepcopy(batch)
    loss, logs = policy.forward(batch)
    loss.backward()
    assert batch.keys() == before.keys() and all(torch.equal(batch[k], before[k]) for k in batch)
    assert set(logs) >= {
        "loss",
        "log10_cfm_loss",
        "log10_acr_loss",
        "log10_velocity_loss",
        "log10_endpoint_loss",
    }
    assert all(isinstance(v, float) for v in logs.values())
    policy.eval()
    obs = observation()
    obs_before = copy.deepcopy(obs)
    policy.select_action(obs)
    assert obs.keys() == obs_before.keys() and all(torch.equal(obs[k], obs_before[k]) for k in obs)


def test_update_moves_the_target_by_the_ema_rule():
    policy = make_policy()
    with torch.no_grad():
        for p in policy.model.parameters():
            p.add_(1.0)
    target_before = {k: v.clone() for k, v in policy.target_model.state_dict().items()}
    policy.update()
    decay = policy.config.consistency_target_decay
    online = dict(policy.model.named_parameters())
    for name, p in policy.target_model.named_parameters():
        torch.testing.assert_close(p, decay * target_before[name] + (1 - decay) * online[name])
    assert all(not p.requires_grad for p in policy.target_model.parameters())
    assert {id(p) for p in policy.get_optim_params()} == {id(p) for p in policy.model.parameters()}


def test_clouds_with_some_non_finite_points_act_as_if_those_points_were_dropped():
    policy = make_policy()
    obs = observation(1, policy.config.n_obs_steps, seed=5)
    noise = torch.randn(1, policy.config.horizon, ACTION_DIM)
    holey = {k: v.clone() for k, v in obs.items()}
    holey["observation.pointcloud"][0, :, :5] = float("nan")
    holey["observation.pointcloud"][0, 1, 7, 2] = float("inf")
    dropped = {k: v.clone() for k, v in obs.items()}
    keep = torch.ones(POINTS, dtype=torch.bool)
    keep[:5] = False
    keep[7] = False  # dropping point 7 at both steps keeps the tensor rectangular
    dropped["observation.pointcloud"] = obs["observation.pointcloud"][:, :, keep]
    holey["observation.pointcloud"][0, 0, 7] = float("nan")
    chunk = policy.predict_action_chunk(holey, noise=noise)
    assert torch.isfinite(chunk).all()
    torch.testing.assert_close(chunk, policy.predict_action_chunk(dropped, noise=noise))


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda o: o.pop("observation.state"), "observation.state"),
        (lambda o: o.__setitem__("observation.state", torch.zeros(2, 7)), "observation.state"),
        (
            lambda o: o.__setitem__("observation.pointcloud", torch.zeros(2, POINTS, 4)),
            "observation.pointcloud",
        ),
        (lambda o: o["observation.state"].__setitem__((0, 0), float("nan")), "observation.state"),
        (lambda o: o["observation.pointcloud"].fill_(float("nan")), "observation.pointcloud"),
    ],
)
def test_bad_observations_are_refused_with_the_feature_name(mutate, match):
    policy = make_policy()
    obs = observation()
    mutate(obs)
    with pytest.raises(ValueError, match=match):
        policy.select_action(obs)


def test_bad_training_actions_are_refused():
    policy = make_policy().train()
    batch = training_batch()
    batch["action"] = batch["action"][:, :, :3]
    with pytest.raises(ValueError, match="action"):
        policy.forward(batch)


@pytest.mark.parametrize(
    "features, match",
    [
        ({"observation.state": PolicyFeature(FeatureType.STATE, (9,))}, "point cloud"),
        ({"observation.pointcloud": PolicyFeature(FeatureType.STATE, (32, 4))}, r"\(N, 3\)"),
        (
            {
                "observation.pointcloud": PolicyFeature(FeatureType.STATE, (32, 3)),
                "observation.environment_state": PolicyFeature(FeatureType.ENV, (3,)),
            },
            "observation.environment_state",
        ),
    ],
)
def test_config_validation_names_the_bad_feature(features, match):
    cfg = make_config()
    cfg.input_features = features
    with pytest.raises(ValueError, match=match):
        KANWeFlowPolicy(cfg)


@pytest.mark.parametrize(
    "field, value", [("horizon", 6), ("horizon", 2), ("mixer", "mamba"), ("delta_t", 0.7)]
)
def test_config_rejects_invalid_values(field, value):
    with pytest.raises(ValueError, match=field):
        KANWeFlowConfig(**{field: value, "device": "cpu"})


def test_image_only_policy_trains_and_acts():
    cfg = make_config()
    cfg.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE,)),
        "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 48, 64)),
    }
    policy = KANWeFlowPolicy(cfg).train()
    batch = {
        "observation.state": torch.rand(2, 2, STATE),
        "observation.images.front": torch.rand(2, 2, 3, 48, 64),
        "action": torch.rand(2, cfg.horizon, ACTION_DIM),
    }
    loss, _ = policy.forward(batch)
    loss.backward()
    policy.eval()
    action = policy.select_action({k: v[:, 0] for k, v in batch.items() if k != "action"})
    assert action.shape == (2, ACTION_DIM) and torch.isfinite(action).all()


# --- Paper defaults and windows, against the paper's own numbers (Section IV-C, III-C to III-E).
PAPER = {
    "n_obs_steps": 2,  # "observation length to 2"
    "horizon": 4,  # "prediction horizon to 4"
    "n_action_steps": 3,  # "action prediction length to 3"
    "num_segments": 2,  # K = 2 (Sec. III-C, "In practice we use K=2")
    "consistency_target_decay": 0.95,  # "We use an EMA decay of 0.95"
    "acr_weight": 1.0,  # lambda_ACR "set to 1 in our experiments" (after Eq. 26)
    # Not stated in the paper; FlowPolicy's values (github.com/zql-kk/FlowPolicy), which the paper builds on.
    "delta_t": 0.01,
    "velocity_loss_weight": 1e-5,  # alpha
    "time_eps": 0.01,
    "time_scale": 99.0,
    "optimizer_lr": 1e-4,  # "learning rate of 1e-4"
    "kan_groups": 4,  # "we use G=4"
    "image_resize_shape": (84, 84),  # "cropped to a resolution of 84 x 84"
}


@pytest.mark.parametrize("field", sorted(PAPER))
def test_defaults_are_the_papers(field):
    assert getattr(KANWeFlowConfig(device="cpu"), field) == PAPER[field]


def test_windows_follow_the_papers_indices():
    config = KANWeFlowConfig(device="cpu")
    # Observations at t-1, t; the predicted chunk covers t-1 .. t+2 (horizon 4 from n_obs - 1 steps back).
    assert config.observation_delta_indices == [-1, 0]
    assert config.action_delta_indices == [-1, 0, 1, 2]
    # ACR window / executed actions W = {u_0, ..., u_0 + 2} with u_0 = n_obs - 1 = 1 (Eq. 25): chunk steps 1, 2, 3.
    assert config.executed_window == (1, 4)


# --- The objective gets what the paper says it gets.
def _loss(policy, batch, seed=0):
    torch.manual_seed(seed)  # the same path noise and times for every call
    loss, _ = policy.forward(batch)
    return loss.item()


def _zero_velocity(policy):
    """Both networks output v = 0, so the one-step decode is a_t itself and no step mixes with another."""
    for net in (policy.model.velocity_net, policy.target_model.velocity_net):
        net.register_forward_hook(lambda module, args, out: torch.zeros_like(out))


def test_forward_applies_acr_on_the_executed_window_only():
    """With v = 0 the decode of step u is a_t[u] = (1-t) a_src[u] + t a*[u]: the ACR term (read as the loss with
    lambda_ACR = 1 minus the loss with lambda_ACR = 0) depends on the expert actions inside the window only."""
    with_acr, without_acr = make_policy().train(), make_policy(acr_weight=0.0).train()
    for policy in (with_acr, without_acr):
        _zero_velocity(policy)
    batch = training_batch()
    start, stop = with_acr.config.executed_window
    outside, inside = {k: v.clone() for k, v in batch.items()}, {k: v.clone() for k, v in batch.items()}
    outside["action"][:, :start] += 0.5
    inside["action"][:, start] += 0.5

    def acr(b):
        return _loss(with_acr, b) - _loss(without_acr, b)

    assert acr(batch) > 0
    assert acr(outside) == pytest.approx(acr(batch), rel=1e-5)
    assert acr(inside) != pytest.approx(acr(batch), rel=1e-3)


def test_the_consistency_target_comes_from_target_model():
    """Changing only the EMA target's weights (encoder or velocity net) changes the consistency loss."""
    policy = make_policy(acr_weight=0.0).train()
    batch = training_batch()
    base = _loss(policy, batch)
    for part in (policy.target_model.observation_encoder, policy.target_model.velocity_net):
        with torch.no_grad():
            for p in part.parameters():
                p.mul_(1.5)
        changed = _loss(policy, batch)
        assert changed != pytest.approx(base, rel=1e-4), part.__class__.__name__
        base = changed


def test_the_targets_forward_reflects_its_new_weights_after_update():
    """No stale cached value (e.g. KAN spline coefficients cached under no_grad) survives `update()`."""
    policy = make_policy()
    obs = observation(2, policy.config.n_obs_steps)
    sample, time = torch.randn(2, policy.config.horizon, ACTION_DIM), torch.full((2,), 0.3)

    def target_velocity(model):
        with torch.no_grad():
            return model.velocity(sample, time, model.encode(obs))

    before = target_velocity(policy.target_model)
    _perturb_online(policy, scale=0.5)
    policy.update()
    after = target_velocity(policy.target_model)
    fresh = copy.deepcopy(policy.model)
    fresh.load_state_dict(policy.target_model.state_dict())
    assert not torch.allclose(after, before, atol=1e-4)
    torch.testing.assert_close(after, target_velocity(fresh), rtol=1e-6, atol=1e-6)


# --- Observations drive the actions (the UNet tests perturb only the sample and t).
@pytest.mark.parametrize("key", ["observation.state", "observation.pointcloud"])
@pytest.mark.parametrize("step", [0, 1], ids=["previous_step", "current_step"])
def test_each_observation_and_both_steps_change_the_actions(key, step):
    policy = make_policy()
    obs = observation(1, policy.config.n_obs_steps, seed=2)
    noise = torch.randn(1, policy.config.horizon, ACTION_DIM) * 0.1
    changed = {k: v.clone() for k, v in obs.items()}
    changed[key][:, step] = observation(1, policy.config.n_obs_steps, seed=3)[key][:, step]
    before, after = (
        policy.predict_action_chunk(obs, noise=noise),
        policy.predict_action_chunk(changed, noise=noise),
    )
    assert not torch.allclose(before, after, atol=1e-4)


def _image_policy(image_shape=(3, 84, 84)):
    cfg = make_config()
    cfg.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE,)),
        "observation.images.front": PolicyFeature(FeatureType.VISUAL, image_shape),
    }
    torch.manual_seed(0)
    return KANWeFlowPolicy(cfg).eval()


def test_images_change_the_actions():
    policy = _image_policy()
    g = torch.Generator().manual_seed(0)
    obs = {
        "observation.state": torch.rand(1, 2, STATE, generator=g),
        "observation.images.front": torch.rand(1, 2, 3, 84, 84, generator=g),
    }
    changed = {**obs, "observation.images.front": torch.rand(1, 2, 3, 84, 84, generator=g)}
    noise = torch.randn(1, policy.config.horizon, ACTION_DIM, generator=g) * 0.1
    before, after = (
        policy.predict_action_chunk(obs, noise=noise),
        policy.predict_action_chunk(changed, noise=noise),
    )
    assert not torch.allclose(before, after, atol=1e-4)


# --- Frames of any size (LeRobot's metaworld env renders 480x480; the paper trains on 84x84).
@pytest.mark.parametrize("height, width", [(480, 480), (64, 48)])
def test_a_policy_trained_on_84x84_frames_acts_on_any_frame_size_as_on_frames_resized_beforehand(
    height, width
):
    policy = _image_policy((3, 84, 84))
    encoder = policy.model.observation_encoder.image_encoders["0"]
    g = torch.Generator().manual_seed(1)
    frames = [torch.rand(1, 3, height, width, generator=g) for _ in range(4)]
    states = [torch.rand(1, STATE, generator=g) * 2 - 1 for _ in range(4)]
    noise = torch.randn(1, policy.config.horizon, ACTION_DIM, generator=g)

    def act(resize: bool):
        policy.reset()
        actions = []
        for frame, state in zip(frames, states, strict=True):
            if resize:  # the encoder's own resize, done beforehand
                frame = F.interpolate(frame, size=encoder.resize, mode="bilinear", align_corners=False)
            step = {"observation.state": state, "observation.images.front": frame}
            actions.append(policy.select_action(step, noise=noise))
        return torch.stack(actions)

    torch.testing.assert_close(act(resize=False), act(resize=True), rtol=0, atol=1e-6)


def test_frames_of_any_size_pass_the_preprocessor_and_a_wrong_channel_count_is_refused():
    from lerobot_kanweflow import make_kanweflow_pre_post_processors

    policy = _image_policy((3, 84, 84))
    stats = {
        "observation.state": {"min": torch.full((STATE,), -1.0), "max": torch.ones(STATE)},
        "observation.images.front": {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)},
        "action": {"min": torch.full((ACTION_DIM,), -1.0), "max": torch.ones(ACTION_DIM)},
    }
    pre, _ = make_kanweflow_pre_post_processors(policy.config, stats)
    state = torch.rand(STATE)
    out = pre({"observation.state": state, "observation.images.front": torch.full((3, 480, 480), 0.75)})
    torch.testing.assert_close(
        out["observation.images.front"], torch.ones(1, 3, 480, 480)
    )  # (0.75 - 0.5) / 0.25
    for channels in (1, 4):
        with pytest.raises(ValueError, match=r"observation\.images\.front.*3 channels"):
            pre({"observation.state": state, "observation.images.front": torch.rand(channels, 480, 480)})
        with pytest.raises(ValueError, match=r"observation\.images\.front.*3, H, W"):
            frame = torch.rand(1, channels, 84, 84)
            policy.select_action({"observation.state": state[None], "observation.images.front": frame})


# --- select_action's queues (LeRobot's `populate_queues`), against the windows written out by hand.
def test_select_action_stacks_the_observation_windows_of_the_papers_schedule():
    """Steps 0..6 with n_obs 2, n_action 3: chunks at steps 0, 3, 6 from observations [0, 0], [2, 3], [5, 6]
    (the first call fills the queue with copies of the first observation)."""
    policy = make_policy()
    sequence = [observation(1, seed=10 + i) for i in range(7)]
    noise = torch.randn(1, policy.config.horizon, ACTION_DIM)

    def chunk(i, j):
        stacked = {k: torch.stack([sequence[i][k], sequence[j][k]], dim=1) for k in sequence[0]}
        return policy.predict_action_chunk(stacked, noise=noise)[0]  # (n_action_steps, A)

    expected = torch.cat([chunk(0, 0), chunk(2, 3), chunk(5, 6)[:1]])
    policy.reset()
    got = torch.cat([policy.select_action(obs, noise=noise) for obs in sequence])
    assert torch.equal(got, expected)


@pytest.mark.parametrize(
    "overrides",
    [
        {"down_dims": (256, 512, 830)},  # the first width divides by kan_groups=4, the last does not
        {
            "down_dims": (32, 64, 100),
            "mixer": "attention",
            "attention_heads": 8,
            "channel_calibration": "none",
        },
    ],
)
def test_every_stage_width_is_checked_against_groups_and_heads(overrides):
    with pytest.raises(ValueError, match=r"down_dims.*(kan_groups|attention_heads)"):
        KANWeFlowConfig(device="cpu", **overrides)
