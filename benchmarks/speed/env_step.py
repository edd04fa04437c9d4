"""A Meta-World point-cloud env step and `lerobot-eval` with this checkout's plugin against an earlier commit's:

    python -m benchmarks.speed.env_step --baseline=7f42e96                      # env steps at 512 and 1024 points
    python -m benchmarks.speed.env_step --baseline=7f42e96 --load=2             # the same beside two busy processes
    python -m benchmarks.speed.env_step --baseline=7f42e96 --eval_episodes=20   # and lerobot-eval of 20 episodes

The baseline commit's packages (`lerobot_kanweflow`, `lerobot_policy_kanweflow`) are unpacked into a
temporary folder and put first on `PYTHONPATH` of a child process; each version's figures come from
such a child, alternating over `--rounds`, so that a change of machine load hits both alike.

Env step: `metaworld_pointcloud` on `--task` (its `corner2` camera, 128 x 128 depth, the default
crop), random actions from a fixed seed, the wall time of `env.step` (MuJoCo, render, cloud) after a
few warm-up steps, and the time of the MuJoCo step alone. Both versions see the same states, so the
digest of their clouds shows whether they built the same clouds.

`lerobot-eval`: an untrained policy at the quick width preset, saved by the baseline's code
(the timing needs a checkpoint, not a trained one: every episode runs its full length), evaluated on
the same env at `--eval_points`, one env at a time, on the CPU; the wall time of the command and
LeRobot's own `eval_s` / `eval_ep_s`.

`--load=K` runs K processes beside the measurement, each a loop of float32 matrix products that keeps
about one core busy (K = 2 on two cores: what a `lerobot-train` beside does to them). Every figure
comes with the load average at its start; `--json PATH` keeps them all with the machine and both commits.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ..figures import machine_at_start, source_revision, write_figures
from .checkout import REPOSITORY, full_commit, unpack_commit

LEROBOT_EVAL = Path(sys.executable).parent / "lerobot-eval"
# One matrix-product loop: about one busy core beside the measurement.
LOAD_LOOP = "import torch\na = torch.rand(512, 512)\nwhile True:\n    a = torch.tanh(a @ a)\n"


def time_env_steps(task: str, points: int, steps: int, warmup: int, seed: int = 0) -> dict:
    """Wall time of `steps` env steps after `warmup` ones (random actions, fixed seed), in this process's
    plugin; the MuJoCo step alone over the same count; a digest of the clouds seen; the plugin's folder."""
    import hashlib

    import numpy as np

    import lerobot_kanweflow
    from lerobot_kanweflow.envs.metaworld_pointcloud import MetaworldPointCloudEnv

    env = MetaworldPointCloudEnv(task, num_points=points)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    digest, step_s = hashlib.sha256(), []
    for index in range(warmup + steps):
        action = rng.uniform(-1, 1, 4).astype(np.float32)
        start = time.perf_counter()
        observation, _, terminated, truncated, _ = env.step(action)
        if index >= warmup:
            step_s.append(time.perf_counter() - start)
            digest.update(observation["pointcloud"].tobytes())
        if terminated or truncated:
            env.reset(seed=seed + index)
    sawyer = env.sawyer_env
    start = time.perf_counter()
    for _ in range(steps):
        sawyer.step(rng.uniform(-1, 1, 4).astype(np.float32))
    simulator_s = (time.perf_counter() - start) / steps
    env.close()
    return {
        "step_ms": 1e3 * statistics.median(step_s),
        "step_ms_mean": 1e3 * statistics.fmean(step_s),
        "mujoco_step_ms": 1e3 * simulator_s,
        "cloud_digest": digest.hexdigest()[:16],
        "plugin": str(Path(lerobot_kanweflow.__file__).parent),
    }


