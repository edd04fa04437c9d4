"""Resumability of the success protocol, with the subprocess layer replaced by a fake.

The fake writes what the real tools would (dataset meta, checkpoints, eval_info.json), so the pipeline
runs unchanged; the tests count which commands are executed on a first run and on reruns.
"""

import json
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from benchmarks.arms import resolve_arms
from benchmarks.paper import ledger as ledger_module
from benchmarks.paper.ledger import Ledger, RunError, execute
from benchmarks.paper.pipeline import (
    SuccessBenchmark,
    checkpoint_steps,
    parse_task,
)
from benchmarks.paper.scales import get_scale

SUCCESS_BY_STEP = {10: 20.0, 20: 60.0, 25: 40.0}


def _flag(command, name):
    prefix = f"--{name}="
    return next(arg[len(prefix) :] for arg in command if arg.startswith(prefix))


class FakeTools:
    """Stands in for kanweflow-record / lerobot-train / lerobot-eval."""

    def __init__(self, fail_on: str | None = None):
        self.calls: list[tuple[str, ...]] = []
        self.fail_on = fail_on

    def __call__(self, command, log: Path) -> int:
        self.calls.append(command)
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text("fake log line\n")
        tool = Path(command[0]).name
        if self.fail_on == tool:
            log.write_text("Traceback: something broke\n")
            return 1
        if tool == "kanweflow-record":
            root = Path(_flag(command, "dataset.root"))
            (root / "meta").mkdir(parents=True)
            features = {
                "observation.state": {"dtype": "float32", "shape": [9], "names": None},
                "observation.pointcloud": {
                    "dtype": "float32",
                    "shape": [64, 3],
                    "names": None,
                },
                "action": {"dtype": "float32", "shape": [4], "names": None},
            }
            (root / "meta" / "info.json").write_text(json.dumps({"features": features, "total_frames": 50}))
        elif tool == "lerobot-train":
            if any(arg.startswith("--resume") for arg in command):
                out = Path(_flag(command, "config_path")).parents[3]
                steps, save = 25, 10
            else:
                out = Path(_flag(command, "output_dir"))
                steps, save = (
                    int(_flag(command, "steps")),
                    int(_flag(command, "save_freq")),
                )
            for step in checkpoint_steps(steps, save):
                ckpt = out / "checkpoints" / f"{step:06d}"
                (ckpt / "training_state").mkdir(parents=True, exist_ok=True)
                (ckpt / "pretrained_model").mkdir(exist_ok=True)
                (ckpt / "training_state" / "training_step.json").write_text(json.dumps({"step": step}))
        elif tool == "lerobot-eval":
            step = int(Path(_flag(command, "policy.path")).parent.name)
            out = Path(_flag(command, "output_dir"))
            out.mkdir(parents=True)
            overall = {
                "pc_success": SUCCESS_BY_STEP[step],
                "n_episodes": int(_flag(command, "eval.n_episodes")),
            }
            (out / "eval_info.json").write_text(json.dumps({"overall": overall}))
        return 0

    def tools(self):
        return [Path(c[0]).name for c in self.calls]


@pytest.fixture
def scale():
    return replace(get_scale("smoke"), steps=25, save_every=10)


def _run(scale, out, tools):
    benchmark = SuccessBenchmark(scale, out, "cpu", Ledger(out / "ledger.json", executor=tools))
    return benchmark.run([parse_task("reach-v3")], resolve_arms(["kanweflow"])), benchmark


def test_first_run_executes_everything_and_computes_sr(scale, tmp_path):
    tools = FakeTools()
    results, benchmark = _run(scale, tmp_path, tools)
    assert tools.tools() == [
        "kanweflow-record",
        "lerobot-train",
        "lerobot-eval",
        "lerobot-eval",
        "lerobot-eval",
    ]
    assert benchmark.num_runs([parse_task("reach-v3")], resolve_arms(["kanweflow"])) == len(tools.calls)
    run = results["reach-v3"]["arms"]["kanweflow"]["0"]
    assert [c["step"] for c in run["checkpoints"]] == [10, 20, 25]
    # Checkpoints at 20, 60, 40 %: SR1 = 60, SR3 = SR5 = (20 + 60 + 40) / 3 = 40.
    assert run["sr"] == {"SR1": 60.0, "SR3": 40.0, "SR5": 40.0}
    assert results["reach-v3"]["column"] == "metaworld/easy"


