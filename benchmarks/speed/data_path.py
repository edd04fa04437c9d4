"""How fast LeRobot's training data path feeds a point-cloud policy, and how random its sample order is.

Everything goes through `lerobot.datasets.factory.make_dataset`, exactly as `lerobot-train` builds its
dataset (a `TrainPipelineConfig` with our policy config, so the delta timestamps are the policy's), and
through a `DataLoader` configured as `lerobot-train` configures it (map-style: LeRobot's
`EpisodeAwareSampler` with shuffling; `--dataset.streaming=true`: the iterable dataset itself).

- a dataset to time without an environment: `synthetic_dataset.write_synthetic_dataset`.
- `loader_throughput`: samples/s of the loader in this process.
- `order_statistics`: per-batch episode diversity and index gaps of a sample order, to compare the
  streaming reader's shuffle buffer with the map-style sampler's full permutation.
- `python -m benchmarks.speed.data_path`: the two cloud layouts side by side, the same content written once
  as an (N, 3) `Array2D` feature (datasets recorded before) and once flat as `kanweflow-record` writes
  it (`lerobot_kanweflow.cloud_layout`): LeRobot's cost of one cloud from a row to a tensor, and the
  map-style and streaming readers' samples/s in this process, alternating between the layouts over
  `--rounds` rounds so that a change of machine load hits both alike.

    python -m benchmarks.speed.data_path                 # 20 episodes of 100 frames, 1024-point clouds
    python -m benchmarks.speed.data_path --quick         # a small dataset: checks the plumbing
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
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


def loader_throughput(loader, num_batches: int, warmup_batches: int | None = None) -> float:
    """Samples per second over `num_batches` batches of `loader`, after `warmup_batches` untimed ones.

    By default 1 warm-up batch, except for an iterable (streaming) dataset: it fills its shuffle
    buffer before the first sample, so the whole pass from the first batch is timed (what a training
    run waits for). Pass `warmup_batches` to time such a reader after its buffer is full (steady state).
    """
    iterator = iter(loader)
    if warmup_batches is None:
        warmup_batches = 0 if isinstance(loader.dataset, torch.utils.data.IterableDataset) else 1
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


CLOUD = "observation.pointcloud"
LAYOUTS = ("array2d", "flat")


def cloud_to_tensor_ms(dataset, rows: int) -> float:
    """Milliseconds per cloud of LeRobot's map-style formatting: `rows` rows' cloud column from the
    stored table to a tensor (`hf_transform_to_torch`, as `LeRobotDataset[index]` formats every column)."""
    clouds = dataset.hf_dataset.select_columns([CLOUD])
    rows = min(rows, len(clouds))
    _ = clouds[0]  # the first access opens the table
    start = time.perf_counter()
    for index in range(rows):
        _ = clouds[index]
    return 1e3 * (time.perf_counter() - start) / rows


def layout_figures(root: Path, config, quick: bool) -> dict[str, float]:
    """One round of one layout's figures on the dataset at `root`."""
    dataset = training_dataset(root, config)
    map_batches = 2 if quick else 8
    figures = {
        "cloud_to_tensor_ms": cloud_to_tensor_ms(dataset, 50 if quick else 400),
        "map_style_samples_per_s": loader_throughput(training_loader(dataset, 32), map_batches),
    }
    # Streaming in LeRobot 0.6.1 shards over min(files, num_workers): 0 workers would serve nothing. Its
    # steady state: after the first batch (its shuffle buffer of 1000 frames filled), while frames are
    # still read to refill it (the last 1000 frames of a pass come from the buffer alone). A dataset that
    # fits the buffer has no steady state: its whole pass is timed.
    stream = training_loader(training_dataset(root, config, streaming=True, num_workers=1), 32)
    frames = dataset.num_frames
    if frames > 1000 + 2 * 32:
        figures["streaming_samples_per_s"] = loader_throughput(
            stream, (frames - 1000) // 32 - 1, warmup_batches=1
        )
    else:
        figures["streaming_samples_per_s"] = loader_throughput(stream, frames // 32, warmup_batches=0)
    return figures


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.speed.data_path",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--points", type=int, default=1024, help="points per cloud")
    parser.add_argument("--quick", action="store_true", help="4 episodes of 20 frames, 64 points, one round")
    parser.add_argument("--json", type=Path, help="write every figure here")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    from lerobot_kanweflow import KANWeFlowConfig
    from tests.synthetic_dataset import write_synthetic_dataset

    from ..figures import machine_at_start, source_revision, write_figures

    args = parse_args(argv)
    episodes, length, points, rounds = (4, 20, 64, 1) if args.quick else (20, 100, args.points, args.rounds)
    config = KANWeFlowConfig(device="cpu")  # only its delta indices (2 observations, 4 actions) matter here
    figures = {
        "machine": machine_at_start(),
        "commit": source_revision(),
        "torch_threads": torch.get_num_threads(),
        "dataset": {"episodes": episodes, "frames": episodes * length, "points": points},
        "layouts": {},
    }
    commit = figures["commit"]
    print(
        f"commit {(commit['commit'] or 'unknown')[:7]}{' (uncommitted changes)' if commit['dirty'] else ''}, "
        f"{figures['machine']['cpu']}, {figures['machine']['cpu_count']} CPUs, load "
        f"{figures['machine']['load_average_start'][0]:.2f}; {episodes} x {length} frames, {points}-point clouds, "
        "batch 32, 1 process",
        flush=True,
    )
    samples: dict[str, list[dict]] = {layout: [] for layout in LAYOUTS}
    with tempfile.TemporaryDirectory() as tmp:
        roots = {
            layout: write_synthetic_dataset(
                Path(tmp) / layout,
                num_episodes=episodes,
                episode_length=length,
                num_points=points,
                flat_clouds=layout == "flat",
            )
            for layout in LAYOUTS
        }
        for round_index in range(rounds):
            for layout in LAYOUTS:
                run = layout_figures(roots[layout], config, args.quick)
                samples[layout].append(run)
                print(
                    f"  round {round_index + 1}: {layout:7s}: {run['cloud_to_tensor_ms']:.2f} ms per cloud, map-style "
                    f"{run['map_style_samples_per_s']:.0f}, streaming {run['streaming_samples_per_s']:.0f} samples/s",
                    flush=True,
                )
    for layout, runs in samples.items():
        figures["layouts"][layout] = {
            "rounds": runs,
            **{name: statistics.median(run[name] for run in runs) for name in runs[0]},
        }
    base, flat = figures["layouts"]["array2d"], figures["layouts"]["flat"]
    for name in ("cloud_to_tensor_ms", "map_style_samples_per_s", "streaming_samples_per_s"):
        ratio = base[name] / flat[name] if name.endswith("_ms") else flat[name] / base[name]
        figures.setdefault("flat_speedup", {})[name] = ratio
        print(
            f"{name:24s}: Array2D {base[name]:7.2f}, flat {flat[name]:7.2f} (median of {rounds}): x{ratio:.2f}"
        )
    write_figures(figures, args.json)
    return figures


if __name__ == "__main__":
    main()
