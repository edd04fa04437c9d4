"""Every shell command that README.md and docs/*.md show is run, by this file or by a named test.

How the check works
- `documented_commands()` reads the fenced ```bash blocks (also sh, shell, console) of README.md and
  docs/*.md in that order, joins lines continued with a trailing backslash, drops comments, and yields
  one command per line. The command's *key* is that line with its whitespace collapsed.
- `COMMANDS` is the one table that says how each documented command is checked:
  - `Run(...)`: `test_documented_commands_run` runs it with bash, as a user would type it, in one
    scratch directory shared by all pages in document order (one test per page: README.md first, then
    docs/*.md sorted), so `data/...` or `outputs/...` written by an earlier command, on this page or an
    earlier one, is there for a later one. Before it runs, `nohup` and a trailing `&` are dropped and
    `OVERRIDES` are applied: a budget flag present in the command gets the table's value, one absent is
    appended. `Run` also says what the command must leave behind (`creates`, `expect`) and how a
    command that runs until stopped is run (`server`, `until`). This project's console scripts (from
    pyproject's [project.scripts]) are on PATH as wrappers around this interpreter, so a script added
    to pyproject works before the venv is reinstalled; LeRobot's are the installed ones.
  - `Covered(test, why)`: a named test (a pytest node id, or `.ci/run`) runs it, or the same thing
    where the command itself cannot run here (a robot, a GPU, a download);
    `test_every_covering_test_exists` checks that the test exists. A slow-marked test does not run in
    `make test`, so it covers the command only in `make check-docs`: such an entry must say so,
    `Covered(test, why, slow=True)` (the bookkeeping test fails on a named test whose `slow` mark and
    entry disagree), and `test_slow_covering_tests_pass` runs it there.
- `test_every_documented_command_is_known` fails on a documented command missing from `COMMANDS`, so a
  command cannot be added to the docs without saying how it is run. It also fails on a `COMMANDS`
  entry that no page shows any more.

The commands are run by the slow tests (`make check-docs`, or `pytest -m slow tests/docs`); the
bookkeeping tests are fast and run in `make test`. A page may use what earlier pages wrote, so a
selection of pages (`-k`) must include the pages before it.

Adding a command to a page
1. Write it in a ```bash block, one command per line (continuation lines with a trailing `\\` are fine).
   It runs after the commands above it: it may read what they write, and what it reads must come
   from them (or from an earlier page).
2. Run `pytest tests/docs -k known`: the failure prints the command's key exactly as `COMMANDS` needs it.
3. Add it to `COMMANDS`: `Run()` if it runs in seconds to a minute here once `OVERRIDES` has its program's
   budget flags (add them there: e.g. `--steps` -> 2), with `overrides={...}` for flags of this command
   only; or `Covered("tests/path.py::test_name", "why")` when another test already runs it or it cannot
   run here (a GPU, a robot, a download), with `slow=True` if that test is slow-marked.
4. Run `pytest -m slow tests/docs -k "run and (README or <page>)"` to see it pass.
A new page (docs/<name>.md) needs nothing else: every docs/*.md is read.
"""

import ast
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
FENCE = re.compile(r"^```(\w*)\s*$")
SHELL_LANGUAGES = {"bash", "sh", "shell", "console"}
PORT = "{port}"  # in an override value: the free loopback port the check picked for the docs' servers


@dataclass(frozen=True)
class Run:
    """Run the command (after OVERRIDES and `overrides`), expecting exit status 0.

    - `overrides`: flags for this command only, applied over its program's OVERRIDES.
    - `creates`: paths (relative to the scratch dir) the command must have written.
    - `expect`: a regular expression its output (stdout and stderr) must match.
    - `server`: it serves until stopped. It is started in the background, the check waits until its
      `--port` accepts connections, the commands after it on its page can use it, and it is stopped at
      the end of the page (SIGINT, as Ctrl-C).
    - `until`: it runs until stopped (Ctrl-C). It is interrupted (SIGINT) once its output, or the output of
      a server its page started, matches this regular expression (LeRobot's robot_client is silent
      per chunk unless verbose: its server's log shows the chunks it was sent); exiting before that, or
      not stopping on the interrupt, fails.
    - `instead`: the line to run in its place, for a documented command that needs the checkout (a make
      target: its recipe, with a small budget).
    """

    overrides: dict[str, str] = field(default_factory=dict)
    creates: tuple[str, ...] = ()
    expect: str | None = None
    server: bool = False
    until: str | None = None
    instead: str | None = None
    timeout_s: int = 900


@dataclass(frozen=True)
class Covered:
    """Run by another test: `test` is a pytest node id (`tests/x.py::test_y`) or `.ci/run`.

    `slow`: the test is slow-marked, so the default suite (`make test`) does not run it and the command is
    checked by `make check-docs` only (`test_slow_covering_tests_pass`).
    """

    test: str
    why: str
    slow: bool = False


