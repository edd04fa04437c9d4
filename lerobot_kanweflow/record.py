"""Record point-cloud demonstrations into a LeRobotDataset (v3): `kanweflow-record`
(`scripts/kanweflow_record.py`).

    kanweflow-record --env.type=metaworld_pointcloud --env.task=reach-v3 \
        --dataset.repo_id=local/reach_pc --dataset.root=DIR --dataset.num_episodes=10
    kanweflow-record --env.type=adroit_pointcloud --env.task=door --source=minari \
        --minari.dataset_path=~/.minari/datasets/D4RL/door/expert-v2 \
        --dataset.repo_id=local/door_pc --dataset.root=DIR --dataset.num_episodes=10

Sources:
    expert  Meta-World's scripted policies (`metaworld.policies`, via LeRobot's TASK_POLICY_MAPPING).
            DP3's rule: only successful episodes are kept; a failed attempt is dropped and retried
            with the next reset seed. Seeds start at `--dataset.seed` for every task.
    minari  Replays the states of a Minari Adroit dataset in the env and renders its clouds
            (`envs/minari_conversion.py`).

Dataset: the keys the env gives a policy (`envs/dataset_frames.py`): `observation.state`,
`observation.pointcloud` (float32 (N, 3) or (N, 6) clouds stored flat, (N*D,) with `info.cloud_shape`
[N, D], `cloud_layout.py`; none with `--env.include_pointcloud=false`),
`observation.image` with `--env.include_pixels=true`, and `action`. With `--env.include_depth=true`
the camera's depth map is a LeRobot depth feature `observation.images.<cam>_depth` (uint16 mm frames,
`info.is_depth_map`; 12-bit video quantised by `--dataset.depth_encoder.*`, or lossless TIFF with
`--dataset.video=false`), the image is `observation.images.<cam>`, and the camera's calibration is
written to `meta/depth_calibration.json` (`DEPTH_CALIBRATION_FILE`). fps from the env config; the
task string of every frame is the task's natural-language description (what `lerobot-eval` passes
as `task`). `--env.task` may be a comma list or a difficulty group: one multi-task dataset, with
`--dataset.num_episodes` successful episodes per task.

Interrupting (Ctrl-C) keeps every finished episode: episodes are written whole, and the dataset is
finalized on the way out, so it stays loadable. `--resume=true` appends to an existing dataset until
each task has `num_episodes`, continuing from the next unused seed; it refuses an env config or a
depth quantisation that differs from the dataset's, and a dataset whose clouds are stored (N, D)
(convert it first: `kanweflow-flatten-clouds`). `recording_log.json` in the dataset
root lists, per kept episode, its task, length and source (expert: reset seed and attempt
number; minari: the Minari episode id), and every failed expert attempt.
"""

import json
import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot.configs import DepthEncoderConfig
from lerobot.configs.video import DEPTH_QMAX
from lerobot.datasets import LeRobotDataset
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import DEFAULT_FEATURES

from lerobot_kanweflow.cloud_layout import is_flat_cloud, recorded_cloud_shape
from lerobot_kanweflow.constants import OBS_POINTCLOUD
from lerobot_kanweflow.depth.calibration import save_calibration_file
from lerobot_kanweflow.envs.configs import PointCloudEnvConfig
from lerobot_kanweflow.envs.dataset_frames import Frame, dataset_features, observation_frame
from lerobot_kanweflow.envs.minari_conversion import iter_minari_episodes

RECORDING_LOG = "recording_log.json"
# Under meta/: LeRobot downloads a hub dataset's meta/ folder first (`LeRobotDatasetMetadata`), so
# the calibration arrives with the metadata, before (or without) the episodes' data and videos.
DEPTH_CALIBRATION_FILE = "meta/depth_calibration.json"
# The depth quantisers' parameters a dataset records in `info` (video.<name>), as LeRobot reads them back.
DEPTH_QUANTISER_FIELDS = ("depth_min", "depth_max", "shift", "use_log")


