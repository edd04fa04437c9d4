"""How fast LeRobot's training data path feeds a point-cloud policy, and how random its sample order is.

Everything goes through `lerobot.datasets.factory.make_dataset`, exactly as `lerobot-train` builds its
dataset (a `TrainPipelineConfig` with our policy config, so the delta timestamps are the policy's), and
through a `DataLoader` configured as `lerobot-train` configures it (map-style: LeRobot's
`EpisodeAwareSampler` with shuffling; `--dataset.streaming=true`: the iterable dataset itself).

- a dataset to time without an environment: `synthetic_dataset.write_synthetic_dataset`.
- `loader_throughput`: samples/s of the loader in this process.
- `order_statistics`: per-batch episode diversity and index gaps of a sample order, to compare the
  streaming reader's shuffle buffer with the map-style sampler's full permutation.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch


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
