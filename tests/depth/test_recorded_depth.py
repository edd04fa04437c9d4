"""Depth recorded by `kanweflow-record`, end to end: the cloud the depth step builds from a stored depth
map (12-bit video, re-loaded through LeRobotDataset) and from the live frame `lerobot-eval` hands a
policy matches the env's own cloud of the same frame within the millimetre quantisation; then
`lerobot-train` from the recorded depth and `lerobot-eval` of that checkpoint in the depth-emitting env.

The tolerance. The env builds its cloud with the depth step's pipeline from the renderer's depth rounded
to the millimetre, the depth map it emits and the recorder stores; LeRobot's 12-bit video codes (every
0.49 mm with the recorder's linear 0-2 m quantiser) give those millimetres back exactly when loaded in
mm (then the clouds are equal), and within half a code when loaded in metres
(tests/envs/test_record_depth.py). The bound below allows the 0.5 mm of a rounding on top. A pixel's point moves along its ray
by the depth error times the ray's length per unit of depth, sqrt(1 + ((u-cx)/fx)^2 + ((v-cy)/fy)^2),
largest at the image corners (1.28 for Meta-World's 60-degree camera). So every point of one cloud has
its pixel's twin in the other within DELTA = depth error x corner ray length (0.64 mm in mm), except
points within DELTA of a crop-box face, whose twin the other crop can drop (Meta-World's box faces
cut through the table rims, so a few wall pixels flip in and out). The check: every point farther
than DELTA from the faces has a point of the other cloud within DELTA (nearest neighbours by a plain
torch.cdist), so the Chamfer distance over those points is at most DELTA too.
"""

import json
import math
from types import SimpleNamespace

import draccus
import numpy as np
import pytest
import torch
from lerobot_cli import BIN, run, train_flags

from lerobot.configs.video import DEPTH_QMAX
from lerobot.datasets import LeRobotDataset

from lerobot_kanweflow.cloud_layout import recorded_cloud_shape
from lerobot_kanweflow.depth.calibration import load_calibration_file, parse_calibration
from lerobot_kanweflow.depth.config import DepthConfig
from lerobot_kanweflow.depth.processor import DepthToPointCloudStep
from lerobot_kanweflow.depth.sampling import sample_points
from lerobot_kanweflow.record import DEPTH_CALIBRATION_FILE, SimDepthEncoderConfig

pytest.importorskip("metaworld")

REPO_ID = "local/reach_depth_and_clouds"
DEPTH, CLOUD = "observation.images.corner2_depth", "observation.pointcloud"
SIZE = 32  # ~130-150 points inside the crop box per frame
ALL_POINTS = 512  # more than any frame has: the env's cloud and the step's keep every point
ENV_FLAGS = ["--env.type=metaworld_pointcloud", "--env.task=reach-v3", f"--env.image_size={SIZE}"]
FLOAT_SLACK_MM = 1e-3  # float32 coordinates of about a metre, a few operations


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """2 expert episodes of reach-v3 with the depth map and the env's own (unsampled) cloud of each frame."""
    root = tmp_path_factory.mktemp("depth") / "reach"
    run(
        [
            BIN / "kanweflow-record",
            *ENV_FLAGS,
            "--env.episode_length=80",
            f"--env.num_points={ALL_POINTS}",
            "--env.include_depth=true",
            "--env.include_pointcloud=true",
            f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={root}",
            "--dataset.num_episodes=2",
        ],
        timeout=300,
    )
    return root


def corner_ray_length(camera) -> float:
    """Largest distance a pixel's point moves per unit of depth error: its ray at an image corner."""
    return max(
        math.sqrt(1 + ((u - camera.cx) / camera.fx) ** 2 + ((v - camera.cy) / camera.fy) ** 2)
        for u in (0, camera.width - 1)
        for v in (0, camera.height - 1)
    )


def stored_cloud(dataset, frame) -> torch.Tensor:
    """The frame's recorded env cloud as (N, 3): the recorder stores it flat, its (N, D) in the feature's info."""
    return frame[CLOUD].reshape(recorded_cloud_shape(dataset.meta.features[CLOUD]))