@dataclass
class SimDepthEncoderConfig(DepthEncoderConfig):
    """LeRobot's depth video encoder (12-bit lossless HEVC), quantising 0-2 m linearly by default.

    Codes every 2000 / 4095 = 0.49 mm: an integer-millimetre depth map (what the envs and real depth
    cameras emit) comes back exact when loaded in mm (`--dataset.depth_output_unit=mm`, LeRobot
    rounds to the millimetre) and within 0.25 mm in metres. 0 (no reading) stays 0. LeRobot's own
    default (log codes over 0.01-10 m) steps by 1.35-1.68 mm over Meta-World's 0.6-1.6 m of workspace
    depth. Farther than 2 m is clipped to 2 m, beyond every crop box's depth here (checked against
    the calibration's `max_depth_m` before recording; docs/recording.md has the measured errors).
    A subclass rather than a default instance: draccus builds a nested config from its class
    defaults when one field is overridden (`--dataset.depth_encoder.depth_max=3`).
    """

    depth_min: float = 0.0
    depth_max: float = 2.0
    use_log: bool = False


@dataclass
class DatasetRecordConfig:
    repo_id: str = "local/kanweflow_pointcloud"
    root: str | None = None  # default: $HF_LEROBOT_HOME/<repo_id>
    num_episodes: int = 10  # successful episodes per task (the paper uses 10 demos per task)
    seed: int = 0  # reset seed of each task's first attempt
    max_attempts: int = 100  # per task; guards against an expert that never succeeds
    video: bool = True  # store images and depth maps as videos (false: PNG images, TIFF depth maps)
    # Codec and quantiser of depth-map videos (`--dataset.depth_encoder.depth_max=...`, as lerobot-record).
    depth_encoder: SimDepthEncoderConfig = field(default_factory=SimDepthEncoderConfig)


@dataclass
class MinariSourceConfig:
    dataset_path: str | None = None  # a Minari dataset directory (the one holding data/), or a local id
    min_goal_steps: int = 10  # DP3's Adroit demo rule: keep episodes with >= 10 goal-achieved steps


@dataclass
class RecordConfig:
    env: EnvConfig = field(default_factory=lambda: EnvConfig.get_choice_class("metaworld_pointcloud")())
    dataset: DatasetRecordConfig = field(default_factory=DatasetRecordConfig)
    source: str = "expert"  # expert | minari
    minari: MinariSourceConfig = field(default_factory=MinariSourceConfig)
    resume: bool = False

    def __post_init__(self):
        if not isinstance(self.env, PointCloudEnvConfig):
            raise ValueError(
                f"env.type must be metaworld_pointcloud or adroit_pointcloud, got {self.env.type!r}"
            )
        if self.source not in ("expert", "minari"):
            raise ValueError(f"source must be 'expert' or 'minari', got {self.source!r}")
        if self.source == "minari" and not self.minari.dataset_path:
            raise ValueError("minari.dataset_path is required with --source=minari")
        if self.dataset.num_episodes <= 0:
            raise ValueError(f"dataset.num_episodes must be positive, got {self.dataset.num_episodes}")


@dataclass
class RecordingLog:
    """Bookkeeping beside the dataset: kept episodes, failed attempts, next seed per task."""

    episodes: list[dict] = field(default_factory=list)
    failed_attempts: list[dict] = field(default_factory=list)
    next_seed: dict[str, int] = field(default_factory=dict)

    @classmethod
    def load(cls, root: Path) -> "RecordingLog":
        path = root / RECORDING_LOG
        return cls(**json.loads(path.read_text())) if path.exists() else cls()

    def save(self, root: Path) -> None:
        (root / RECORDING_LOG).write_text(json.dumps(asdict(self), indent=1))

    def kept(self, task: str) -> int:
        return sum(ep["task"] == task for ep in self.episodes)


