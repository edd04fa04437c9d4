"""The depth -> cloud processor step inside the policy's pipeline: placement, normalisation with the
crop box, training windows, empty frames, a self-contained checkpoint, training and acting from depth."""

import json
import logging

import numpy as np
import pytest
import torch
from scenes import DEPTH_KEY, RGB_KEY, as_uint16, calibration, depth_features, tabletop_depth_mm
from tiny_policy import TINY_POLICY_KWARGS

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.utils import prepare_observation_for_inference
from lerobot.processor import ProcessorStepRegistry

from lerobot_kanweflow import KANWeFlowConfig, KANWeFlowPolicy, make_kanweflow_pre_post_processors
from lerobot_kanweflow.depth.calibration import parse_calibration
from lerobot_kanweflow.depth.config import DepthConfig
from lerobot_kanweflow.depth.pointcloud import depth_to_pointcloud
from lerobot_kanweflow.depth.processor import DepthToPointCloudStep

POINTS, STATE, ACTION_DIM = 32, 9, 4


def make_config(calib=None, **depth) -> KANWeFlowConfig:
    """The tiny policy config with a depth calibration; `depth`: fields of `DepthConfig`."""
    depth = DepthConfig(
        **{"num_points": POINTS, **depth, "calibration": calib if calib is not None else calibration()}
    )
    cfg = KANWeFlowConfig(**TINY_POLICY_KWARGS, depth=depth)
    cfg.input_features = depth_features(state_dim=STATE)
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    return cfg


def stats():
    return {
        "observation.state": {
            "min": -np.ones(STATE),
            "max": np.ones(STATE),
            "mean": np.zeros(STATE),
            "std": np.ones(STATE),
        },
        "action": {
            "min": -np.ones(ACTION_DIM),
            "max": np.ones(ACTION_DIM),
            "mean": np.zeros(ACTION_DIM),
            "std": np.ones(ACTION_DIM),
        },
        DEPTH_KEY: {
            "min": np.full((1, 1, 1), 700.0),
            "max": np.full((1, 1, 1), 950.0),
            "mean": np.full((1, 1, 1), 820.0),
            "std": np.full((1, 1, 1), 70.0),
        },
        RGB_KEY: {
            "min": np.zeros((3, 1, 1)),
            "max": np.ones((3, 1, 1)),
            "mean": np.full((3, 1, 1), 0.5),
            "std": np.full((3, 1, 1), 0.25),
        },
    }


def frames(lead=(2,), seed=0, dtype=torch.float32):
    """Depth (*lead, 1, 8, 10) in mm, rgb (*lead, 3, 8, 10), state (*lead, 9): different scenes per frame."""
    count = int(np.prod(lead))
    depth = np.stack([tabletop_depth_mm(seed=seed + i) for i in range(count)]).reshape(*lead, 1, 8, 10)
    g = torch.Generator().manual_seed(seed)
    return {
        DEPTH_KEY: torch.from_numpy(depth).to(dtype) if dtype.is_floating_point else as_uint16(depth),
        RGB_KEY: torch.rand(*lead, 3, 8, 10, generator=g),
        "observation.state": torch.rand(*lead, STATE, generator=g) * 2 - 1,
    }


def normalised_reference(depth, calib, num_points=POINTS):
    """The cloud `depth_to_pointcloud` builds, min-max normalised by hand with the crop box."""
    cloud, _ = depth_to_pointcloud({DEPTH_KEY: depth}, parse_calibration(calib), num_points)
    low, high = torch.tensor(calib["crop_min"]), torch.tensor(calib["crop_max"])
    return 2 * (cloud - low) / (high - low) - 1


def test_the_step_is_registered_and_sits_between_the_device_step_and_the_normaliser():
    assert ProcessorStepRegistry.get("kanweflow_depth_to_pointcloud") is DepthToPointCloudStep
    pre, _ = make_kanweflow_pre_post_processors(make_config(), stats())
    names = [type(step).__name__ for step in pre.steps]
    assert (
        names.index("DeviceProcessorStep")
        < names.index("DepthToPointCloudStep")
        < names.index("NormalizerProcessorStep")
    )
    # Without a calibration the pipeline is the cloud pipeline, unchanged.
    cloud_cfg = KANWeFlowConfig(**TINY_POLICY_KWARGS)
    cloud_cfg.input_features = {"observation.pointcloud": PolicyFeature(FeatureType.STATE, (POINTS, 3))}
    cloud_cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    without, _ = make_kanweflow_pre_post_processors(cloud_cfg)
    assert "DepthToPointCloudStep" not in [type(step).__name__ for step in without.steps]