def test_completed_runs_are_skipped(scale, tmp_path):
    first, _ = _run(scale, tmp_path, FakeTools())
    tools = FakeTools()
    again, _ = _run(scale, tmp_path, tools)
    assert tools.calls == []
    assert again == first


def test_a_run_whose_output_is_gone_is_redone(scale, tmp_path):
    _run(scale, tmp_path, FakeTools())
    eval_info = tmp_path / "eval" / "reach-v3" / "kanweflow" / "seed0" / "step000020" / "eval_info.json"
    eval_info.unlink()
    tools = FakeTools()
    _run(scale, tmp_path, tools)
    assert tools.tools() == ["lerobot-eval"]
    assert Path(_flag(tools.calls[0], "policy.path")).parent.name == "000020"


def test_a_failed_run_is_reported_and_not_recorded(scale, tmp_path):
    with pytest.raises(
        RunError,
        match=r"train/reach-v3/kanweflow/seed0 failed \(exit status 1\)(.|\n)*something broke",
    ):
        _run(scale, tmp_path, FakeTools(fail_on="lerobot-train"))
    ledger = json.loads((tmp_path / "ledger.json").read_text())
    assert list(ledger) == ["record/metaworld_pointcloud/reach-v3/cloud"]
    # The rerun skips the recording and retries the training.
    tools = FakeTools()
    _run(scale, tmp_path, tools)
    assert tools.tools()[0] == "lerobot-train"


def test_an_interrupted_training_resumes_from_its_last_checkpoint(scale, tmp_path):
    _run(scale, tmp_path, FakeTools())
    # Simulate a kill after the first checkpoint: no ledger entry, a `last` checkpoint on disk.
    ledger_path = tmp_path / "ledger.json"
    entries = json.loads(ledger_path.read_text())
    entries = {k: v for k, v in entries.items() if k.startswith("record/")}
    ledger_path.write_text(json.dumps(entries))
    train_dir = tmp_path / "train" / "reach-v3" / "kanweflow" / "seed0"
    (train_dir / "checkpoints" / "last").symlink_to("000010")
    (train_dir / "checkpoints" / "000010" / "pretrained_model" / "train_config.json").write_text("{}")
    tools = FakeTools()
    _run(scale, tmp_path, tools)
    train_calls = [c for c in tools.calls if Path(c[0]).name == "lerobot-train"]
    assert len(train_calls) == 1 and "--resume=true" in train_calls[0]
    assert _flag(train_calls[0], "config_path").endswith(
        "checkpoints/last/pretrained_model/train_config.json"
    )
    # The first attempt's log is kept; the resumed attempt writes its own, so together they time the run.
    logs = sorted(p.name for p in (tmp_path / "logs" / "train" / "reach-v3" / "kanweflow").iterdir())
    assert logs == ["seed0.log", "seed0.resume1.log"]
    # Started over (its checkpoints gone), the run's old attempts' logs go with them.
    shutil.rmtree(train_dir)
    entries = {k: v for k, v in json.loads(ledger_path.read_text()).items() if k.startswith("record/")}
    ledger_path.write_text(json.dumps(entries))
    _run(scale, tmp_path, FakeTools())
    logs = sorted(p.name for p in (tmp_path / "logs" / "train" / "reach-v3" / "kanweflow").iterdir())
    assert logs == ["seed0.log"]


def test_evaluate_saved_scores_the_checkpoints_saved_so_far_and_trains_nothing(scale, tmp_path):
    _run(scale, tmp_path, FakeTools())
    train_dir = tmp_path / "train" / "reach-v3" / "kanweflow" / "seed0"
    # A run still training: only its first checkpoint is on disk, and no evaluation has been done.
    for step in ("000020", "000025"):
        shutil.rmtree(train_dir / "checkpoints" / step)
    shutil.rmtree(tmp_path / "eval")
    tools = FakeTools()
    benchmark = SuccessBenchmark(
        scale, tmp_path, "cpu", Ledger(tmp_path / "ledger.json", executor=tools), evaluate_saved=True
    )
    results = benchmark.run([parse_task("reach-v3")], resolve_arms(["kanweflow"]))
    assert tools.tools() == ["lerobot-eval"]
    assert Path(_flag(tools.calls[0], "policy.path")).parent.name == "000010"
    assert [c["step"] for c in results["reach-v3"]["arms"]["kanweflow"]["0"]["checkpoints"]] == [10]