def open_dataset(cfg: RecordConfig) -> LeRobotDataset:
    """Create the dataset, or reopen it for appending with `--resume=true` (features must match)."""
    features = dataset_features(cfg.env, cfg.dataset.video)
    if not cfg.resume:
        return LeRobotDataset.create(
            repo_id=cfg.dataset.repo_id,
            fps=cfg.env.fps,
            features=features,
            root=cfg.dataset.root,
            robot_type=cfg.env.type,
            use_videos=cfg.dataset.video,
            depth_encoder=cfg.dataset.depth_encoder,
        )
    if cfg.dataset.root is None:
        raise ValueError("dataset.root is required with --resume=true")
    dataset = LeRobotDataset.resume(
        repo_id=cfg.dataset.repo_id, root=cfg.dataset.root, depth_encoder=cfg.dataset.depth_encoder
    )
    recorded = {key: ft for key, ft in dataset.features.items() if key not in DEFAULT_FEATURES}
    if set(recorded) != set(features):
        raise ValueError(
            f"--resume=true: dataset at {cfg.dataset.root} has features {sorted(recorded)}, but the env "
            f"config gives {sorted(features)} (check env.include_pointcloud / include_pixels / include_depth)"
        )
    for key, spec in features.items():
        existing = recorded[key]
        if key == OBS_POINTCLOUD:
            _check_same_cloud_layout(cfg.dataset.root, existing, spec)
        if tuple(existing["shape"]) != tuple(spec["shape"]) or existing["dtype"] != spec["dtype"]:
            raise ValueError(
                f"--resume=true: dataset at {cfg.dataset.root} has feature {key}={existing}, "
                f"but the env config gives {spec['dtype']} of shape {spec['shape']} (dataset.video)"
            )
        if key in dataset.meta.depth_keys:
            _check_same_depth_quantiser(key, existing.get("info") or {}, cfg.dataset.depth_encoder)
    return dataset


def _check_same_cloud_layout(root: str, recorded: dict, spec: dict) -> None:
    """Appended clouds must be stored as the recorded ones: flat, with the same (N, D)."""
    if not is_flat_cloud(recorded):
        raise ValueError(
            f"--resume=true: dataset at {root} stores {OBS_POINTCLOUD} as {tuple(recorded['shape'])} arrays, the "
            "recorder stores clouds flat; convert the dataset first: kanweflow-flatten-clouds "
            f"--root={root} --output_root=NEW_DIR, then resume NEW_DIR"
        )
    if recorded_cloud_shape(recorded) != recorded_cloud_shape(spec):
        raise ValueError(
            f"--resume=true: dataset at {root} has {OBS_POINTCLOUD} clouds of shape {recorded_cloud_shape(recorded)}, "
            f"but the env config gives {recorded_cloud_shape(spec)} (check env.num_points / use_rgb)"
        )


def _check_same_depth_quantiser(key: str, info: dict, encoder: DepthEncoderConfig) -> None:
    """Appended depth videos must be quantised like the recorded ones, which LeRobot decodes with one
    set of parameters per feature (`info`)."""
    for name in DEPTH_QUANTISER_FIELDS:
        recorded = info.get(f"video.{name}")
        if recorded is not None and recorded != getattr(encoder, name):
            raise ValueError(
                f"--resume=true: {key} was recorded with depth_encoder.{name}={recorded}, "
                f"got dataset.depth_encoder.{name}={getattr(encoder, name)}"
            )


def depth_calibration(cfg: RecordConfig) -> dict:
    """The env camera's calibration, refusing a depth quantiser that clips depths the crop box keeps."""
    calibration = cfg.env.depth_calibration()
    encoder = cfg.dataset.depth_encoder
    farthest = max(camera["max_depth_m"] for camera in calibration["cameras"].values())
    if cfg.dataset.video:
        if farthest > encoder.depth_max:
            raise ValueError(
                f"dataset.depth_encoder.depth_max={encoder.depth_max} m clips depths of the crop box "
                f"(up to {farthest} m from the camera); raise it above {farthest}"
            )
        if not encoder.use_log:
            logging.info(
                "Depth video: 12-bit codes every %.2f mm over [%g, %g] m",
                1000.0 * (encoder.depth_max - encoder.depth_min) / DEPTH_QMAX,
                encoder.depth_min,
                encoder.depth_max,
            )
    return calibration


def write_depth_calibration(calibration: dict, root: Path, resume: bool) -> Path:
    """Write `<root>/meta/depth_calibration.json`; on resume, check the existing one is the same."""
    path = root / DEPTH_CALIBRATION_FILE
    if resume and path.exists():
        if json.loads(path.read_text()) != calibration:
            raise ValueError(
                f"--resume=true: the env's camera calibration differs from the dataset's {path} "
                "(camera, image size or crop box changed)"
            )
        return path
    return save_calibration_file(calibration, path)


