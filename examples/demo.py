"""The main job, end to end with LeRobot's own tools: record expert demos, train, evaluate, report.

    python examples/demo.py                      # Meta-World button-press-v3, minutes on a laptop CPU
    python examples/demo.py --task=push-v3 --steps=6000 --model=paper

1. `kanweflow-record` records scripted-expert demos with 3D point clouds into a LeRobotDataset
   (only successful episodes are kept);
2. `lerobot-train --policy.type=kanweflow` trains the policy on it;
3. `lerobot-eval` rolls the checkpoint out in the point-cloud Meta-World env;
4. the success rate and the checkpoint path are printed.

Each stage is skipped when its output already exists, so an interrupted demo picks up where it
stopped (delete the output dir to start over). Nothing is downloaded.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from lerobot_kanweflow.width_presets import policy_flags

BIN = Path(sys.executable).parent


def run(cmd: list, log: Path) -> None:
    print(f"\n$ {' '.join(map(str, cmd))}\n  (log: {log})", flush=True)
    start = time.time()
    with open(log, "w") as handle:
        proc = subprocess.run(cmd, stdout=handle, stderr=subprocess.STDOUT, env=os.environ)
    if proc.returncode != 0:
        tail = log.read_text().splitlines()[-40:]
        sys.exit(
            f"Command failed ({proc.returncode}) after {time.time() - start:.0f}s; last lines of {log}:\n"
            + "\n".join(tail)
        )
    print(f"  done in {time.time() - start:.0f}s", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    # button-press-v3: the 3D policy solves it at this budget (docs/benchmarks.md); reach-v3's goal is
    # not in the state and hard to make out in the cloud, so a short run reaches it by chance.
    parser.add_argument("--task", default="button-press-v3", help="Meta-World v3 task name")
    parser.add_argument("--episodes", type=int, default=10, help="expert demos to record (paper: 10)")
    parser.add_argument("--steps", type=int, default=1000, help="training steps")
    parser.add_argument(
        "--num_points",
        type=int,
        default=512,
        help="points per cloud (paper: 1024 for Meta-World; fewer loads and trains faster)",
    )
    parser.add_argument(
        "--num_workers",
        type=int,
        default=1,
        help="data-loading processes of LeRobot's streaming reader (>= 1; a one-file dataset uses one)",
    )
    parser.add_argument("--batch_size", type=int, default=32)
    parser.add_argument("--eval_episodes", type=int, default=10)
    parser.add_argument("--model", choices=("small", "paper"), default="small")
    parser.add_argument("--output_dir", type=Path, default=Path("outputs/demo"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    os.environ.setdefault("WANDB_MODE", "disabled")
    # OpenMP's default busy-waiting makes PyTorch threads spin against any other process on the same
    # cores, which slows both many times; passive waiting costs little on an idle machine.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    out = args.output_dir.resolve()
    out.mkdir(parents=True, exist_ok=True)
    dataset_root = out / "dataset"
    train_dir = out / "train"
    eval_dir = out / "eval"
    checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"
    repo_id = f"local/{args.task}_pointcloud"
    started = time.time()

    if not (dataset_root / "meta" / "info.json").exists():
        run(
            [
                BIN / "kanweflow-record",
                "--env.type=metaworld_pointcloud",
                f"--env.task={args.task}",
                f"--env.num_points={args.num_points}",
                f"--dataset.repo_id={repo_id}",
                f"--dataset.root={dataset_root}",
                f"--dataset.num_episodes={args.episodes}",
                f"--dataset.seed={args.seed}",
            ],
            out / "record.log",
        )

    if not checkpoint.exists():
        if train_dir.exists():  # an interrupted run without a checkpoint: lerobot-train refuses to overwrite
            shutil.rmtree(train_dir)
        # small: a 6.2M-parameter network that trains enough steps on a laptop CPU; paper: the paper's 33.6M.
        model_flags = policy_flags("small") if args.model == "small" else []
        run(
            [
                BIN / "lerobot-train",
                "--policy.type=kanweflow",
                f"--dataset.repo_id={repo_id}",
                f"--dataset.root={dataset_root}",
                f"--output_dir={train_dir}",
                f"--steps={args.steps}",
                f"--batch_size={args.batch_size}",
                f"--save_freq={args.steps}",
                "--log_freq=100",
                "--env_eval_freq=0",
                # LeRobot's streaming reader formats each frame once instead of once per delta index, so the
                # loader keeps up with the step; a dataset of <= 1000 frames (10 demos) fills its shuffle
                # buffer and is served as a uniform permutation (docs/speed.md, "Data path").
                "--dataset.streaming=true",
                f"--num_workers={max(1, args.num_workers)}",
                f"--seed={args.seed}",
                "--policy.device=cpu",
                "--policy.push_to_hub=false",
                "--wandb.enable=false",
                *model_flags,
            ],
            out / "train.log",
        )

    if not (eval_dir / "eval_info.json").exists():
        run(
            [
                BIN / "lerobot-eval",
                f"--policy.path={checkpoint}",
                "--env.type=metaworld_pointcloud",
                f"--env.task={args.task}",
                f"--env.num_points={args.num_points}",
                f"--eval.n_episodes={args.eval_episodes}",
                "--eval.batch_size=1",
                "--policy.device=cpu",
                f"--seed={args.seed + 1000}",
                f"--output_dir={eval_dir}",
            ],
            out / "eval.log",
        )

    info = json.loads((eval_dir / "eval_info.json").read_text())
    overall = info.get("overall", info.get("aggregated", {}))
    success = overall.get("pc_success")
    print("\n=== KAN-We-Flow demo ===")
    print(
        f"task:          {args.task} ({args.episodes} expert demos, {args.num_points}-point clouds, "
        f"{args.steps} training steps at batch {args.batch_size}, model={args.model})"
    )
    print(f"success rate:  {success:.1f}% over {overall.get('n_episodes', args.eval_episodes)} episodes")
    print(f"checkpoint:    {checkpoint}")
    print(f"wall time:     {(time.time() - started) / 60:.1f} min (this run)")


if __name__ == "__main__":
    main()
