"""The exact command lines the benchmark runs: `kanweflow-record`, `lerobot-train`, `lerobot-eval`.

They are the commands a user would type (the report lists them), run from this Python's `bin/`.
"""

import sys
from pathlib import Path

BIN = Path(sys.executable).parent


def record_command(
    env_type: str, task: str, root: Path, num_demos: int, images: bool, num_points: int | None = None
) -> tuple[str, ...]:
    """Expert demos of `task` with clouds; with `images`, the camera image of the same frames as well.

    The recorder is deterministic (scripted expert, reset seeds from 0), so the image and cloud datasets
    hold the same episodes; `pipeline.py` checks that their actions agree.
    """
    command = [
        str(BIN / "kanweflow-record"),
        f"--env.type={env_type}",
        f"--env.task={task}",
        f"--dataset.repo_id=local/{root.name}",
        f"--dataset.root={root}",
        f"--dataset.num_episodes={num_demos}",
        "--dataset.seed=0",
    ]
    if num_points is not None:
        command.append(f"--env.num_points={num_points}")
    if images:
        # PNG frames: no video decoder in the training loop (torchcodec may not load; pyav decodes slower).
        command += ["--env.include_pixels=true", "--dataset.video=false"]
    return tuple(command)


def train_command(
    dataset_root: Path,
    output_dir: Path,
    policy_flags: list[str],
    steps: int,
    save_freq: int,
    batch_size: int,
    seed: int,
    device: str,
    num_workers: int,
    streaming: bool = False,
) -> tuple[str, ...]:
    return (
        str(BIN / "lerobot-train"),
        f"--dataset.repo_id=local/{dataset_root.name}",
        f"--dataset.root={dataset_root}",
        f"--output_dir={output_dir}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={save_freq}",
        f"--log_freq={max(1, min(100, save_freq))}",
        "--env_eval_freq=0",  # checkpoints are evaluated by lerobot-eval, one run each
        f"--num_workers={num_workers}",
        *(("--dataset.streaming=true",) if streaming else ()),
        f"--seed={seed}",
        f"--policy.device={device}",
        "--policy.push_to_hub=false",
        "--wandb.enable=false",
        *policy_flags,
    )


def resume_command(train_config: Path) -> tuple[str, ...]:
    """Continue an interrupted `lerobot-train` from its last checkpoint (LeRobot's own resume)."""
    return (
        str(BIN / "lerobot-train"),
        f"--config_path={train_config}",
        "--resume=true",
    )


def eval_command(
    checkpoint: Path,
    env_type: str,
    task: str,
    output_dir: Path,
    episodes: int,
    episode_length: int | None,
    images: bool,
    seed: int,
    device: str,
    num_points: int | None = None,
    extra_flags: tuple[str, ...] = (),
) -> tuple[str, ...]:
    """`extra_flags`: added last, e.g. an evaluation variant's `--policy.*` overrides of the saved config."""
    command = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={checkpoint}",
        f"--env.type={env_type}",
        f"--env.task={task}",
        f"--eval.n_episodes={episodes}",
        # One env: no env worker processes competing with the policy for a few CPU cores.
        "--eval.batch_size=1",
        f"--policy.device={device}",
        f"--seed={seed}",
        f"--output_dir={output_dir}",
    ]
    if episode_length is not None:
        command.append(f"--env.episode_length={episode_length}")
    if num_points is not None:
        command.append(f"--env.num_points={num_points}")
    if images:
        command.append("--env.include_pixels=true")
    command += extra_flags
    return tuple(command)