def test_evaluate_saved_leaves_out_an_arm_without_a_checkpoint_yet(scale, tmp_path):
    _run(scale, tmp_path, FakeTools())
    # A second arm's run has started and saved nothing: the first arm's curve is reported all the same.
    (tmp_path / "train" / "reach-v3" / "flowpolicy" / "seed0" / "checkpoints").mkdir(parents=True)
    tools = FakeTools()
    benchmark = SuccessBenchmark(
        scale, tmp_path, "cpu", Ledger(tmp_path / "ledger.json", executor=tools), evaluate_saved=True
    )
    results = benchmark.run([parse_task("reach-v3")], resolve_arms(["kanweflow", "flowpolicy"]))
    assert tools.calls == []  # the first arm's evaluations are in the ledger already
    assert list(results["reach-v3"]["arms"]) == ["kanweflow"]
    assert [c["step"] for c in results["reach-v3"]["arms"]["kanweflow"]["0"]["checkpoints"]] == [10, 20, 25]


def test_two_processes_sharing_a_ledger_keep_each_others_entries(tmp_path):
    from benchmarks.paper.ledger import Run

    path = tmp_path / "ledger.json"
    training, evaluating = (Ledger(path, executor=lambda command, log: 0) for _ in range(2))
    for ledger, key in ((evaluating, "eval/a"), (training, "train/a")):
        proof = tmp_path / f"{key.replace('/', '_')}.done"
        proof.write_text("")
        ledger.run(Run(key, ("tool",), tmp_path / "log", proof))
    assert sorted(json.loads(path.read_text())) == ["eval/a", "train/a"]


def test_the_curves_scale_trains_with_the_streaming_reader(tmp_path):
    curves = replace(get_scale("curves"), steps=25, save_every=10, tasks=("reach-v3",))
    tools = FakeTools()
    SuccessBenchmark(curves, tmp_path, "cpu", Ledger(tmp_path / "ledger.json", executor=tools)).run(
        [parse_task("reach-v3")], resolve_arms(["kanweflow"])
    )
    train = next(c for c in tools.calls if Path(c[0]).name == "lerobot-train")
    assert "--dataset.streaming=true" in train and _flag(train, "num_workers") == "1"


def test_given_demos_are_used_instead_of_recording(scale, tmp_path):
    demos = tmp_path / "door_demos"
    FakeTools()(("kanweflow-record", f"--dataset.root={demos}"), tmp_path / "log")
    task = parse_task(f"adroit_pointcloud:door@{demos}")
    assert task.column == "adroit/door"
    tools = FakeTools()
    benchmark = SuccessBenchmark(
        scale,
        tmp_path / "bench",
        "cpu",
        Ledger(tmp_path / "bench" / "ledger.json", executor=tools),
    )
    benchmark.run([task], resolve_arms(["kanweflow"]))
    assert tools.tools() == [
        "lerobot-train",
        "lerobot-eval",
        "lerobot-eval",
        "lerobot-eval",
    ]
    assert _flag(tools.calls[0], "dataset.root") == str(demos)
    assert "--env.type=adroit_pointcloud" in tools.calls[1]
    with pytest.raises(ValueError, match="--tasks: .* is not a LeRobotDataset"):
        parse_task(f"adroit_pointcloud:pen@{tmp_path / 'missing'}")


class FakeToolsWithOnlineWeights(FakeTools):
    """An evaluation with `--policy.acting_ema.enable=false` scores 5 points less, so each arm's numbers are its own."""

    def __call__(self, command, log: Path) -> int:
        status = super().__call__(command, log)
        if Path(command[0]).name == "lerobot-eval" and "--policy.acting_ema.enable=false" in command:
            info = Path(_flag(command, "output_dir")) / "eval_info.json"
            data = json.loads(info.read_text())
            data["overall"]["pc_success"] -= 5.0
            info.write_text(json.dumps(data))
        return status