def distinct_points(cloud: torch.Tensor) -> torch.Tensor:
    """The points of a cloud without its padding (a short cloud repeats its first point)."""
    return torch.unique(cloud, dim=0)


def face_distance_mm(points: torch.Tensor, calibration) -> torch.Tensor:
    low, high = torch.tensor(calibration.crop_min), torch.tensor(calibration.crop_max)
    return 1000 * torch.cat([points - low, high - points], dim=1).abs().amin(dim=1)


def interior_nearest_mm(ours: torch.Tensor, env: torch.Tensor, calibration, delta_mm: float):
    """Nearest-neighbour distances (mm) to the other cloud of the points of each cloud that lie farther
    than delta from every crop face, and how many points were left out for lying nearer."""
    distance = torch.cdist(ours.double(), env.double()) * 1000
    nearest = []
    left_out = 0
    for points, to_other in ((ours, distance.amin(dim=1)), (env, distance.amin(dim=0))):
        interior = face_distance_mm(points, calibration) > delta_mm
        nearest.append(to_other[interior])
        left_out += int((~interior).sum())
    return nearest, left_out


def check_matches_the_env_cloud(pairs, calibration, delta_mm: float) -> None:
    """pairs: (step cloud, env cloud) of each frame, all points. Every interior point has a twin within delta."""
    worst, chamfer, left_out, total = 0.0, [], 0, 0
    for ours, env in pairs:
        (to_env, to_ours), outside = interior_nearest_mm(ours, env, calibration, delta_mm)
        worst = max(worst, float(to_env.max()), float(to_ours.max()))
        chamfer.append(0.5 * float(to_env.mean() + to_ours.mean()))
        left_out, total = left_out + outside, total + len(ours) + len(env)
    assert worst <= delta_mm, (worst, delta_mm)
    assert max(chamfer) <= delta_mm
    assert left_out < 0.1 * total, (left_out, total)  # the faces leave out a few points, not the scene


@pytest.mark.parametrize("unit", ["mm", "m"])
def test_the_step_cloud_of_a_stored_depth_map_is_the_env_cloud_within_the_quantisation(recorded, unit):
    calibration_dict = load_calibration_file(recorded / DEPTH_CALIBRATION_FILE)
    calibration_dict["cameras"]["corner2"]["depth_unit"] = unit  # how the dataset is loaded below
    calibration = parse_calibration(calibration_dict)
    encoder = SimDepthEncoderConfig()
    depth_error_mm = 0.5 + (0 if unit == "mm" else 500 * (encoder.depth_max - encoder.depth_min) / DEPTH_QMAX)
    delta_mm = depth_error_mm * corner_ray_length(calibration.cameras[0]) + FLOAT_SLACK_MM
    step = DepthToPointCloudStep(calibration=calibration_dict, num_points=ALL_POINTS)
    dataset = LeRobotDataset(REPO_ID, root=recorded, depth_output_unit=unit)
    pairs = []
    for index in range(dataset.num_frames):
        frame = dataset[index]
        ours, env = step.observation({DEPTH: frame[DEPTH][None]})[CLOUD][0], stored_cloud(dataset, frame)
        if unit == "mm":  # the millimetres the env built its cloud from
            assert torch.equal(ours, env)
        pairs.append((distinct_points(ours), distinct_points(env)))
    assert dataset.num_frames > 60 and min(len(env) for _, env in pairs) > 100
    check_matches_the_env_cloud(pairs, calibration, delta_mm)