# Small budgets, per program: a flag present in a command gets this value, a flag absent is appended.
OVERRIDES: dict[str, dict[str, str]] = {
    "kanweflow-record": {"--dataset.num_episodes": "1"},
    "lerobot-train": {
        "--steps": "2",
        "--batch_size": "4",
        "--num_workers": "0",
        "--save_freq": "2",
        "--policy.device": "cpu",
        "--wandb.enable": "false",
    },
    "lerobot-eval": {
        "--eval.n_episodes": "1",
        "--eval.batch_size": "1",
        "--env.episode_length": "20",
        "--policy.device": "cpu",
    },
    # 2 s at the docs' 10 fps: a few chunks, sync or RTC.
    "lerobot-rollout": {"--duration": "2"},
    # The speed commands' own small sizes (tiny widths, few calls), and torch.compile with its eager backend
    # (inductor compiles for minutes; tests/deploy/test_compile.py compiles the act path). The paper-size
    # export is run by deploy.md's `kanweflow-export`.
    "python -m benchmarks.speed": {
        "--quick": "",
        "--repeats": "2",
        "--train-steps": "1",
        "--unet-repeats": "1",
        "--e2e-steps": "2",
        "--compile-backend": "eager",
    },
    "python -m benchmarks.speed.deploy_latency": {"--ticks": "6"},
    "python -m benchmarks.speed.depth_speed": {"--repeats": "1", "--batches": "1"},
    "python -m benchmarks.speed.server_decode": {"--repeats": "20"},
    "python -m benchmarks.speed.training_step": {"--quick": ""},
    # HEAD: a commit every checkout has (a shallow clone may lack the docs' baseline).
    "python -m benchmarks.speed.train_throughput": {"--quick": "", "--baseline": "HEAD"},
    "python -m benchmarks.speed.data_path": {"--quick": ""},
    "python -m benchmarks.speed.env_step": {
        "--baseline": "HEAD",
        "--steps": "3",
        "--warmup": "1",
        "--rounds": "1",
        "--points": "64",
        "--eval_episodes": "1",
        "--eval_points": "64",
        "--eval_episode_length": "3",
    },
    "python -m benchmarks.diagnostics.object_points": {
        "--episodes": "1",
        "--episode_length": "2",
        "--points": "64",
    },
    # Beyond smoke, the benchmark's success stage runs for hours: these run its scale selection and the
    # efficiency stage (paper widths) for one arm; the success stage is the smoke test's.
    "python -m benchmarks": {"--skip_success": "", "--efficiency_arms": "kanweflow", "--device": "cpu"},
}

# `make demo` runs `$(PY) examples/demo.py` (checked by test_make_demo_runs_the_demo_script): the same script
# with one demo, two steps and one episode, writing `outputs/demo/` as the demo does (later pages export and
# train on it).
DEMO = Run(
    instead=f"python {shlex.quote(str(REPO / 'examples' / 'demo.py'))} --episodes=1 --steps=2 --eval_episodes=1",
    expect=r"success rate: +\d+\.\d% over 1 episodes",
    creates=("outputs/demo/train/checkpoints/last/pretrained_model/model.safetensors",),
)
ADROIT = Covered(
    "tests/envs/test_minari_conversion.py::test_converts_recorded_states_into_point_cloud_episodes",
    "the same record config (source=minari) on a Minari dataset the test writes; D4RL needs a download",
)

