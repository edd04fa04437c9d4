"""Shared pieces of the deployment tests: tiny checkpoints whose features match the sim robot, and
`lerobot-rollout` on the sim robot with the policy's work counted.

Checkpoints are trained once per test process (2 steps of `lerobot-train` on a tiny synthetic or
recorded dataset) and reused by every test module that asks for them.
"""

import atexit
import functools
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from lerobot_cli import BIN, ENV, run, train_flags
from synthetic_dataset import (
    ACTION_DIM,
    STATE_DIM,
    TINY_POINTS,
    make_tiny_pointcloud_dataset,
    write_synthetic_dataset,
)

from lerobot_kanweflow.robots.metaworld_sim_robot import ACTION_NAMES, STATE_NAMES

SIM_TASK = "reach-v3"
SIM_CAMERA = "corner2"
SIM_IMAGE_SIZE = 32  # small frames: the robot renders them on the CPU every control tick
SIM_POINTS = TINY_POINTS

DEPTH_KEY = f"observation.images.{SIM_CAMERA}_depth"
ROLLOUT_PROBE = Path(__file__).parent / "rollout_probe.py"
# One intra-op thread: the control loop, LeRobot's RTC thread and the renderer share two cores.
ROLLOUT_ENV = {**ENV, "OMP_NUM_THREADS": "1"}

_WORKDIR = Path(tempfile.mkdtemp(prefix="kanweflow_deploy_tests_"))
atexit.register(shutil.rmtree, _WORKDIR, ignore_errors=True)


def sim_robot_config(tmp_dir: Path, **overrides):
    """A `MetaworldSimRobotConfig` with the tests' small frames, its LeRobot calibration dir in `tmp_dir`."""
    from lerobot_kanweflow.robots import MetaworldSimRobotConfig

    kwargs = {
        "task": SIM_TASK,
        "camera": SIM_CAMERA,
        "image_size": SIM_IMAGE_SIZE,
        "num_points": SIM_POINTS,
        "calibration_dir": Path(tmp_dir) / "lerobot_calibration",
    }
    kwargs.update(overrides)
    return MetaworldSimRobotConfig(**kwargs)


def sim_robot_flags(tmp_dir: Path) -> list[str]:
    """The same robot as `--robot.*` flags of `lerobot-rollout`."""
    return [
        "--robot.type=kanweflow_sim_metaworld",
        f"--robot.task={SIM_TASK}",
        f"--robot.camera={SIM_CAMERA}",
        f"--robot.image_size={SIM_IMAGE_SIZE}",
        f"--robot.calibration_dir={Path(tmp_dir) / 'lerobot_calibration'}",
    ]


def make_tiny_image_dataset(root: Path, repo_id="local/tiny_sim_images"):
    """A LeRobotDataset with the sim robot's features: `observation.state` (9,) named like the robot's
    state, `observation.images.corner2` (32, 32, 3) images and `action` (4,) named like its actions."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    assert len(STATE_NAMES) == STATE_DIM and len(ACTION_NAMES) == ACTION_DIM
    write_synthetic_dataset(
        root,
        repo_id,
        num_episodes=2,
        episode_length=16,
        num_points=None,
        image_key=f"observation.images.{SIM_CAMERA}",
        image_size=SIM_IMAGE_SIZE,
        state_names=STATE_NAMES,
        action_names=ACTION_NAMES,
        task="reach",
    )
    return LeRobotDataset(repo_id, root=root)


def _train(dataset, name: str, extra_flags: list[str]) -> Path:
    out = _WORKDIR / name
    run([BIN / "lerobot-train", *train_flags(dataset, out, steps=2, batch_size=4, save_freq=2), *extra_flags])
    return out / "checkpoints" / "last" / "pretrained_model"


@functools.cache
def _image_dataset():
    return make_tiny_image_dataset(_WORKDIR / "image_data")


@functools.cache
def _cloud_dataset():
    return make_tiny_pointcloud_dataset(_WORKDIR / "cloud_data")


@functools.cache
def image_checkpoint() -> Path:
    """A tiny KAN-We-Flow checkpoint trained on `observation.state` + `observation.images.corner2`."""
    return _train(
        _image_dataset(), "image_policy", [f"--policy.image_resize_shape=[{SIM_IMAGE_SIZE},{SIM_IMAGE_SIZE}]"]
    )


@functools.cache
def task_conditioned_image_checkpoint() -> Path:
    """`image_checkpoint`'s training with `--policy.task_conditioning=true`: its vocabulary is the dataset's
    one task, "reach"."""
    return _train(
        _image_dataset(),
        "task_image_policy",
        [
            f"--policy.image_resize_shape=[{SIM_IMAGE_SIZE},{SIM_IMAGE_SIZE}]",
            "--policy.task_conditioning=true",
        ],
    )


@functools.cache
def cloud_checkpoint() -> Path:
    """A tiny KAN-We-Flow checkpoint trained on `observation.state` + `observation.pointcloud` (64, 3)."""
    return _train(_cloud_dataset(), "cloud_policy", [])


@functools.cache
def task_conditioned_cloud_checkpoint() -> Path:
    """`cloud_checkpoint`'s training with `--policy.task_conditioning=true`: its vocabulary is the dataset's
    one task, "reach the point"."""
    return _train(_cloud_dataset(), "task_cloud_policy", ["--policy.task_conditioning=true"])


@pytest.fixture(scope="module")
def checkpoint_root(tmp_path_factory) -> Path:
    """A policy server's --checkpoint_root holding a copy of the tiny cloud checkpoint as `cloud`."""
    root = tmp_path_factory.mktemp("checkpoint_root")
    shutil.copytree(cloud_checkpoint(), root / "cloud")
    return root