def test_an_evaluation_variant_evaluates_its_base_arms_checkpoints_without_training(scale, tmp_path):
    tools = FakeToolsWithOnlineWeights()
    arms = resolve_arms(["kanweflow", "kanweflow_online_weights"])
    progress = []
    benchmark = SuccessBenchmark(
        scale, tmp_path, "cpu", Ledger(tmp_path / "ledger.json", executor=tools), progress=progress.append
    )
    results = benchmark.run([parse_task("reach-v3")], arms)
    # One recording, one training, three evaluations per arm; the progress bar counts each run once.
    assert tools.tools() == ["kanweflow-record", "lerobot-train"] + ["lerobot-eval"] * 6
    assert benchmark.num_runs([parse_task("reach-v3")], arms) == len(tools.calls) == len(progress)
    assert len(set(progress)) == len(progress)
    base_dir = tmp_path / "train" / "reach-v3" / "kanweflow" / "seed0"
    variant_evals = [c for c in tools.calls if "--policy.acting_ema.enable=false" in c]
    assert [Path(_flag(c, "policy.path")) for c in variant_evals] == [
        base_dir / "checkpoints" / f"{step:06d}" / "pretrained_model" for step in (10, 20, 25)
    ]
    assert [_flag(c, "output_dir") for c in variant_evals] == [
        str(tmp_path / "eval" / "reach-v3" / "kanweflow_online_weights" / "seed0" / f"step{step:06d}")
        for step in (10, 20, 25)
    ]
    variant = results["reach-v3"]["arms"]["kanweflow_online_weights"]["0"]
    assert variant["train_dir"] == str(base_dir) and variant["trained_by"] == "kanweflow"
    assert [c["pc_success"] for c in variant["checkpoints"]] == [15.0, 55.0, 35.0]
    assert [c["pc_success"] for c in results["reach-v3"]["arms"]["kanweflow"]["0"]["checkpoints"]] == [
        20.0,
        60.0,
        40.0,
    ]


def test_a_variant_listed_alone_trains_its_base_arm_once_and_resumes(scale, tmp_path):
    arms = resolve_arms(["kanweflow_online_weights"])
    tools = FakeToolsWithOnlineWeights()
    benchmark = SuccessBenchmark(scale, tmp_path, "cpu", Ledger(tmp_path / "ledger.json", executor=tools))
    benchmark.run([parse_task("reach-v3")], arms)
    assert tools.tools() == ["kanweflow-record", "lerobot-train"] + ["lerobot-eval"] * 3
    assert _flag(tools.calls[1], "output_dir") == str(tmp_path / "train" / "reach-v3" / "kanweflow" / "seed0")
    assert benchmark.num_runs([parse_task("reach-v3")], arms) == len(tools.calls)
    # Adding the base arm later reuses that training: only the base arm's own evaluations run.
    tools = FakeToolsWithOnlineWeights()
    _run(scale, tmp_path, tools)
    assert tools.tools() == ["lerobot-eval"] * 3
    assert not any("--policy.acting_ema.enable=false" in c for c in tools.calls)


def test_checkpoint_records_add_up_the_attempts_to_their_last_checkpoints(tmp_path):
    from benchmarks.paper.pipeline import checkpoint_records

    first, resumed = tmp_path / "seed0.log", tmp_path / "seed0.resume1.log"
    first.write_text(
        "INFO 2026-12-16 10:00:00 ot_train.py:272 {'batch_size': 32}\n"
        "Training:  10%|#  | 2000/20000 [09:55<1:30:00]INFO 2026-12-16 10:09:59 ot_train.py:641 step:2K "
        "smpl:64K loss:0.031 grdn:0.5 lr:1.0e-04 updt_s:0.3 data_s:0.1 log10_acr_loss:-1.5\n"
        "INFO 2026-12-16 10:10:00 ot_train.py:687 Checkpoint policy after step 2000\n"
        "INFO 2026-12-16 10:19:59 ot_train.py:641 step:4K loss:2.5e-02 updt_s:0.3 log10_acr_loss:-1.75\n"
        "INFO 2026-12-16 10:20:00 ot_train.py:687 Checkpoint policy after step 4000\n"
        "INFO 2026-12-16 10:25:00 ot_train.py:641 step:5K loss:0.02 updt_s:0.3\n"  # killed here: lost work
    )
    resumed.write_text(
        "INFO 2026-12-16 11:00:00 ot_train.py:272 {'resume': True}\n"
        "INFO 2026-12-16 11:10:30 ot_train.py:687 Checkpoint policy after step 6000\n"
    )
    missing = tmp_path / "seed0.resume2.log"
    assert checkpoint_records([first, resumed, missing]) == {
        2000: {"train_s": 600.0, "loss": 0.031, "log10_acr_loss": -1.5},
        4000: {"train_s": 1200.0, "loss": 0.025, "log10_acr_loss": -1.75},
        6000: {"train_s": 1830.0},  # no loss line in that attempt before its checkpoint
    }