# Every documented command (its key) and how it is checked.
COMMANDS: dict[str, Run | Covered] = {
    # README.md
    'pip install ".[sim]"': Covered(
        ".ci/run",
        "`make setup` (run by `make test`) installs the project with every extra into a fresh venv; "
        "test_install_commands_name_extras_that_exist checks the extras' names",
    ),
    "make demo": DEMO,
    "make test": Covered(".ci/run", "`.ci/run` is `make test`"),
    "kanweflow-record --env.type=metaworld_pointcloud --env.task=reach-v3 --dataset.repo_id=local/reach_pc "
    "--dataset.root=data/reach_pc --dataset.num_episodes=10": Run(),
    "lerobot-train --policy.type=kanweflow --dataset.repo_id=local/reach_pc --dataset.root=data/reach_pc "
    "--batch_size=128 --steps=20000 --output_dir=outputs/train/reach_kanweflow --policy.push_to_hub=false": Run(),
    "lerobot-eval --policy.path=outputs/train/reach_kanweflow/checkpoints/last/pretrained_model "
    "--env.type=metaworld_pointcloud --env.task=reach-v3 --eval.n_episodes=20": Run(),
    # docs/benchmarks.md
    "python -m benchmarks --scale=smoke --output_dir=outputs/benchmark_smoke": Covered(
        "benchmarks/tests/test_cli.py::test_smoke_scale_end_to_end",
        "the same command, into a tmp dir",
        slow=True,
    ),
    "nohup python -m benchmarks --scale=cpu --output_dir=outputs/benchmark_cpu &": Run(),
    "nohup python -m benchmarks --scale=medium --skip_efficiency --threads=1 --output_dir=outputs/medium &": Run(),
    "python -m benchmarks --scale=paper --output_dir=outputs/benchmark_paper --device=cuda": Run(),
    "nohup python -m benchmarks --scale=objective --output_dir=outputs/benchmark_objective &": Run(),
    "nohup python -m benchmarks --scale=objective --arms=kanweflow,kanweflow_online_weights "
    "--skip_efficiency --output_dir=outputs/ema_study &": Run(),
    "python -m benchmarks.speed --json outputs/speed/cpu.json": Run(),
    "python -m benchmarks.speed --sections=act --no-compile --onnx-profile": Run(),
    "python -m benchmarks.speed.training_step": Run(expect=r"no_grad_chunks"),
    "python -m benchmarks.speed.train_throughput --baseline=f85cbf1": Run(
        expect=r"quick/current/1 +: .* the baseline's"
    ),
    "python -m benchmarks.speed.data_path": Run(expect=r"streaming_samples_per_s +: Array2D .* flat"),
    "python -m benchmarks.speed.env_step --baseline=7f42e96 --steps=150 --eval_episodes=20": Run(
        expect=r"lerobot-eval: .* s per episode"
    ),
    "python -m benchmarks.speed.depth_speed --device=cpu": Run(),
    "python -m benchmarks.speed.server_decode": Run(expect=r"restricted_pickle\.loads +median"),
    "python -m benchmarks.speed.deploy_latency --ticks=60": Run(),
    "make benchmark-gpu": Covered(
        "benchmarks/tests/test_speed.py::test_quick_run_reports_every_figure_and_the_backends_agree",
        "needs a GPU; its two commands run at --quick sizes on the CPU there and in "
        "benchmarks/tests/test_training_step.py",
    ),
    "python -m benchmarks.speed --quick --compile-backend=eager --json outputs/speed/quick.json": Run(),
    "python -m benchmarks.diagnostics.object_points --tasks=sweep-into-v3,push-wall-v3 --points=1024,2048": Run(
        expect=r"\| sweep-into-v3 \| 64 \|"
    ),
    "nohup python -m benchmarks --scale=curves --tasks=push-wall-v3 --arms=kanweflow --skip_efficiency "
    "--threads=1 --output_dir=outputs/curves/push-wall-v3 &": Run(),
    "python -m benchmarks --scale=curves --tasks=push-wall-v3 --arms=kanweflow,flowpolicy --skip_efficiency "
    "--threads=1 --evaluate_saved --output_dir=outputs/curves/push-wall-v3": Run(),
    "python -m benchmarks.paper.curves collect --output_dir=outputs/curves/push-wall-v3 --trained_at=6fc3bb7": Covered(
        "benchmarks/tests/test_curves.py::test_cli_collect_round_trip_and_clear_errors",
        "it writes the repository's record; the test merges a report into a scratch one",
    ),
    "python -m benchmarks.paper.curves table": Run(
        expect=r"\| push-wall-v3 \| kanweflow \| 0 \| 20000 \| 20/20"
    ),
    "python -m benchmarks.paper.curves plot": Run(
        overrides={"--out": "outputs/curves.png"}, creates=("outputs/curves.png",)
    ),
    # docs/deploy.md
    'pip install ".[sim,async]"': Covered(
        ".ci/run",
        "`make setup` installs every extra; the extras' names are checked by "
        "test_install_commands_name_extras_that_exist",
    ),
    "lerobot-calibrate --robot.type=kanweflow_sim_metaworld --robot.task=reach-v3 "
    "--robot.depth_calibration_path=outputs/deploy/sim_calibration.json": Run(
        creates=("outputs/deploy/sim_calibration.json",)
    ),
    "kanweflow-record --env.type=metaworld_pointcloud --env.task=reach-v3 --env.include_pixels=true "
    "--dataset.repo_id=local/reach_demo --dataset.root=outputs/deploy/reach_demo --dataset.num_episodes=10": Run(),
    "lerobot-train --policy.type=kanweflow --dataset.repo_id=local/reach_demo "
    '--dataset.root=outputs/deploy/reach_demo --policy.input_features=\'{"observation.state": {"type": '
    '"STATE", "shape": [9]}, "observation.image": {"type": "VISUAL", "shape": [3, 128, 128]}}\' '
    "--output_dir=outputs/deploy/train_image --steps=2000 --policy.push_to_hub=false": Run(),
    "lerobot-rollout --strategy.type=base "
    "--policy.path=outputs/deploy/train_image/checkpoints/last/pretrained_model "
    '--robot.type=kanweflow_sim_metaworld --robot.task=reach-v3 --rename_map=\'{"observation.images.corner2": '
    '"observation.image"}\' --fps=10 --duration=30': Run(),
    "lerobot-rollout --strategy.type=base "
    "--policy.path=outputs/deploy/train_image/checkpoints/last/pretrained_model "
    '--robot.type=kanweflow_sim_metaworld --robot.task=reach-v3 --rename_map=\'{"observation.images.corner2": '
    '"observation.image"}\' --fps=10 --duration=30 --inference.type=rtc --inference.queue_threshold=1': Run(),
    "kanweflow-policy-server --host=127.0.0.1 --port=8080 --fps=30 --inference_latency=0.033 "
    "--obs_queue_timeout=1": Run(overrides={"--port": PORT}, server=True),
    "lerobot-train --policy.type=kanweflow --dataset.repo_id=local/reach_demo "
    '--dataset.root=outputs/deploy/reach_demo --policy.input_features=\'{"observation.state": {"type": '
    '"STATE", "shape": [9]}, "observation.pointcloud": {"type": "STATE", "shape": [1024, 3]}}\' '
    "--output_dir=outputs/deploy/train_cloud --steps=2000 --policy.push_to_hub=false": Run(),
    "python -m lerobot.async_inference.robot_client --robot.type=kanweflow_sim_metaworld "
    "--robot.task=reach-v3 --robot.pointcloud=true --robot.use_rgb=false --robot.use_depth=false "
    "--task=reach --server_address=127.0.0.1:8080 --policy_type=kanweflow "
    "--pretrained_name_or_path=outputs/deploy/train_cloud/checkpoints/last/pretrained_model "
    "--policy_device=cpu --actions_per_chunk=3 --chunk_size_threshold=0.5 --fps=30": Run(
        overrides={"--server_address": f"127.0.0.1:{PORT}"}, until=r"Action chunk #\d+ generated"
    ),
    "kanweflow-set-calibration --policy.path=outputs/deploy/train_cloud/checkpoints/last/pretrained_model "
    "--calibration=outputs/deploy/sim_calibration.json --output=outputs/deploy/cloud_from_depth": Run(
        creates=("outputs/deploy/cloud_from_depth/config.json",)
    ),
    "lerobot-rollout --strategy.type=base --policy.path=outputs/deploy/cloud_from_depth "
    "--robot.type=kanweflow_sim_metaworld --robot.task=reach-v3 --fps=10 --duration=30": Run(),
    "kanweflow-record --env.type=metaworld_pointcloud --env.task=reach-v3 --env.include_depth=true "
    "--env.include_pixels=true --dataset.repo_id=local/reach_rgbd --dataset.root=outputs/deploy/reach_rgbd "
    "--dataset.num_episodes=10": Run(),
    "lerobot-train --policy.type=kanweflow --dataset.repo_id=local/reach_rgbd "
    "--dataset.root=outputs/deploy/reach_rgbd "
    "--policy.depth.calibration_path=outputs/deploy/reach_rgbd/meta/depth_calibration.json "
    '--policy.input_features=\'{"observation.state": {"type": "STATE", "shape": [9]}, '
    '"observation.images.corner2_depth": {"type": "VISUAL", "shape": [1, 128, 128]}}\' '
    "--output_dir=outputs/deploy/train_depth --steps=2000 --policy.push_to_hub=false": Run(),
    "lerobot-rollout --strategy.type=base "
    "--policy.path=outputs/deploy/train_depth/checkpoints/last/pretrained_model "
    "--robot.type=kanweflow_sim_metaworld --robot.task=reach-v3 --fps=10 --duration=30 --inference.type=rtc "
    "--inference.queue_threshold=1": Run(),
    'pip install ".[export]"': Covered(
        ".ci/run",
        "`make setup` installs every extra; the extras' names are checked by "
        "test_install_commands_name_extras_that_exist",
    ),
    "kanweflow-export --policy.path=outputs/deploy/train_depth/checkpoints/last/pretrained_model": Run(
        creates=("outputs/deploy/train_depth/checkpoints/last/pretrained_model/model.onnx",)
    ),
    "lerobot-rollout --strategy.type=base --policy.path=outputs/deploy/train_depth/checkpoints/last/pretrained_model "
    "--policy.inference.backend=onnxruntime --robot.type=kanweflow_sim_metaworld --robot.task=reach-v3 --fps=10 "
    "--duration=30 --inference.type=rtc --inference.queue_threshold=1": Run(),
    "kanweflow-export --policy.path=outputs/demo/train/checkpoints/last/pretrained_model --quantize=int8": Run(
        creates=("outputs/demo/train/checkpoints/last/pretrained_model/model.int8.onnx",)
    ),
    "lerobot-eval --policy.path=outputs/demo/train/checkpoints/last/pretrained_model "
    "--policy.inference.backend=onnxruntime "
    "--policy.inference.onnx_path=outputs/demo/train/checkpoints/last/pretrained_model/model.int8.onnx "
    "--policy.device=cpu --env.type=metaworld_pointcloud --env.task=button-press-v3 --env.num_points=512 "
    "--eval.n_episodes=2 --eval.batch_size=1 --output_dir=outputs/demo/eval_onnx_int8": Run(),
    "lerobot-rollout --strategy.type=base "
    "--policy.path=outputs/train/so101_depth/checkpoints/last/pretrained_model --robot.type=so101_follower "
    '--robot.port=/dev/ttyACM0 --robot.id=my_follower --robot.cameras="{ front: {type: intelrealsense, '
    "serial_number_or_name: '0123456789', width: 640, height: 480, fps: 30, use_depth: true}}\" --task=\"pick "
    'up the cube" --fps=30 --duration=60 --inference.type=rtc --inference.queue_threshold=1': Covered(
        "tests/deploy/test_rollout_depth.py::test_depth_checkpoint_rtc",
        "needs an SO-101 and a RealSense; the test runs a depth checkpoint under lerobot-rollout with RTC on "
        "the sim robot",
    ),
    "python -m lerobot.async_inference.robot_client --robot.type=koch_follower --robot.port=/dev/ttyACM0 "
    '--robot.id=my_koch --robot.cameras="{ front: {type: intelrealsense, serial_number_or_name: '
    '\'0123456789\', width: 640, height: 480, fps: 30, use_depth: true}}" --task="pick up the cube" '
    "--server_address=127.0.0.1:8080 --policy_type=kanweflow "
    "--pretrained_name_or_path=outputs/train/koch_depth/checkpoints/last/pretrained_model "
    "--policy_device=cuda --actions_per_chunk=3 --chunk_size_threshold=0.5 --fps=30": Covered(
        "tests/deploy/test_policy_server.py::test_lerobot_robot_client_drives_the_sim_robot",
        "needs a Koch arm, a RealSense and a GPU; the test drives the sim robot with LeRobot's RobotClient "
        "through our server",
    ),
    # docs/design.md
    "lerobot-train "
    "--config_path=outputs/train/reach_kanweflow/checkpoints/last/pretrained_model/train_config.json "
    "--resume=true": Run(
        overrides={"--steps": "3"},
        creates=("outputs/train/reach_kanweflow/checkpoints/000003/pretrained_model/model.safetensors",),
    ),
    "accelerate launch --multi_gpu --num_processes 2 $(which lerobot-train) --policy.type=kanweflow "
    "--dataset.repo_id=local/reach_pc --dataset.root=data/reach_pc --batch_size=64 "
    "--output_dir=outputs/train/reach_kanweflow_ddp --policy.push_to_hub=false": Run(
        overrides={"--steps": "2", "--batch_size": "2", "--num_workers": "0", "--policy.device": "cpu"},
        creates=("outputs/train/reach_kanweflow_ddp/checkpoints/000002/pretrained_model/model.safetensors",),
    ),
    # docs/results.md
    "nohup python -m benchmarks --scale=curves --tasks=push-wall-v3 --arms=flowpolicy --skip_efficiency "
    "--threads=1 --output_dir=outputs/curves/push-wall-v3 &": Run(),
    "nohup python -m benchmarks --scale=medium --skip_efficiency --threads=1 --arms=kanweflow --seeds=0 "
    "--train_until=2000 --output_dir=outputs/medium &": Run(),
    "python -m benchmarks.paper.curves --record=docs/data/medium.json collect --output_dir=outputs/medium "
    "--trained_at=929a146": Covered(
        "benchmarks/tests/test_curves.py::test_cli_collect_round_trip_and_clear_errors",
        "it writes the repository's record; the test merges a report into a scratch one",
    ),
    "python -m benchmarks.paper.curves --record=docs/data/medium.json tier --step=2000": Run(
        overrides={"--record": str(REPO / "docs" / "data" / "medium.json")},
        expect=r"\*\*pooled, \d+ of 11 tasks\*\*",
    ),
    "python -m benchmarks.diagnostics.object_points --tasks=sweep-into-v3 --points=1024 "
    "--checkpoint=outputs/medium/train/sweep-into-v3/kanweflow/seed0/checkpoints/002000/pretrained_model": Covered(
        "benchmarks/tests/test_object_points.py::test_the_cli_counts_under_the_crop_it_is_given_with_a_checkpoint",
        "it needs a trained medium-tier checkpoint; the test runs the same command on a saved tiny policy",
    ),
    "python -m benchmarks.speed.train_throughput --baseline=f85cbf1 --widths=demo": Run(
        expect=r"quick/current_array2d/default *: .* the baseline's"
    ),
    # docs/training.md
    "lerobot-train --policy.type=kanweflow --dataset.repo_id=local/button-press-v3_pointcloud "
    "--dataset.root=outputs/demo/dataset --dataset.streaming=true --num_workers=1 --batch_size=32 --steps=20 "
    "--log_freq=10 --save_checkpoint=false --env_eval_freq=0 --policy.push_to_hub=false --wandb.enable=false "
    "--output_dir=outputs/streaming_check": Run(
        overrides={"--num_workers": "1", "--log_freq": "1"}, expect=r"step:2 "
    ),
    "kanweflow-record --env.type=metaworld_pointcloud --env.task=reach-v3,button-press-v3 "
    "--dataset.repo_id=local/two_tasks --dataset.root=data/two_tasks --dataset.num_episodes=10": Run(),
    "lerobot-train --policy.type=kanweflow --policy.task_conditioning=true --dataset.repo_id=local/two_tasks "
    "--dataset.root=data/two_tasks --batch_size=128 --steps=20000 --output_dir=outputs/train/two_tasks "
    "--policy.push_to_hub=false": Run(),
    "lerobot-eval --policy.path=outputs/train/two_tasks/checkpoints/last/pretrained_model "
    "--env.type=metaworld_pointcloud --env.task=reach-v3,button-press-v3 --eval.n_episodes=20": Run(
        expect=r"Press a button|button-press-v3"
    ),
    "kanweflow-record --env.type=metaworld_pointcloud --env.task=reach-v3 --dataset.repo_id=local/reach_pc "
    "--dataset.root=outputs/datasets/reach_pc --dataset.num_episodes=10": Run(),
    "kanweflow-view-cloud --repo_id=local/reach_pc --root=outputs/datasets/reach_pc --episode=0 --frame=0 "
    "--output=outputs/reach_cloud.png": Run(creates=("outputs/reach_cloud.png",)),
    "kanweflow-flatten-clouds --root=outputs/datasets/reach_pc_old "
    "--output_root=outputs/datasets/reach_pc_flat": Covered(
        "tests/plugin/test_cloud_layout.py::test_the_converted_dataset_yields_the_same_clouds_frame_for_frame",
        "needs a dataset with (N, D) clouds, which the recorder no longer writes; the test converts one written so",
    ),
    "kanweflow-record --env.type=metaworld_pointcloud --env.task=reach-v3 --dataset.repo_id=local/reach_pc "
    "--dataset.root=outputs/datasets/reach_pc --dataset.num_episodes=12 --resume=true": Run(
        overrides={"--dataset.num_episodes": "2"}
    ),
    "minari download D4RL/door/expert-v2": Covered(
        "tests/envs/test_minari_conversion.py::test_converts_recorded_states_into_point_cloud_episodes",
        "the download needs the network; the test writes a Minari dataset of its own and converts it",
    ),
    "kanweflow-record --env.type=adroit_pointcloud --env.task=door --source=minari "
    "--minari.dataset_path=~/.minari/datasets/D4RL/door/expert-v2 --dataset.repo_id=local/door_pc "
    "--dataset.root=outputs/datasets/door_pc --dataset.num_episodes=10": ADROIT,
    "kanweflow-record --env.type=metaworld_pointcloud --env.task=reach-v3 --env.include_depth=true "
    "--env.include_pointcloud=false --dataset.repo_id=local/reach_rgbd --dataset.root=data/reach_rgbd "
    "--dataset.num_episodes=10": Run(),
    "cp data/reach_rgbd/meta/depth_calibration.json calibration.json": Run(),
    "lerobot-train --policy.type=kanweflow --dataset.repo_id=local/reach_rgbd --dataset.root=data/reach_rgbd "
    "--policy.depth.calibration_path=calibration.json --batch_size=64 --steps=20000 "
    "--output_dir=outputs/train/kanweflow_depth --policy.push_to_hub=false": Run(),
    "kanweflow-preview-depth --repo_id=local/reach_rgbd --root=data/reach_rgbd "
    "--depth.calibration_path=calibration.json --episode=0 --frame=0 --output=cloud.png": Run(
        creates=("cloud.png",)
    ),
    "lerobot-eval --policy.path=outputs/train/kanweflow_depth/checkpoints/last/pretrained_model "
    "--env.type=metaworld_pointcloud --env.task=reach-v3 --env.include_depth=true "
    "--env.include_pointcloud=false --eval.n_episodes=20": Run(),
    'lerobot-rollout --robot.type=so101_follower --robot.port=/dev/ttyACM0 --robot.cameras=\'{"front": '
    '{"type": "intelrealsense", "serial_number_or_name": "0123456789", "width": 640, "height": 480, "fps": '
    '30, "use_depth": true}}\' --policy.path=outputs/train/kanweflow_depth/checkpoints/last/pretrained_model': Covered(
        "tests/deploy/test_rollout_depth.py::test_depth_checkpoint_sync",
        "needs an SO-101 and a RealSense; the test runs a depth checkpoint under lerobot-rollout on the sim "
        "robot",
    ),
    "kanweflow-set-calibration --policy.path=outputs/train/kanweflow_depth/checkpoints/last/pretrained_model "
    "--calibration=calibration.json --output=outputs/train/kanweflow_depth_recalibrated": Run(
        creates=("outputs/train/kanweflow_depth_recalibrated/config.json",)
    ),
    "kanweflow-depth-to-clouds --repo_id=local/reach_rgbd --root=data/reach_rgbd "
    "--depth.calibration_path=calibration.json --output_repo_id=local/reach_clouds --output_root=data/reach_clouds "
    "--depth.num_points=1024 --depth.sampling=fps": Run(),
    "lerobot-train --policy.type=kanweflow --dataset.repo_id=local/reach_clouds "
    "--dataset.root=data/reach_clouds --batch_size=64 --steps=20000 "
    "--output_dir=outputs/train/kanweflow_clouds --policy.push_to_hub=false": Run(),
}


