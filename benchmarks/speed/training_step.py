"""The training step before and after each speed lever, side by side in one process (docs/speed.md):

    python -m benchmarks.speed.training_step                # demo and paper widths, 512 and 1024 points
    python -m benchmarks.speed.training_step --quick        # tiny widths: checks the plumbing
    python -m benchmarks.speed.training_step --device=cuda  # a GPU (batch 128 there, as the paper trains)

For every (widths, cloud size) it builds the policy `lerobot-train` trains (Meta-World features,
batch 32) and runs, for each lever setting, from the same seed:

- the loss trajectory of `--trajectory_steps` update steps on seeded batches, noise and times (the
  same for every setting), and the largest relative difference of each setting's losses from the
  first setting's;
- the update step's wall-clock time (forward, backward, clipping, fused AdamW, `update()`), in
  interleaved rounds so that a change of machine load hits every setting alike.

Lever settings, each with the levers of the ones before it ("before" is the step without any):
- `no_grad_chunks`: the point encoder's passes without autograd run a few clouds at a time, 2 MB of
  activation per piece, and pick the winners with `max(dim=1).indices` (`model/point_encoder.py`);
  "before" runs them over the whole batch and picks the winners with `argmax(dim=1)`.
- `target_thread`: the consistency target's pass on a second thread beside the online one
  (`--policy.no_grad_thread`, `policy/no_grad_thread.py`); before it, one after the other.
- `averages_thread`: after the optimizer step, theta^-'s update on that thread beside the acting
  EMA's (the same switch, `policy/weight_averages.py`); before it, one after the other.
- `one_thread`: the whole step with one intra-op thread (what `OMP_NUM_THREADS=1` gives
  `lerobot-train`); the others run with torch's default.
- `bf16_autocast`: the online forward pass under `torch.autocast(bfloat16)`, as `lerobot-train
  --policy.use_amp=true` runs it (the backward pass follows the forward's dtypes; the target pass's
  thread is outside the autocast, which is thread-local). Not exact: its loss deviation is the
  figure that says whether it is exact enough.

`--json PATH` keeps every figure with the machine, its load and the commit.
"""

from __future__ import annotations

import argparse
import statistics
import time
from contextlib import contextmanager
from pathlib import Path

import torch

from ..figures import machine_at_start, source_revision, write_figures
from ..widths import DEMO_WIDTHS, QUICK_WIDTHS
from .overview import random_batch, update_step

# examples/demo.py's SMALL_MODEL, and the config defaults (the paper's widths).
WIDTHS = {"demo": DEMO_WIDTHS["rwkv_kan"], "paper": {}}
SETTINGS = ("before", "no_grad_chunks", "target_thread", "averages_thread", "one_thread", "bf16_autocast")


@contextmanager
def lever_setting(name: str, policy):
    """`policy`'s step as it runs with `name`'s levers and those of the settings before it."""
    from lerobot_kanweflow.model import point_encoder

    if name not in SETTINGS:
        raise ValueError(f"setting: expected one of {SETTINGS}, got {name!r}")
    on = SETTINGS[1 : SETTINGS.index(name) + 1]
    saved = (
        point_encoder.NO_GRAD_CHUNK_ELEMENTS,
        point_encoder.winning_points,
        policy.config.no_grad_thread,
        torch.get_num_threads(),
    )
    if "no_grad_chunks" not in on:
        point_encoder.NO_GRAD_CHUNK_ELEMENTS = 2**62  # one chunk: the whole batch
        point_encoder.winning_points = lambda features: features.argmax(dim=1)
    policy.config.no_grad_thread = "target_thread" in on
    if "target_thread" in on and "averages_thread" not in on:

        def update_on_one_thread():
            policy.config.no_grad_thread = False
            type(policy).update(policy)
            policy.config.no_grad_thread = True

        policy.update = update_on_one_thread
    if "one_thread" in on:
        torch.set_num_threads(1)
    if "bf16_autocast" in on:

        def forward_in_bf16(*args, **kwargs):
            with torch.autocast(torch.device(policy.config.device).type, dtype=torch.bfloat16):
                return type(policy).forward(policy, *args, **kwargs)

        policy.forward = forward_in_bf16
    try:
        yield
    finally:
        point_encoder.NO_GRAD_CHUNK_ELEMENTS, point_encoder.winning_points, policy.config.no_grad_thread = (
            saved[:3]
        )
        policy.__dict__.pop("update", None)
        policy.__dict__.pop("forward", None)
        torch.set_num_threads(saved[3])


def build_policy(widths: dict, num_points: int, seed: int, device: str):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.factory import get_policy_class, make_policy_config

    import lerobot_kanweflow  # noqa: F401  (registers `kanweflow`)

    features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (9,)),
        "observation.pointcloud": PolicyFeature(FeatureType.STATE, (num_points, 3)),
    }
    torch.manual_seed(seed)
    config = make_policy_config(
        "kanweflow",
        input_features=features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        device=device,
        **widths,
    )
    return get_policy_class("kanweflow")(config).to(device)