# --- `--train_until`: trainings stopped at an intermediate checkpoint, evaluated, and resumed later.


class GradualTraining(FakeTools):
    """A lerobot-train that saves its checkpoints one at a time, as LeRobot does (the checkpoint, then
    the `last` link to it), and is stopped when the runner's `stop_when` says so."""

    def __call__(self, command, log: Path, stop_when=None) -> int:
        if Path(command[0]).name != "lerobot-train":
            return super().__call__(command, log)
        self.calls.append(command)
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text("fake log line\n")
        if any(arg.startswith("--resume") for arg in command):
            checkpoints = Path(_flag(command, "config_path")).parents[2]
            start = int(
                json.loads((checkpoints / "last" / "training_state" / "training_step.json").read_text())[
                    "step"
                ]
            )
        else:
            checkpoints, start = Path(_flag(command, "output_dir")) / "checkpoints", 0
        for step in (s for s in (10, 20, 25) if s > start):
            ckpt = checkpoints / f"{step:06d}"
            (ckpt / "training_state").mkdir(parents=True)
            (ckpt / "pretrained_model").mkdir()
            (ckpt / "pretrained_model" / "train_config.json").write_text("{}")
            (ckpt / "training_state" / "training_step.json").write_text(json.dumps({"step": step}))
            last = checkpoints / "last"
            last.unlink(missing_ok=True)
            last.symlink_to(ckpt.name)
            if stop_when is not None and stop_when():
                return 0
        return 0


def _run_until(scale, out, tools, until):
    benchmark = SuccessBenchmark(
        scale, out, "cpu", Ledger(out / "ledger.json", executor=tools), train_until=until
    )
    results = benchmark.run([parse_task("reach-v3")], resolve_arms(["kanweflow"]))
    return [c["step"] for c in results["reach-v3"]["arms"]["kanweflow"]["0"]["checkpoints"]]


def test_a_run_stops_at_its_checkpoint_and_resumes_from_there(scale, tmp_path):
    tools = GradualTraining()
    assert _run_until(scale, tmp_path, tools, until=10) == [10]
    assert tools.tools() == ["kanweflow-record", "lerobot-train", "lerobot-eval"]
    assert not (tmp_path / "train" / "reach-v3" / "kanweflow" / "seed0" / "checkpoints" / "000020").exists()
    entries = json.loads((tmp_path / "ledger.json").read_text())
    assert "train/reach-v3/kanweflow/seed0" not in entries  # stopped, not done

    tools = GradualTraining()
    assert _run_until(scale, tmp_path, tools, until=10) == [10]  # already there: nothing runs again
    assert tools.calls == []

    assert _run_until(scale, tmp_path, tools, until=20) == [10, 20]
    assert tools.tools() == ["lerobot-train", "lerobot-eval"]
    assert any(arg.startswith("--resume") for arg in tools.calls[0])

    tools = GradualTraining()
    assert _run_until(scale, tmp_path, tools, until=None) == [10, 20, 25]
    assert tools.tools() == ["lerobot-train", "lerobot-eval"]
    assert "train/reach-v3/kanweflow/seed0" in json.loads((tmp_path / "ledger.json").read_text())


def test_execute_terminates_the_command_once_its_stopping_point_is_reached(tmp_path, monkeypatch):
    monkeypatch.setattr(ledger_module, "POLL_S", 0.05)
    marker = tmp_path / "checkpoint"
    script = f"import pathlib, time; pathlib.Path({str(marker)!r}).write_text('x'); time.sleep(60)"
    start = time.monotonic()
    status = execute((sys.executable, "-c", script), tmp_path / "log", stop_when=marker.exists)
    assert status == 0
    assert time.monotonic() - start < 30  # well before the command's own 60 s


def test_execute_without_a_stopping_point_returns_the_exit_status(tmp_path):
    assert execute((sys.executable, "-c", "raise SystemExit(3)"), tmp_path / "log") == 3