@functools.cache
def robot_calibration_file() -> Path:
    """The calibration the sim robot (the tests' camera settings) writes on connect."""
    from lerobot.robots import make_robot_from_config

    path = _WORKDIR / "robot_calibration.json"
    robot = make_robot_from_config(sim_robot_config(_WORKDIR, depth_calibration_path=str(path)))
    robot.connect()
    robot.disconnect()
    return path


@functools.cache
def recorded_rgbd_dataset():
    """Two expert episodes of the sim robot's task recorded by `kanweflow-record` with the robot's camera
    settings: the env's clouds (`observation.pointcloud` (SIM_POINTS, 3), the recorder's default) and its
    RGB-D frames (`--env.include_depth=true --env.include_pixels=true`), lossless (`--dataset.video=false`)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = _WORKDIR / "rgbd_data"
    run(
        [
            sys.executable,
            "-m",
            "lerobot_kanweflow.scripts.kanweflow_record",
            "--env.type=metaworld_pointcloud",
            f"--env.task={SIM_TASK}",
            f"--env.camera_name={SIM_CAMERA}",
            f"--env.image_size={SIM_IMAGE_SIZE}",
            f"--env.num_points={SIM_POINTS}",
            "--env.include_depth=true",
            "--env.include_pixels=true",
            "--env.episode_length=80",
            "--dataset.repo_id=local/sim_rgbd",
            f"--dataset.root={root}",
            "--dataset.num_episodes=2",
            "--dataset.video=false",
        ]
    )
    return LeRobotDataset("local/sim_rgbd", root=root)


def _input_features(**features) -> str:
    return "--policy.input_features=" + json.dumps(
        {key: {"type": kind, "shape": list(shape)} for key, (kind, shape) in features.items()}
    )


@functools.cache
def depth_checkpoint() -> Path:
    """A tiny checkpoint trained on state + the recorded `corner2_depth` frames with the robot's calibration."""
    return _train(
        recorded_rgbd_dataset(),
        "depth_policy",
        [
            f"--policy.depth.calibration_path={robot_calibration_file()}",
            f"--policy.depth.num_points={SIM_POINTS}",
            _input_features(
                **{
                    "observation.state": ("STATE", (STATE_DIM,)),
                    DEPTH_KEY: ("VISUAL", (1, SIM_IMAGE_SIZE, SIM_IMAGE_SIZE)),
                }
            ),
        ],
    )


@functools.cache
def env_cloud_checkpoint() -> Path:
    """A tiny checkpoint trained on state + the env's recorded clouds (the point-cloud env's default data)."""
    return _train(
        recorded_rgbd_dataset(),
        "env_cloud_policy",
        [
            _input_features(
                **{
                    "observation.state": ("STATE", (STATE_DIM,)),
                    "observation.pointcloud": ("STATE", (SIM_POINTS, 3)),
                }
            ),
        ],
    )


def rollout(checkpoint, tmp_path, *flags) -> tuple[str, dict[str, int]]:
    """`lerobot-rollout --strategy.type=base` of `checkpoint` on the sim robot for 2 s at 10 fps, through
    `rollout_probe.py`. Checks that it finished and sent actions; returns the log and the probe's counts
    (chunks, network evaluations, depth frames turned into clouds, actions sent)."""
    cmd = [
        sys.executable,
        ROLLOUT_PROBE,
        "--strategy.type=base",
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        *sim_robot_flags(tmp_path),
        "--duration=2",
        "--fps=10",
        "--play_sounds=false",
        *flags,
    ]
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=600, env=ROLLOUT_ENV)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-6000:]
    assert "Rollout finished" in log, log[-6000:]
    sent = [int(n) for n in re.findall(r"disconnected after (\d+) actions", log)]
    assert sent and sent[-1] > 0, log[-6000:]
    counts = re.findall(r"KANWEFLOW_PROBE chunks=(\d+) network=(\d+) clouds=(\d+)", log)
    assert counts, log[-6000:]
    chunks, network, clouds = map(int, counts[-1])
    return log, {"chunks": chunks, "network": network, "clouds": clouds, "actions": sent[-1]}
