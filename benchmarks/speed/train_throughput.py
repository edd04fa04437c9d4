"""`lerobot-train`'s samples/s with this checkout's plugin against an earlier commit's, side by side:

    python -m benchmarks.speed.train_throughput --baseline=f85cbf1
    python -m benchmarks.speed.train_throughput --baseline=f85cbf1 --widths=demo   # the demo's widths only
    python -m benchmarks.speed.train_throughput --baseline=f85cbf1 --quick   # tiny widths: checks the plumbing

The baseline commit's package is unpacked into a temporary folder (`git archive`) and put first on
`PYTHONPATH`, so LeRobot's plugin discovery imports it instead of the installed one; everything else
(LeRobot, torch, the dataset, the flags) is shared. For each widths (the demo's and the paper's) it
trains `--policy.type=kanweflow` on one synthetic dataset of Meta-World shapes (10 episodes of 52
frames, 1024-point clouds, 9-d state, 4-d action: the size of the paper's 10 demos of one task),
written twice with the same content: clouds stored flat as `kanweflow-record` writes them
(`lerobot_kanweflow.cloud_layout`), and as (N, 3) `Array2D` arrays as datasets recorded before
(the only layout the baseline reads). The versions: `baseline` and `current_array2d` (this
checkout) on the (N, 3) dataset, `current` and `current_bf16` on the flat one. Each run uses the
streaming reader and one worker (`make demo`'s reader), batch 32, timed by `train_run.train_run`:
the wall-clock rate between the first and the last log line, and LeRobot's `updt_s` and `data_s`.
Runs alternate between the versions over `--rounds` rounds, so that a change of machine load hits
both alike. Each run is one row: its version, widths, `OMP_NUM_THREADS` and the figures. `--json PATH` keeps them
all with the machine, its load and both commits. The version `current_bf16` is this checkout with
`--policy.use_amp=true` (the forward pass under bfloat16 autocast): not the same numerics, so an
option, measured beside the exact levers (its loss deviation: `benchmarks.speed.training_step`).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
from pathlib import Path

from tests.synthetic_dataset import write_synthetic_dataset

from ..arms import override_flags
from ..figures import machine_at_start, source_revision, write_figures
from ..flags import comma_list
from ..widths import DEMO_WIDTHS, QUICK_WIDTHS
from .checkout import REPOSITORY, full_commit, unpack_commit
from .train_run import train_run

# examples/demo.py's widths and the config defaults (the paper's); --quick trains the quick preset.
WIDTHS = {"demo": DEMO_WIDTHS["rwkv_kan"], "paper": {}}


# Extra `lerobot-train` flags of each version, and the cloud layout of the dataset it trains on.
VERSION_FLAGS = {
    "baseline": [],
    "current_array2d": [],
    "current": [],
    "current_bf16": ["--policy.use_amp=true"],
}
VERSION_LAYOUT = {
    "baseline": "array2d",
    "current_array2d": "array2d",
    "current": "flat",
    "current_bf16": "flat",
}


def run_with_code(
    code_root: Path,
    dataset_root: Path,
    output_dir: Path,
    flags: list[str],
    steps: int,
    log_freq: int,
    threads: int | None,
) -> dict:
    """`train_run.train_run` at batch 32 with `flags` and the plugin found first under `code_root`,
    `OMP_NUM_THREADS=threads` (None: torch's default)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(code_root), os.environ.get("PYTHONPATH", "")]))
    env.pop("OMP_NUM_THREADS", None)
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    return train_run(dataset_root, output_dir, flags, batch_size=32, steps=steps, log_freq=log_freq, env=env)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.speed.train_throughput",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--baseline", required=True, help="the commit to compare this checkout against")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--widths", default=",".join(WIDTHS), help=f"comma list of {sorted(WIDTHS)}")
    parser.add_argument("--quick", action="store_true", help="tiny widths, 64 points, a few steps")
    parser.add_argument("--json", type=Path, help="write every figure here")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    if args.quick:
        configs, points, steps, log_freq, rounds = {"quick": QUICK_WIDTHS["rwkv_kan"]}, 64, 6, 2, 1
    else:
        names = comma_list(args.widths, "--widths")
        unknown = sorted(set(names) - set(WIDTHS))
        if unknown:
            raise SystemExit(f"--widths: unknown {unknown}; choose from {sorted(WIDTHS)}")
        configs, points, steps, log_freq, rounds = (
            {name: WIDTHS[name] for name in names},
            1024,
            70,
            10,
            args.rounds,
        )
    # (widths, version, OMP_NUM_THREADS): the baseline with torch's default, this checkout with it (on
    # each layout) and, at the demo's widths, with one thread (what docs/speed.md recommends there on
    # two cores); then this checkout in bfloat16 with the faster of those thread settings.
    one_thread = ("demo", "quick")
    runs = [
        (name, version, None) for name in configs for version in ("baseline", "current_array2d", "current")
    ]
    runs += [
        (name, version, 1)
        for name in configs
        if name in one_thread
        for version in ("current_array2d", "current")
    ]
    runs += [(name, "current_bf16", 1 if name in one_thread else None) for name in configs]
    baseline = full_commit(args.baseline)
    figures = {
        "machine": machine_at_start(),
        "commit": source_revision(),
        "baseline": baseline,
        "runs": {},
    }
    commit = figures["commit"]
    print(
        f"commit {(commit['commit'] or 'unknown')[:7]}{' (uncommitted changes)' if commit['dirty'] else ''} "
        f"against {baseline[:7]}, {figures['machine']['cpu']}, {figures['machine']['cpu_count']} CPUs, "
        f"load {figures['machine']['load_average_start'][0]:.2f}; batch 32, {points} points, {steps} steps"
    )
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        roots = {
            "baseline": unpack_commit(baseline, tmp / "baseline"),
            "current_array2d": REPOSITORY,
            "current": REPOSITORY,
            "current_bf16": REPOSITORY,
        }
        datasets = {
            layout: write_synthetic_dataset(
                tmp / f"clouds_{layout}",
                num_episodes=10,
                episode_length=52,
                num_points=points,
                flat_clouds=layout == "flat",
            )
            for layout in ("array2d", "flat")
        }
        samples: dict[str, list[dict]] = {}
        for round_index in range(rounds):
            for name, version, threads in runs:
                key = f"{name}/{version}/{threads or 'default'}"
                run = run_with_code(
                    roots[version],
                    datasets[VERSION_LAYOUT[version]],
                    tmp / f"train_{round_index}_{key.replace('/', '_')}",
                    override_flags(configs[name]) + VERSION_FLAGS[version],
                    steps,
                    log_freq,
                    threads,
                )
                samples.setdefault(key, []).append(run)
                print(
                    f"  round {round_index + 1}: {name:5s} widths, {version:15s}, OMP_NUM_THREADS={threads or 'default':7}: "
                    f"updt_s {run['update_s']:.3f}, data_s {run['data_s']:.3f} -> {run['samples_per_s']:.1f} samples/s",
                    flush=True,
                )
    for key, rounds_of_key in samples.items():
        name = key.split("/")[0]
        rate = statistics.median(r["samples_per_s"] for r in rounds_of_key)
        base = statistics.median(r["samples_per_s"] for r in samples[f"{name}/baseline/default"])
        figures["runs"][key] = {"rounds": rounds_of_key, "samples_per_s": rate, "over_baseline": rate / base}
        print(
            f"{key:29s}: {rate:6.1f} samples/s (median of {len(rounds_of_key)} runs), x{rate / base:.2f} the baseline's"
        )
    write_figures(figures, args.json)
    return figures


if __name__ == "__main__":
    main()