def doc_pages() -> list[Path]:
    return [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


def shell_blocks(text: str) -> list[list[str]]:
    """The lines of every fenced shell block of a Markdown text."""
    blocks, current, language = [], None, None
    for line in text.splitlines():
        match = FENCE.match(line.strip())
        if match and current is None:
            language, current = match.group(1), []
        elif line.strip() == "```" and current is not None:
            if language in SHELL_LANGUAGES:
                blocks.append(current)
            current = None
        elif current is not None:
            current.append(line)
    return blocks


def strip_comment(line: str) -> str:
    """`cmd --a=1   # note` -> `cmd --a=1`: a `#` that starts a word, outside quotes, starts a comment (bash)."""
    quote = None
    for index, char in enumerate(line):
        if quote:
            quote = None if char == quote else quote
        elif char in "'\"":
            quote = char
        elif char == "#" and (index == 0 or line[index - 1].isspace()):
            return line[:index].strip()
    return line.strip()


def documented_commands() -> list[tuple[str, str]]:
    """(page relative to the repository, command key) in document order."""
    commands = []
    for page in doc_pages():
        for block in shell_blocks(page.read_text()):
            joined, pending = [], ""
            for line in block:
                if line.rstrip().endswith("\\"):
                    pending += line.rstrip()[:-1] + " "
                    continue
                joined.append(pending + line)
                pending = ""
            for line in joined:
                command = " ".join(strip_comment(line).split())
                if command:
                    commands.append((page.relative_to(REPO).as_posix(), command))
    return commands


def program(command: str) -> str:
    """The OVERRIDES key of a command: its first word, or `python -m <module>`."""
    words = command.removeprefix("nohup ").split()
    return " ".join(words[:3]) if words[:2] == ["python", "-m"] else words[0]


def with_overrides(command: str, overrides: dict[str, str]) -> str:
    command = command.removeprefix("nohup ").removesuffix("&").strip()
    for flag, value in overrides.items():
        setting = flag if value == "" else f"{flag}={value}"
        pattern = re.compile(rf"(?<=\s){re.escape(flag)}(=\S*)?(?=\s|$)")
        command = pattern.sub(setting, command) if pattern.search(command) else f"{command} {setting}"
    return command


def console_script_wrappers(directory: Path) -> Path:
    """A bin dir with `python` and this project's console scripts running this interpreter on the worktree."""
    directory.mkdir(parents=True, exist_ok=True)
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    wrappers = {"python": f'exec {shlex.quote(sys.executable)} "$@"'}
    for name, target in scripts.items():
        module, function = target.split(":")
        code = f"import sys; from {module} import {function}; sys.argv[0] = {name!r}; sys.exit({function}())"
        wrappers[name] = f'exec {shlex.quote(sys.executable)} -c {shlex.quote(code)} "$@"'
    for name, body in wrappers.items():
        path = directory / name
        path.write_text(f"#!/usr/bin/env bash\n{body}\n")
        path.chmod(0o755)
    return directory


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def accepts_connections(port: int) -> bool:
    with socket.socket() as sock:
        sock.settimeout(1)
        return sock.connect_ex(("127.0.0.1", port)) == 0


# --- Fast bookkeeping (default suite).
def test_every_documented_command_is_known():
    documented = documented_commands()
    unknown = [f"{page}: {command!r}" for page, command in documented if command not in COMMANDS]
    assert not unknown, "Documented commands missing from COMMANDS (see the module docstring):\n" + "\n".join(
        unknown
    )
    gone = sorted(set(COMMANDS) - {command for _, command in documented})
    assert not gone, f"COMMANDS entries no page shows any more (remove them): {gone}"


RESULTS_PAGE_MAX_BYTES = 12 * 1024


def test_the_results_page_stays_small():
    """docs/results.md holds the current figures only (the history is in git): at most 12 KB."""
    size = len((REPO / "docs" / "results.md").read_bytes())
    assert size <= RESULTS_PAGE_MAX_BYTES, (
        f"docs/results.md is {size} bytes, over {RESULTS_PAGE_MAX_BYTES}: keep the current figures only "
        "(raw data goes to docs/data/results.json)"
    )


def is_slow_marked(decorators: list[ast.expr]) -> bool:
    """Whether decorators (or a module's `pytestmark` value) include `pytest.mark.slow`."""
    return any(
        isinstance(node, ast.Attribute)
        and node.attr == "slow"
        and isinstance(node.value, ast.Attribute)
        and node.value.attr == "mark"
        for decorator in decorators
        for node in ast.walk(decorator)
    )


def covering_test(node_id: str) -> ast.FunctionDef | None:
    """The module-level test function a node id (`tests/x.py::test_y`, parameters allowed) names."""
    path, _, name = node_id.partition("::")
    module = ast.parse((REPO / path).read_text())
    name = name.split("[")[0]
    return next((n for n in module.body if isinstance(n, ast.FunctionDef) and n.name == name), None)


def node_is_slow(node_id: str) -> bool:
    path = node_id.partition("::")[0]
    module = ast.parse((REPO / path).read_text())
    marks = [
        n.value
        for n in module.body
        if isinstance(n, ast.Assign)
        and any(isinstance(t, ast.Name) and t.id == "pytestmark" for t in n.targets)
    ]
    return is_slow_marked(marks) or is_slow_marked(covering_test(node_id).decorator_list)


def slow_covering_tests() -> list[str]:
    return sorted({c.test for c in COMMANDS.values() if isinstance(c, Covered) and c.slow})


def test_every_covering_test_exists():
    """Every named test exists, and a slow-marked one is declared `slow=True` (the default suite skips it)."""
    for command, check in COMMANDS.items():
        if not isinstance(check, Covered):
            continue
        if check.test == ".ci/run":
            assert (REPO / ".ci" / "run").is_file()
            assert not check.slow, f"{command!r}: `.ci/run` is the default suite, not a slow test"
            continue
        assert covering_test(check.test) is not None, f"{command!r}: {check.test} not found"
        slow = node_is_slow(check.test)
        assert slow == check.slow, (
            f"{command!r}: {check.test} is {'' if slow else 'not '}slow-marked but its entry says slow={check.slow}. "
            "A slow test covers the command only in `make check-docs`: say `slow=True`, or name a test of the "
            "default suite."
        )


def test_slow_marks_are_read_from_decorators_and_pytestmark(tmp_path, monkeypatch):
    module = tmp_path / "tests" / "test_marks.py"
    module.parent.mkdir()
    module.write_text(
        "import pytest\n\n@pytest.mark.slow\n@pytest.mark.timeout(9)\ndef test_a():\n    pass\n\n"
        "@pytest.mark.parametrize('x', [1])\ndef test_b(x):\n    pass\n"
    )
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    assert node_is_slow("tests/test_marks.py::test_a") and not node_is_slow("tests/test_marks.py::test_b[1]")
    module.write_text("import pytest\n\npytestmark = [pytest.mark.slow]\n\ndef test_b():\n    pass\n")
    assert node_is_slow("tests/test_marks.py::test_b")
    assert covering_test("tests/test_marks.py::test_c") is None


def test_overrides_name_programs_that_the_docs_run():
    programs = {program(command) for command, check in COMMANDS.items() if isinstance(check, Run)}
    assert set(OVERRIDES) <= programs, (
        f"OVERRIDES for programs no Run command uses: {set(OVERRIDES) - programs}"
    )


def test_servers_are_followed_by_a_command_that_uses_them():
    """A `server` Run must be on a page whose later commands reach it, through the port the check picks."""
    documented = documented_commands()
    for index, (page, command) in enumerate(documented):
        check = COMMANDS.get(command)
        if isinstance(check, Run) and check.server:
            assert check.overrides.get("--port") == PORT, (
                f"{command!r}: a server needs overrides={{'--port': PORT}}"
            )
            later = [COMMANDS.get(c) for p, c in documented[index + 1 :] if p == page]
            assert any(isinstance(c, Run) and PORT in "".join(c.overrides.values()) for c in later), command


def test_install_commands_name_extras_that_exist():
    extras = set(tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"])
    for _, command in documented_commands():
        if not command.startswith("pip install"):
            continue
        for group in re.findall(r"(?:\.|lerobot_policy_kanweflow)\[([\w,-]+)\]", command):
            assert set(group.split(",")) <= extras, (
                f"{command!r}: unknown extra; pyproject has {sorted(extras)}"
            )


def test_make_demo_runs_the_demo_script():
    """`make demo` is `$(PY) examples/demo.py`, the script its Run runs with a small budget."""
    recipe = re.search(r"^demo:.*\n\t(.+)$", (REPO / "Makefile").read_text(), re.M).group(1)
    assert recipe.split() == ["$(PY)", "examples/demo.py"], recipe
    assert shlex.split(COMMANDS["make demo"].instead)[1] == str(REPO / "examples" / "demo.py")


def test_comments_and_continuations_are_parsed_like_bash():
    page = "text\n```bash\nmake demo   # a note\nlerobot-train --a=1 \\\n    --b='x # y'\n```\n```python\nx = 1\n```\n"
    blocks = shell_blocks(page)
    assert blocks == [["make demo   # a note", "lerobot-train --a=1 \\", "    --b='x # y'"]]
    assert strip_comment("make demo   # a note") == "make demo"
    assert strip_comment("echo '#not' a") == "echo '#not' a"
    assert with_overrides("nohup tool --steps=10 --x &", {"--steps": "2", "--new": "1", "--flag": ""}) == (
        "tool --steps=2 --x --new=1 --flag"
    )


LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def github_anchor(heading: str) -> str:
    """The id GitHub gives a Markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def prose_lines(text: str) -> list[str]:
    """The lines of a Markdown text outside fenced code blocks."""
    lines, fenced = [], False
    for line in text.splitlines():
        if line.strip().startswith("```"):
            fenced = not fenced
        elif not fenced:
            lines.append(line)
    return lines


def anchors(page: Path) -> set[str]:
    ids: set[str] = set()
    for line in prose_lines(page.read_text()):
        match = re.match(r"^#{1,6}\s+(.+?)\s*$", line)
        if match:
            base = github_anchor(match.group(1))
            # GitHub numbers repeated headings: `name`, `name-1`, `name-2`, ...
            ids.add(next(name for name in (base, *(f"{base}-{n}" for n in range(1, 100))) if name not in ids))
    return ids


def test_links_between_pages_resolve():
    """Every relative link of README.md and docs/*.md names a file of the repository, and its #anchor a heading."""
    broken = []
    for page in doc_pages():
        for line in prose_lines(page.read_text()):
            for target in LINK.findall(line):
                if re.match(r"^[a-z]+:", target):
                    continue  # https:, mailto:
                path, _, fragment = target.partition("#")
                linked = (page.parent / path).resolve() if path else page
                if not linked.exists():
                    broken.append(f"{page.name}: {target} (no such file)")
                elif fragment and linked.suffix == ".md" and fragment not in anchors(linked):
                    broken.append(f"{page.name}: {target} (no heading #{fragment} in {linked.name})")
    assert not broken, "\n".join(broken)


def test_anchors_are_githubs():
    assert github_anchor("1. `lerobot-rollout`, sync inference") == "1-lerobot-rollout-sync-inference"
    assert github_anchor("The calibration file (`kanweflow-depth-calibration/1`)") == (
        "the-calibration-file-kanweflow-depth-calibration1"
    )
    assert github_anchor("How close the step's clouds are to the simulator's") == (
        "how-close-the-steps-clouds-are-to-the-simulators"
    )


# --- Running them (slow).
class Scratch:
    """The scratch dir shared by every page, its environment, and the servers a page started."""

    def __init__(self, root: Path):
        self.workdir = root / "work"
        self.logs = root / "logs"
        self.workdir.mkdir()
        self.logs.mkdir()
        bin_dir = console_script_wrappers(root / "bin")
        self.env = {
            **os.environ,
            "PATH": f"{bin_dir}{os.pathsep}{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
            "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
            "HF_HUB_OFFLINE": "1",
            # LeRobot's cache and robot calibration dirs: nothing is written to the user's home.
            "HF_LEROBOT_HOME": str(root / "lerobot_home"),
            "MUJOCO_GL": "egl",
            "PYOPENGL_PLATFORM": "egl",
            "WANDB_MODE": "disabled",
            "OMP_WAIT_POLICY": "PASSIVE",
        }
        self.port = free_port()
        self.servers: list[tuple[str, subprocess.Popen, Path]] = []
        self.count = 0
        self.timings: list[tuple[str, float]] = []

    def start(self, line: str) -> tuple[subprocess.Popen, Path]:
        self.count += 1
        log = self.logs / f"{self.count:03d}.log"
        with open(log, "w") as handle:
            proc = subprocess.Popen(
                ["bash", "-c", line],
                cwd=self.workdir,
                env=self.env,
                stdout=handle,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        return proc, log

    def run(self, page: str, command: str, check: Run) -> None:
        line = check.instead or command
        overrides = {
            flag: value.replace(PORT, str(self.port))
            for flag, value in {**OVERRIDES.get(program(line), {}), **check.overrides}.items()
        }
        line = with_overrides(line, overrides)
        started = time.monotonic()
        proc, log = self.start(line)

        def failure(why: str) -> str:
            return f"{page}: {line}\n{why}\n--- output (tail)\n{log.read_text()[-8000:]}"

        if check.server:
            deadline = started + check.timeout_s
            while not accepts_connections(self.port):
                assert proc.poll() is None, failure(f"the server exited with status {proc.returncode}")
                assert time.monotonic() < deadline, failure("the server did not accept connections in time")
                time.sleep(0.5)
            self.servers.append((line, proc, log))
        elif check.until:
            deadline = started + check.timeout_s
            while not any(
                re.search(check.until, out.read_text()) for out in [log, *(s[2] for s in self.servers)]
            ):
                assert proc.poll() is None, failure(
                    f"exited ({proc.returncode}) before matching {check.until!r}"
                )
                assert time.monotonic() < deadline, failure(
                    f"its output did not match {check.until!r} in time"
                )
                time.sleep(0.5)
            assert self.interrupt(proc), failure("it did not stop within 60 s of an interrupt (Ctrl-C)")
        else:
            try:
                proc.wait(timeout=check.timeout_s)
            except subprocess.TimeoutExpired:
                self.kill(proc)
                raise AssertionError(failure(f"timed out after {check.timeout_s} s")) from None
            assert proc.returncode == 0, failure(f"exit status {proc.returncode}")
        self.timings.append((line, time.monotonic() - started))
        if check.expect:
            assert re.search(check.expect, log.read_text()), failure(
                f"the output does not match {check.expect!r}"
            )
        missing = [path for path in check.creates if not (self.workdir / path).exists()]
        assert not missing, failure(f"it did not write {missing}")

    @staticmethod
    def interrupt(proc: subprocess.Popen) -> bool:
        """SIGINT (Ctrl-C) to the command's process group; True if it stopped within 60 s (else it is killed)."""
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=60)
            return True
        except subprocess.TimeoutExpired:
            Scratch.kill(proc)
            return False

    @staticmethod
    def kill(proc: subprocess.Popen) -> None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()

    def stop_servers(self) -> None:
        while self.servers:
            _, proc, _ = self.servers.pop()
            if proc.poll() is None:
                self.interrupt(proc)


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    pytest.importorskip("metaworld")
    scratch = Scratch(tmp_path_factory.mktemp("docs"))
    yield scratch
    scratch.stop_servers()


@pytest.mark.slow
@pytest.mark.timeout(3600)
@pytest.mark.parametrize("page", [page.relative_to(REPO).as_posix() for page in doc_pages()])
def test_documented_commands_run(scratch, page):
    """The page's Run commands, in order, in the scratch dir the earlier pages wrote to."""
    commands = [command for where, command in documented_commands() if where == page]
    try:
        for command in commands:
            check = COMMANDS[command]
            if isinstance(check, Run):
                scratch.run(page, command, check)
    finally:
        scratch.stop_servers()
        for line, seconds in scratch.timings:
            print(f"{seconds:7.1f} s  {line[:160]}")
        scratch.timings.clear()


@pytest.mark.slow
@pytest.mark.timeout(3600)
@pytest.mark.parametrize("node_id", slow_covering_tests())
def test_slow_covering_tests_pass(node_id):
    """The slow-marked tests that cover documented commands (`Covered(..., slow=True)`), which `make test` skips."""
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-m", "slow", "-p", "no:cacheprovider", node_id],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=3500,
    )
    assert proc.returncode == 0, f"{node_id} failed:\n{proc.stdout[-8000:]}\n{proc.stderr[-2000:]}"