def test_farthest_point_samples_of_a_stored_depth_map_cover_the_env_cloud_like_its_own_sample(recorded):
    """With N below the valid count, both sides run FPS on clouds that differ by up to DELTA a point, which
    can flip near-ties, so the samples are not the same points. Each interior sampled point still has a
    point of the other sample within DELTA + r, r being the larger covering radius of the two samples
    over their own clouds (its twin is within DELTA, and every point of a cloud within r of its sample)."""
    calibration_dict = load_calibration_file(recorded / DEPTH_CALIBRATION_FILE)
    calibration = parse_calibration(calibration_dict)
    delta_mm = 0.5 * corner_ray_length(calibration.cameras[0]) + FLOAT_SLACK_MM
    num_points = 64
    everything = DepthToPointCloudStep(calibration=calibration_dict, num_points=ALL_POINTS)
    sampled = DepthToPointCloudStep(calibration=calibration_dict, num_points=num_points, sampling="fps")
    dataset = LeRobotDataset(REPO_ID, root=recorded)
    for index in range(0, dataset.num_frames, 8):
        frame = dataset[index]
        ours_all = distinct_points(everything.observation({DEPTH: frame[DEPTH][None]})[CLOUD][0])
        env_all = distinct_points(stored_cloud(dataset, frame))
        ours = sampled.observation({DEPTH: frame[DEPTH][None]})[CLOUD][0]
        env = sample_points(env_all[None], torch.tensor([len(env_all)]), num_points)[0]
        cover = max(
            float(torch.cdist(cloud.double(), sample.double()).amin(dim=1).max()) * 1000
            for cloud, sample in ((ours_all, ours), (env_all, env))
        )
        (to_env, to_ours), _ = interior_nearest_mm(ours, env, calibration, delta_mm)
        assert max(float(to_env.max()), float(to_ours.max())) <= delta_mm + cover


def test_the_step_cloud_of_the_live_depth_frame_in_lerobot_eval_is_the_env_cloud(tmp_path):
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import preprocess_observation

    from lerobot_kanweflow.envs.configs import MetaworldPointCloudEnvConfig

    cfg = MetaworldPointCloudEnvConfig(
        task="reach-v3", image_size=SIZE, num_points=ALL_POINTS, include_depth=True
    )
    env_preprocessor, _ = cfg.get_env_processors()
    vec = make_env(cfg, n_envs=2)["reach-v3"][0]
    pairs = []
    try:
        raw, _ = vec.reset(seed=[0, 1])
        calibration_dict = vec.call("depth_calibration")[0]
        calibration = parse_calibration(calibration_dict)
        delta_mm = (
            0.5 * corner_ray_length(calibration.cameras[0]) + FLOAT_SLACK_MM
        )  # the env rounds to the mm
        step = DepthToPointCloudStep(calibration=calibration_dict, num_points=ALL_POINTS)
        generator = np.random.default_rng(0)
        for _ in range(3):
            # lerobot-eval's order: preprocess_observation -> env preprocessor -> the policy's preprocessor.
            observation = env_preprocessor(preprocess_observation(raw))
            assert observation[DEPTH].dtype == torch.uint16 and observation[DEPTH].shape == (2, 1, SIZE, SIZE)
            clouds = step.observation({DEPTH: observation[DEPTH]})[CLOUD]
            assert torch.equal(clouds, observation[CLOUD])  # the env built its cloud from this frame
            pairs += [(distinct_points(clouds[i]), distinct_points(observation[CLOUD][i])) for i in range(2)]
            raw, *_ = vec.step(generator.uniform(-1, 1, (2, 4)).astype(np.float32))
    finally:
        vec.close()
    check_matches_the_env_cloud(pairs, calibration, delta_mm)


def test_lerobot_train_from_recorded_depth_then_lerobot_eval_in_the_depth_env(recorded, tmp_path):
    calibration_path = recorded / DEPTH_CALIBRATION_FILE
    # The dataset holds the env's clouds too: read only the state and the depth map (the cloud is then
    # built from the depth by the preprocessor).
    inputs = {
        "observation.state": {"type": "STATE", "shape": [9]},
        DEPTH: {"type": "VISUAL", "shape": [1, SIZE, SIZE]},
    }
    train_dir = tmp_path / "train"
    dataset = SimpleNamespace(repo_id=REPO_ID, root=recorded)
    run(
        [
            BIN / "lerobot-train",
            *train_flags(dataset, train_dir, steps=3, batch_size=4, save_freq=3),
            f"--policy.depth.calibration_path={calibration_path}",
            "--policy.depth.num_points=32",
            f"--policy.input_features={json.dumps(inputs)}",
        ],
        timeout=300,
    )
    checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((checkpoint / "config.json").read_text())
    assert set(config["input_features"]) == set(inputs)
    steps = json.loads((checkpoint / "policy_preprocessor.json").read_text())["steps"]
    (depth_step,) = [s for s in steps if s.get("registry_name") == "kanweflow_depth_to_pointcloud"]
    assert depth_step["config"]["calibration"] == load_calibration_file(calibration_path)

    eval_dir = tmp_path / "eval"
    run(
        [
            BIN / "lerobot-eval",
            f"--policy.path={checkpoint}",
            *ENV_FLAGS,
            "--env.episode_length=6",
            "--env.include_depth=true",
            "--env.include_pointcloud=false",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            "--policy.device=cpu",
            f"--output_dir={eval_dir}",
        ],
        timeout=300,
    )
    overall = json.loads((eval_dir / "eval_info.json").read_text())["overall"]
    assert overall["n_episodes"] == 1 and overall["pc_success"] in (0.0, 100.0), overall