def test_the_cloud_is_normalised_with_the_crop_box_and_the_depth_map_is_gone():
    pre, _ = make_kanweflow_pre_post_processors(make_config(), stats())
    frame = frames()
    out = pre(frame)
    assert DEPTH_KEY not in out
    torch.testing.assert_close(
        out["observation.pointcloud"], normalised_reference(frame[DEPTH_KEY], calibration())
    )
    assert out["observation.pointcloud"].abs().max() < 1


def test_training_windows_give_the_clouds_of_their_frames():
    pre, _ = make_kanweflow_pre_post_processors(make_config(), stats())
    window = frames(lead=(3, 2))  # (B, n_obs, 1, H, W) as LeRobot's dataloader gives
    out = pre(dict(window))["observation.pointcloud"]
    assert out.shape == (3, 2, POINTS, 3)
    flat = pre({k: v.flatten(0, 1) for k, v in window.items()})["observation.pointcloud"]
    torch.testing.assert_close(out.flatten(0, 1), flat)


def test_colours_are_read_before_normalisation_and_the_rgb_camera_can_also_be_an_image_input():
    cfg = make_config(use_rgb=True, rgb_as_image=True)
    pre, _ = make_kanweflow_pre_post_processors(cfg, stats())
    frame = frames()
    out = pre(dict(frame))
    cloud, _ = depth_to_pointcloud(
        {DEPTH_KEY: frame[DEPTH_KEY]},
        parse_calibration(calibration()),
        POINTS,
        rgbs={RGB_KEY: frame[RGB_KEY]},
    )
    torch.testing.assert_close(
        out["observation.pointcloud"][..., 3:], 2 * cloud[..., 3:] - 1
    )  # rgb in [0, 1] -> [-1, 1]
    torch.testing.assert_close(
        out[RGB_KEY], (frame[RGB_KEY] - 0.5) / 0.25
    )  # LeRobot's mean-std, for the image encoder
    # Colour only: LeRobot's normaliser leaves the camera alone, the network does not read it.
    cfg = make_config(use_rgb=True)
    pre, _ = make_kanweflow_pre_post_processors(cfg, stats())
    torch.testing.assert_close(pre(dict(frame))[RGB_KEY], frame[RGB_KEY])
    assert set(cfg.observation_features) == {"observation.state", "observation.pointcloud"}


def test_a_checkpoint_is_self_contained_and_reproduces_clouds_and_actions(tmp_path):
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(calibration()))
    cfg = KANWeFlowConfig(
        **TINY_POLICY_KWARGS, depth=DepthConfig(num_points=POINTS, calibration_path=str(path))
    )
    cfg.input_features = depth_features(state_dim=STATE)
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    torch.manual_seed(0)
    policy = KANWeFlowPolicy(cfg).eval()
    pre, post = make_kanweflow_pre_post_processors(cfg, stats())
    checkpoint = tmp_path / "checkpoint"
    policy.save_pretrained(checkpoint)
    pre.save_pretrained(checkpoint)
    post.save_pretrained(checkpoint)
    path.unlink()  # the checkpoint must not need the file any more

    loaded = KANWeFlowPolicy.from_pretrained(checkpoint).eval()
    loaded_pre, loaded_post = make_pre_post_processors(loaded.config, pretrained_path=str(checkpoint))
    assert loaded.config.depth.cameras == parse_calibration(calibration())
    frame = frames(lead=(1,), dtype=torch.uint16)
    noise = torch.randn(1, cfg.horizon, ACTION_DIM, generator=torch.Generator().manual_seed(1))
    clouds, actions = [], []
    for p, a, b in ((policy, pre, post), (loaded, loaded_pre, loaded_post)):
        p.reset()
        batch = a(dict(frame))
        clouds.append(batch["observation.pointcloud"])
        actions.append(b(p.select_action(batch, noise=noise)))
    torch.testing.assert_close(clouds[1], clouds[0], rtol=0, atol=0)
    torch.testing.assert_close(actions[1], actions[0], rtol=0, atol=0)
    saved = json.loads((checkpoint / "policy_preprocessor.json").read_text())
    step = next(s for s in saved["steps"] if s.get("registry_name") == "kanweflow_depth_to_pointcloud")
    assert step["config"]["calibration"] == parse_calibration(calibration()).to_dict()