def loss_trajectory(
    widths: dict, num_points: int, batch_size: int, steps: int, setting: str, device: str
) -> list[float]:
    """Losses of `steps` update steps from seed 0: batch, noise and times seeded by the step index."""
    policy = build_policy(widths, num_points, seed=0, device=device)
    policy.train()
    preset = policy.config.get_optimizer_preset()
    optimizer = preset.build(policy.get_optim_params())
    losses = []
    with lever_setting(setting, policy):
        for index in range(steps):
            batch = random_batch(policy, batch_size, device, seed=index)
            torch.manual_seed(10_000 + index)
            loss, _ = policy.forward(batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), preset.grad_clip_norm)
            optimizer.step()
            policy.update()
            losses.append(loss.item())
    return losses


def step_times(
    widths: dict, num_points: int, batch_size: int, rounds: int, steps_per_round: int, device: str
) -> dict:
    """Median ms per update step of every setting, timed in `rounds` interleaved rounds on one policy
    (each step ends with `loss.item()`, which waits for a GPU)."""
    policy = build_policy(widths, num_points, seed=0, device=device)
    step = update_step(policy, batch_size, device)
    samples: dict[str, list[float]] = {name: [] for name in SETTINGS}
    for _ in range(rounds):
        for name in SETTINGS:
            with lever_setting(name, policy):
                step()  # warm-up: allocations of this setting's sizes
                for _ in range(steps_per_round):
                    start = time.perf_counter()
                    step()
                    samples[name].append((time.perf_counter() - start) * 1e3)
    return {
        name: {
            "median_ms": statistics.median(values),
            "min_ms": min(values),
            "steps": len(values),
            "samples_per_s": batch_size / (statistics.median(values) / 1e3),
        }
        for name, values in samples.items()
    }


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.speed.training_step",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--quick", action="store_true", help="tiny widths, 64 points, a few steps")
    parser.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    parser.add_argument("--batch_size", type=int, help="default 32 on a CPU, 128 on a GPU")
    parser.add_argument("--trajectory_steps", type=int, default=50)
    parser.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds")
    parser.add_argument("--steps_per_round", type=int, default=4)
    parser.add_argument("--json", type=Path, help="write every figure here")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    if args.batch_size is None:
        args.batch_size = 32 if args.device == "cpu" else 128
    if args.quick:
        quick = dict(QUICK_WIDTHS["rwkv_kan"])
        configs = [("quick", quick, 64)]
        args.trajectory_steps, args.rounds, args.steps_per_round = min(args.trajectory_steps, 3), 1, 1
    else:
        configs = [(name, widths, points) for name, widths in WIDTHS.items() for points in (512, 1024)]
    figures = {
        "device": args.device if args.device == "cpu" else torch.cuda.get_device_name(),
        "machine": machine_at_start(),
        "commit": source_revision(),
        "batch_size": args.batch_size,
        "runs": {},
    }
    commit = figures["commit"]
    print(
        f"commit {(commit['commit'] or 'unknown')[:7]}{' (uncommitted changes)' if commit['dirty'] else ''}, "
        f"{figures['machine']['cpu']}, {figures['machine']['cpu_count']} CPUs, {figures['device']}, "
        f"load {figures['machine']['load_average_start'][0]:.2f}; batch {args.batch_size}"
    )
    for name, widths, points in configs:
        trajectories = {
            s: loss_trajectory(widths, points, args.batch_size, args.trajectory_steps, s, args.device)
            for s in SETTINGS
        }
        reference = trajectories[SETTINGS[0]]
        deviation = {
            s: max(abs(a - b) / max(abs(b), 1e-12) for a, b in zip(losses, reference, strict=True))
            for s, losses in trajectories.items()
        }
        times = step_times(widths, points, args.batch_size, args.rounds, args.steps_per_round, args.device)
        base = times[SETTINGS[0]]["samples_per_s"]
        figures["runs"][f"{name}_{points}"] = {
            "times": times,
            "loss_max_relative_deviation": deviation,
            "losses": trajectories,
        }
        for s in SETTINGS:
            row = times[s]
            print(
                f"  {name:5s} widths, {points:4d} points, {s:15s}: {row['median_ms']:7.1f} ms/step "
                f"(min {row['min_ms']:.1f}, {row['steps']} steps), {row['samples_per_s']:6.1f} samples/s, "
                f"x{row['samples_per_s'] / base:.2f}; {len(reference)}-step losses within "
                f"{deviation[s]:.1e} (relative) of before",
                flush=True,
            )
    write_figures(figures, args.json)
    return figures


if __name__ == "__main__":
    main()