def save_checkpoint(directory: Path, points: int, widths: dict) -> None:
    """An untrained policy of `widths` for `metaworld_pointcloud` (state 9, cloud (points, 3), action 4) and its
    processors, as a pretrained_model directory."""
    import torch

    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_kanweflow import KANWeFlowConfig, KANWeFlowPolicy
    from lerobot_kanweflow.processor_kanweflow import make_kanweflow_pre_post_processors

    torch.manual_seed(0)
    shapes = {"observation.state": (9,), "observation.pointcloud": (points, 3), "action": (4,)}
    config = KANWeFlowConfig(**widths, device="cpu")
    config.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, shapes["observation.state"]),
        "observation.pointcloud": PolicyFeature(FeatureType.STATE, shapes["observation.pointcloud"]),
    }
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, shapes["action"])}
    stats = {
        key: {
            "min": torch.full(shape, -1.0),
            "max": torch.full(shape, 1.0),
            "mean": torch.zeros(shape),
            "std": torch.ones(shape),
        }
        for key, shape in shapes.items()
    }
    policy = KANWeFlowPolicy(config).eval()
    for artefact in (policy, *make_kanweflow_pre_post_processors(config, stats)):
        artefact.save_pretrained(directory)


def unpack_plugin(commit: str, into: Path) -> Path:
    """`commit`'s files under `into` but its benchmarks: the children run this checkout's."""
    root = unpack_commit(commit, into)
    shutil.rmtree(root / "benchmarks", ignore_errors=True)
    return root


def child_environment(code_root: Path) -> dict:
    """This process's environment with `code_root`'s plugin first on PYTHONPATH, then this checkout's benchmarks."""
    path = [str(code_root), str(REPOSITORY), os.environ.get("PYTHONPATH", "")]
    return dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in path if p))


