"""How fast LeRobot's training data path feeds a point-cloud policy, and how random its sample order is.

Everything goes through `lerobot.datasets.factory.make_dataset`, exactly as `lerobot-train` builds its
dataset (a `TrainPipelineConfig` with our policy config, so the delta timestamps are the policy's), and
through a `DataLoader` configured as `lerobot-train` configures it (map-style: LeRobot's
`EpisodeAwareSampler` with shuffling; `--dataset.streaming=true`: the iterable dataset itself).

- a dataset to time without an environment: `synthetic_dataset.write_synthetic_dataset`.
- `loader_throughput`: samples/s of the loader in this process.
- `order_statistics`: per-batch episode diversity and index gaps of a sample order, to compare the
  streaming reader's shuffle buffer with the map-style sampler's full permutation.
- `lerobot_train_throughput`: a short `lerobot-train` run; its own logged update and data times.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

BIN = Path(sys.executable).parent


def training_dataset(root: str | Path, policy_config, streaming: bool = False, num_workers: int = 0):
    """The dataset `lerobot-train --dataset.root=root [--dataset.streaming=true]` trains `policy_config` on."""
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets.factory import make_dataset

    root = Path(root)
    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id=f"local/{root.name}", root=str(root), streaming=streaming),
        policy=policy_config,
        num_workers=num_workers,
    )
    return make_dataset(cfg)


def training_loader(dataset, batch_size: int, num_workers: int = 0, seed: int = 1000):
    """A DataLoader with `lerobot-train`'s settings for `dataset` (map-style or streaming)."""
    from lerobot.datasets import EpisodeAwareSampler, StreamingLeRobotDataset

    sampler = None
    if not isinstance(dataset, StreamingLeRobotDataset):
        sampler = EpisodeAwareSampler(
            dataset.meta.episodes["dataset_from_index"],
            dataset.meta.episodes["dataset_to_index"],
            episode_indices_to_use=dataset.episodes,
            drop_n_last_frames=0,
            shuffle=True,
            seed=seed,
            absolute_to_relative_idx=dataset.absolute_to_relative_idx,
        )
    return torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers, drop_last=False
    )


def loader_throughput(loader, num_batches: int, warmup_batches: int = 1) -> float:
    """Samples per second over `num_batches` batches of `loader`, after `warmup_batches` untimed ones.

    An iterable (streaming) dataset fills its shuffle buffer before the first sample, so for it the
    whole pass from the first batch is timed (warm-up 0 is forced): that is what a training run waits for.
    """
    iterator = iter(loader)
    if isinstance(loader.dataset, torch.utils.data.IterableDataset):
        warmup_batches = 0
    for _ in range(warmup_batches):
        next(iterator)
    samples, start = 0, time.perf_counter()
    for _ in range(num_batches):
        try:
            batch = next(iterator)
        except StopIteration:
            break
        samples += len(batch["index"])
    return samples / max(time.perf_counter() - start, 1e-9)


def order_statistics(indices: np.ndarray, episode_of: np.ndarray, batch_size: int) -> dict[str, float]:
    """How random a sample order is: indices (S,) frame indices in the order served; episode_of (F,).

    distinct_episodes_per_batch: mean number of different episodes in a batch (a uniform sampler
    gives about min(batch, episodes) for many episodes); same_episode_pairs: fraction of consecutive
    samples from the same episode; median_gap / fraction_gap_le_10: |index difference| of
    consecutive samples (uniform over F frames: median ~0.29 F).
    """
    indices = np.asarray(indices)
    episodes = np.asarray(episode_of)[indices]
    batches = [episodes[i : i + batch_size] for i in range(0, len(episodes) - batch_size + 1, batch_size)]
    gaps = np.abs(np.diff(indices))
    return {
        "distinct_episodes_per_batch": float(np.mean([len(np.unique(b)) for b in batches])),
        "same_episode_pairs": float(np.mean(episodes[1:] == episodes[:-1])),
        "median_gap": float(np.median(gaps)),
        "fraction_gap_le_10": float(np.mean(gaps <= 10)),
    }


def served_order(loader, max_samples: int) -> np.ndarray:
    """The frame indices (`index`) of the first `max_samples` samples `loader` serves."""
    served = []
    for batch in loader:
        served.extend(batch["index"].tolist())
        if len(served) >= max_samples:
            break
    return np.asarray(served[:max_samples])


_LOG_FIELD = re.compile(r"(updt_s|data_s):([0-9.]+)")


def lerobot_train_throughput(
    dataset_root: str | Path,
    output_dir: str | Path,
    policy_flags: list[str],
    batch_size: int,
    steps: int,
    num_workers: int,
    device: str = "cpu",
    streaming: bool = False,
    timeout_s: int = 900,
) -> dict[str, float]:
    """Run `lerobot-train` for `steps` steps and read its own timing of the last log window.

    Returns update_s (forward, backward, optimizer: the model-only step as LeRobot times it), data_s
    (waiting for the loader plus the pre-processor) and samples_per_s = batch / (update_s + data_s).
    """
    dataset_root = Path(dataset_root)
    log_freq = max(1, steps // 2)
    command = [
        str(BIN / "lerobot-train"),
        "--policy.type=kanweflow",
        f"--dataset.repo_id=local/{dataset_root.name}",
        f"--dataset.root={dataset_root}",
        f"--dataset.streaming={str(streaming).lower()}",
        f"--output_dir={output_dir}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--log_freq={log_freq}",
        f"--save_freq={10 * steps}",
        "--save_checkpoint=false",
        "--env_eval_freq=0",
        f"--num_workers={num_workers}",
        f"--policy.device={device}",
        "--policy.push_to_hub=false",
        "--wandb.enable=false",
        *policy_flags,
    ]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s)
    log = proc.stdout + proc.stderr
    if proc.returncode != 0:
        raise RuntimeError(f"lerobot-train failed ({proc.returncode}):\n{log[-4000:]}")
    last = [line for line in log.splitlines() if "updt_s:" in line]
    if not last:
        raise RuntimeError(f"lerobot-train logged no timing line:\n{log[-4000:]}")
    fields = {name: float(value) for name, value in _LOG_FIELD.findall(last[-1])}
    total = fields["updt_s"] + fields["data_s"]
    return {"update_s": fields["updt_s"], "data_s": fields["data_s"], "samples_per_s": batch_size / total}