def write_episode(dataset: LeRobotDataset, frames: list[Frame]) -> None:
    for frame in frames:
        dataset.add_frame(frame)
    # One camera's image and depth videos are small; LeRobot's parallel encoding would fork this
    # multi-threaded process (renderer, torch), which Python warns may deadlock the child.
    dataset.save_episode(parallel_encoding=False)


def run_expert_episode(
    env_cfg: PointCloudEnvConfig, env, expert: Callable, seed: int, task: str
) -> tuple[list[Frame], bool]:
    """Roll the expert out from `reset(seed)` until success or truncation.

    Returns the frames (observation before each step + the action applied, clipped to the
    [-1, 1] action box the env applies anyway) and whether the episode succeeded.
    """
    obs, _ = env.reset(seed=seed)
    frames: list[Frame] = []
    low, high = env.action_space.low, env.action_space.high
    while True:
        action = np.clip(expert(env), low, high)
        frames.append(observation_frame(env_cfg, obs, action, task))
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return frames, bool(info["is_success"])


def _expert_episodes(cfg: RecordConfig, log: RecordingLog) -> Iterator[tuple[str, dict, list[Frame]]]:
    """Yield (task, {seed, attempt}, frames) for successful expert episodes until each task has enough."""
    for task in cfg.env.all_tasks():
        needed = cfg.dataset.num_episodes - log.kept(task)
        if needed <= 0:
            continue
        env = cfg.env.make_task_env(task)
        expert = cfg.env.make_expert(task)
        description = env.task_description
        seed = log.next_seed.get(task, cfg.dataset.seed)
        attempts = 0
        try:
            with tqdm(total=needed, desc=f"{task} demos", unit="ep") as bar:
                while needed > 0:
                    if attempts >= cfg.dataset.max_attempts:
                        raise RuntimeError(
                            f"{task}: the expert failed {attempts} attempts in a row budget "
                            f"(dataset.max_attempts={cfg.dataset.max_attempts}); raise it or check the env"
                        )
                    attempts += 1
                    frames, success = run_expert_episode(cfg.env, env, expert, seed, description)
                    log.next_seed[task] = seed + 1
                    if success:
                        yield task, {"seed": seed, "attempt": attempts}, frames
                        needed -= 1
                        bar.update()
                    else:
                        logging.info(
                            "%s: seed %d failed after %d steps; retrying with the next seed",
                            task,
                            seed,
                            len(frames),
                        )
                        log.failed_attempts.append({"task": task, "seed": seed, "length": len(frames)})
                    bar.set_postfix(attempts=attempts)
                    seed += 1
        finally:
            env.close()


def record(cfg: RecordConfig) -> Path:
    """Record (or convert) demonstrations as configured; returns the dataset root."""
    calibration = depth_calibration(cfg) if cfg.env.include_depth else None
    dataset = open_dataset(cfg)
    root = Path(dataset.root)
    if calibration is not None:
        logging.info("Depth calibration: %s", write_depth_calibration(calibration, root, cfg.resume))
    log = RecordingLog.load(root) if cfg.resume else RecordingLog()
    if cfg.source == "minari":
        episodes = iter_minari_episodes(
            cfg.minari.dataset_path, cfg.env, cfg.dataset.num_episodes, log, cfg.minari.min_goal_steps
        )
    else:
        episodes = _expert_episodes(cfg, log)
    start = time.perf_counter()
    num_frames = 0
    try:
        for task, source, frames in episodes:
            write_episode(dataset, frames)
            num_frames += len(frames)
            log.episodes.append(
                {"episode_index": dataset.num_episodes - 1, "task": task, "length": len(frames), **source}
            )
            log.save(root)
    except KeyboardInterrupt:
        logging.warning("Interrupted: keeping the %d episodes saved so far.", len(log.episodes))
    finally:
        dataset.finalize()
        log.save(root)
    elapsed = time.perf_counter() - start
    logging.info(
        "Dataset %s: %d episodes (%d frames recorded in %.1f s, %.1f ms per frame); "
        "%d failed attempts dropped; log in %s",
        root,
        dataset.num_episodes,
        num_frames,
        elapsed,
        1e3 * elapsed / max(num_frames, 1),
        len(log.failed_attempts),
        root / RECORDING_LOG,
    )
    return root