def in_child(code_root: Path, workdir: Path, *worker_args: str) -> dict:
    """Run this module's worker (`--worker ...`) with `code_root`'s plugin; its JSON result.

    `workdir`: the child's working directory, outside this checkout (`python -m` puts it first on sys.path).
    """
    done = subprocess.run(
        [sys.executable, "-m", "benchmarks.speed.env_step", "--worker", *worker_args],
        env=child_environment(code_root),
        cwd=workdir,
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        raise RuntimeError(f"worker {worker_args} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def time_eval(code_root: Path, checkpoint: Path, output_dir: Path, args: argparse.Namespace) -> dict:
    """`lerobot-eval` of `args.eval_episodes` episodes with `code_root`'s plugin: wall time and LeRobot's own."""
    command = [
        str(LEROBOT_EVAL),
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        "--env.type=metaworld_pointcloud",
        f"--env.task={args.task}",
        f"--env.num_points={args.eval_points}",
        f"--env.episode_length={args.eval_episode_length}",
        f"--eval.n_episodes={args.eval_episodes}",
        "--eval.batch_size=1",
        f"--output_dir={output_dir}",
    ]
    start = time.perf_counter()
    done = subprocess.run(
        command, env=child_environment(code_root), cwd=output_dir.parent, capture_output=True, text=True
    )
    wall_s = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"lerobot-eval failed:\n{done.stderr[-3000:]}")
    aggregated = json.loads((output_dir / "eval_info.json").read_text())["overall"]
    return {
        "wall_s": wall_s,
        "eval_s": aggregated["eval_s"],
        "eval_ep_s": aggregated["eval_ep_s"],
        "command": command,
    }


def start_load(processes: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", LOAD_LOOP]) for _ in range(processes)]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.speed.env_step",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--baseline", help="the commit to compare this checkout against")
    parser.add_argument("--task", default="reach-v3", help="Meta-World task")
    parser.add_argument("--points", type=int, nargs="+", default=[512, 1024], help="N of the env's clouds")
    parser.add_argument("--steps", type=int, default=200, help="timed env steps per figure")
    parser.add_argument("--warmup", type=int, default=10, help="env steps before the timed ones")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--load", type=int, default=0, help="matrix-product processes running beside")
    parser.add_argument(
        "--eval_episodes", type=int, default=0, help="lerobot-eval episodes per version (0: none)"
    )
    parser.add_argument("--eval_points", type=int, default=512)
    parser.add_argument("--eval_episode_length", type=int, default=100)
    parser.add_argument("--json", type=Path, help="write every figure here")
    parser.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker is None and args.baseline is None:
        parser.error("--baseline is required")
    return args


def worker(task: list[str]) -> None:
    """A child's part: `steps TASK POINTS STEPS WARMUP` or `checkpoint DIR POINTS WIDTHS_JSON`; prints its JSON.

    The widths come from the parent: a baseline's plugin may predate `lerobot_kanweflow.width_presets`."""
    if task[0] == "steps":
        result = time_env_steps(task[1], int(task[2]), int(task[3]), int(task[4]))
    else:
        widths = {
            key: tuple(value) if isinstance(value, list) else value
            for key, value in json.loads(task[3]).items()
        }
        save_checkpoint(Path(task[1]), int(task[2]), widths)
        result = {"saved": task[1]}
    print(json.dumps(result))


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    if args.worker is not None:
        worker(args.worker)
        return {}
    # Here, not at the top: a worker runs under a baseline's plugin, which may lack the presets.
    from ..widths import QUICK_WIDTHS

    baseline = full_commit(args.baseline)
    figures = {
        "machine": machine_at_start(),
        "commit": source_revision(),
        "baseline": baseline,
        "load_processes": args.load,
        "steps": {},
        "eval": {},
    }
    commit = figures["commit"]
    print(
        f"commit {(commit['commit'] or 'unknown')[:7]}{' (uncommitted changes)' if commit['dirty'] else ''} "
        f"against {baseline[:7]}; {figures['machine']['cpu']}, {figures['machine']['cpu_count']} CPUs; "
        f"{args.load} load process(es) beside; {args.task}, {args.steps} steps per figure",
        flush=True,
    )
    load = start_load(args.load)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            baseline_root = unpack_plugin(baseline, tmp / "baseline")
            roots = {"baseline": baseline_root, "current": REPOSITORY}
            if args.eval_episodes:
                checkpoint = tmp / "checkpoint"
                widths = json.dumps(QUICK_WIDTHS["rwkv_kan"])
                in_child(baseline_root, tmp, "checkpoint", str(checkpoint), str(args.eval_points), widths)
            for round_index in range(args.rounds):
                for version, root in roots.items():
                    for points in args.points:
                        load_average = os.getloadavg()[0]
                        run = in_child(
                            root, tmp, "steps", args.task, str(points), str(args.steps), str(args.warmup)
                        )
                        run["load_average"] = load_average
                        figures["steps"].setdefault(f"{version}/{points}", []).append(run)
                        print(
                            f"  round {round_index + 1}: {version:8s} {points:4d} points: env step "
                            f"{run['step_ms']:6.1f} ms (mean {run['step_ms_mean']:6.1f}), MuJoCo step "
                            f"{run['mujoco_step_ms']:.2f} ms, clouds {run['cloud_digest']}, load {load_average:.2f}",
                            flush=True,
                        )
                    if args.eval_episodes and round_index == 0:
                        load_average = os.getloadavg()[0]
                        run = time_eval(root, checkpoint, tmp / f"eval_{version}", args)
                        run["load_average"] = load_average
                        figures["eval"][version] = run
                        print(
                            f"  {version:8s} lerobot-eval {args.eval_episodes} episodes of "
                            f"{args.eval_episode_length} steps at {args.eval_points} points: {run['wall_s']:.1f} s "
                            f"wall, eval_s {run['eval_s']:.1f}, {run['eval_ep_s']:.2f} s per episode, "
                            f"load {load_average:.2f}",
                            flush=True,
                        )
    finally:
        for process in load:
            process.kill()
            process.wait()
    for points in args.points:
        base = statistics.median(r["step_ms"] for r in figures["steps"][f"baseline/{points}"])
        current = statistics.median(r["step_ms"] for r in figures["steps"][f"current/{points}"])
        print(
            f"{points:4d} points: env step {base:.1f} ms -> {current:.1f} ms (median of {args.rounds} rounds), "
            f"x{base / current:.2f}"
        )
    if args.eval_episodes:
        base, current = figures["eval"]["baseline"]["eval_ep_s"], figures["eval"]["current"]["eval_ep_s"]
        print(f"lerobot-eval: {base:.2f} s -> {current:.2f} s per episode, x{base / current:.2f}")
    write_figures(figures, args.json)
    return figures


if __name__ == "__main__":
    main()