def test_the_offline_conversion_writes_the_clouds_the_step_builds_in_training(recorded, tmp_path):
    from lerobot.datasets.factory import resolve_delta_timestamps

    from lerobot_kanweflow import KANWeFlowConfig
    from lerobot_kanweflow.depth.conversion import CONVERSION_FILE
    from lerobot_kanweflow.scripts.kanweflow_depth_to_clouds import DepthToCloudsConfig, depth_to_clouds_main

    output = tmp_path / "clouds"
    depth_to_clouds_main(
        draccus.parse(
            DepthToCloudsConfig,
            args=[
                f"--repo_id={REPO_ID}",
                f"--root={recorded}",
                f"--depth.calibration_path={recorded / DEPTH_CALIBRATION_FILE}",
                "--output_repo_id=local/reach_clouds",
                f"--output_root={output}",
                "--depth.num_points=64",
                "--depth.sampling=fps",
                "--batch_size=16",
            ],
        )
    )
    source = LeRobotDataset(REPO_ID, root=recorded)
    converted = LeRobotDataset("local/reach_clouds", root=output)
    assert DEPTH not in converted.meta.features and tuple(converted.meta.features[CLOUD]["shape"]) == (64, 3)
    assert (converted.num_frames, converted.num_episodes) == (source.num_frames, source.num_episodes)
    assert json.loads((output / CONVERSION_FILE).read_text())["step"]["num_points"] == 64
    calibration_dict = load_calibration_file(recorded / DEPTH_CALIBRATION_FILE)
    step = DepthToPointCloudStep(calibration=calibration_dict, num_points=64, sampling="fps")
    for index in range(source.num_frames):
        frame, stored = source[index], converted[index]
        assert torch.equal(stored[CLOUD], step.observation({DEPTH: frame[DEPTH][None]})[CLOUD][0])
        assert torch.equal(stored["observation.state"], frame["observation.state"])
        assert (
            torch.equal(stored["action"], frame["action"])
            and stored["episode_index"] == frame["episode_index"]
        )
    # Statistics of the new feature, per coordinate like the recorder's (LeRobot's) statistics of a cloud.
    every_point = torch.cat([converted[index][CLOUD] for index in range(converted.num_frames)])
    for name, value in (
        ("min", every_point.amin(0)),
        ("max", every_point.amax(0)),
        ("mean", every_point.mean(0)),
    ):
        np.testing.assert_allclose(converted.meta.stats[CLOUD][name], value.numpy(), rtol=1e-5, atol=1e-6)
    # A training batch: the windows of (cloud) frames a depth policy builds equal the stored windows.
    config = KANWeFlowConfig(depth=DepthConfig(calibration=calibration_dict, num_points=64))
    windows = {}
    for name, dataset_root, repo_id in (
        ("depth", recorded, REPO_ID),
        ("clouds", output, "local/reach_clouds"),
    ):
        meta = LeRobotDataset(repo_id, root=dataset_root).meta
        dataset = LeRobotDataset(
            repo_id, root=dataset_root, delta_timestamps=resolve_delta_timestamps(config, meta)
        )
        windows[name] = next(iter(torch.utils.data.DataLoader(dataset, batch_size=12, shuffle=False)))
    built = step.observation({DEPTH: windows["depth"][DEPTH]})[CLOUD]
    assert built.shape == (12, config.n_obs_steps, 64, 3) and torch.equal(built, windows["clouds"][CLOUD])