def test_a_policy_trains_from_depth_windows_and_acts_on_a_live_uint16_frame():
    cfg = make_config(use_rgb=True)
    torch.manual_seed(0)
    policy = KANWeFlowPolicy(cfg)
    pre, post = make_kanweflow_pre_post_processors(cfg, stats())
    batch = frames(lead=(4, cfg.n_obs_steps))
    batch["action"] = torch.rand(4, cfg.horizon, ACTION_DIM) * 2 - 1
    batch["action_is_pad"] = torch.zeros(4, cfg.horizon, dtype=torch.bool)
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    encoder = policy.model.observation_encoder.pointcloud_encoder
    before = [p.detach().clone() for p in encoder.parameters()]
    loss, _ = policy.forward(pre(batch))
    loss.backward()
    optimizer.step()
    assert torch.isfinite(loss)
    assert any(not torch.equal(b, p) for b, p in zip(before, encoder.parameters(), strict=True))

    # Deployment: LeRobot turns a robot's (H, W, 1) uint16 mm frame into a (1, 1, H, W) uint16 tensor.
    policy.eval()
    depth_mm = tabletop_depth_mm(seed=5)
    rgb = (np.random.default_rng(0).uniform(0, 1, (8, 10, 3)) * 255).astype(np.uint8)
    live = prepare_observation_for_inference(
        {
            DEPTH_KEY: depth_mm.astype(np.uint16)[..., None],
            RGB_KEY: rgb,
            "observation.state": np.zeros(STATE, np.float32),
        },
        torch.device("cpu"),
    )
    assert live[DEPTH_KEY].shape == (1, 1, 8, 10) and live[DEPTH_KEY].dtype == torch.uint16
    noise = torch.randn(1, cfg.horizon, ACTION_DIM, generator=torch.Generator().manual_seed(2))
    policy.reset()
    action = post(policy.select_action(pre(live), noise=noise))
    assert action.shape == (1, ACTION_DIM) and torch.isfinite(action).all()
    # The same frame as float millimetres (what a dataset gives) acts identically.
    as_float = {**live, DEPTH_KEY: live[DEPTH_KEY].to(torch.float32)}
    policy.reset()
    torch.testing.assert_close(post(policy.select_action(pre(as_float), noise=noise)), action, rtol=0, atol=0)


def test_an_empty_live_frame_reuses_the_previous_cloud_a_few_times_then_stops(caplog):
    step = DepthToPointCloudStep(calibration=calibration(), num_points=POINTS, max_empty_frames=2)
    good = frames(lead=(2,))
    first = step.observation(dict(good))["observation.pointcloud"]
    glitch = {**good, DEPTH_KEY: good[DEPTH_KEY].clone()}
    glitch[DEPTH_KEY][1] = 0  # row 1's camera gives nothing
    with caplog.at_level(logging.WARNING):
        held = step.observation(dict(glitch))["observation.pointcloud"]
    assert "reusing the previous cloud" in caplog.text
    torch.testing.assert_close(held[1], first[1])
    torch.testing.assert_close(held[0], first[0])  # row 0 is its own new frame (same scene here)
    step.observation(dict(glitch))
    with pytest.raises(RuntimeError, match=r"3 depth frames in a row.*max_empty_frames=2"):
        step.observation(dict(glitch))
    step.reset()
    with pytest.raises(RuntimeError, match="first depth frame"):
        step.observation(dict(glitch))
    # A good frame in between restarts the count.
    step.reset()
    step.observation(dict(good))
    for _ in range(2):
        step.observation(dict(glitch))
    step.observation(dict(good))
    for _ in range(2):
        step.observation(dict(glitch))


def test_an_empty_frame_in_a_training_window_is_refused_with_its_position():
    step = DepthToPointCloudStep(calibration=calibration(), num_points=POINTS)
    window = frames(lead=(2, 2))
    window[DEPTH_KEY][1, 0] = 0
    with pytest.raises(
        ValueError, match=r"no valid pixel inside the crop box in frames \[\(1, 0\)\].*depth_unit"
    ):
        step.observation(window)


def test_a_wrong_depth_unit_gives_an_empty_cloud_error_rather_than_a_garbage_cloud():
    # Millimetres read as metres put every point ~800 m away, outside the crop box.
    step = DepthToPointCloudStep(calibration=calibration(), num_points=POINTS)
    wrong = DepthToPointCloudStep(
        calibration={
            **calibration(),
            "cameras": {"top": {**calibration()["cameras"]["top"], "depth_unit": "m"}},
        },
        num_points=POINTS,
    )
    window = frames(lead=(1, 2))
    assert step.observation(dict(window))["observation.pointcloud"].shape == (1, 2, POINTS, 3)
    with pytest.raises(ValueError, match="no valid pixel"):
        wrong.observation(dict(window))


def test_the_step_refuses_settings_it_cannot_honour():
    without_rgb = {**calibration(), "cameras": {"top": {**calibration()["cameras"]["top"], "rgb_key": None}}}
    with pytest.raises(ValueError, match=r"`use_rgb` needs an `rgb_key`.*\['top'\]"):
        DepthToPointCloudStep(calibration=without_rgb, use_rgb=True)
    with pytest.raises(ValueError, match="`sampling` must be one of"):
        DepthToPointCloudStep(calibration=calibration(), sampling="grid")
    with pytest.raises(ValueError, match=r"DepthToPointCloudStep.calibration: `cameras.top.fx`"):
        DepthToPointCloudStep(
            calibration={**calibration(), "cameras": {"top": {**calibration()["cameras"]["top"], "fx": 0}}}
        )
