"""Resumability: the record of completed runs in `<output_dir>/ledger.json`, and the subprocess layer.

A run (record a dataset, train an arm, evaluate one checkpoint) counts as done only when it exited 0,
its proof file exists and the ledger says so; an interrupted benchmark restarted with the same
`--output_dir` skips every done run. The ledger is rewritten atomically after each run, so a kill at
any moment leaves it valid. `execute` is the one place a subprocess is started (tests replace it).
"""

import json
import os
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

# How often a run with a stopping point checks whether it has reached it.
POLL_S = 5.0

# Offline, headless, no experiment tracker: the environment every child command runs in.
CHILD_ENV = {
    "HF_HUB_OFFLINE": "1",
    "MUJOCO_GL": "egl",
    "PYOPENGL_PLATFORM": "egl",
    "WANDB_MODE": "disabled",
}


class RunError(RuntimeError):
    pass


@dataclass(frozen=True)
class Run:
    key: str  # unique within a benchmark, e.g. "train/reach-v3/kanweflow/seed0"
    command: tuple[str, ...]
    log: Path
    proof: Path  # exists only once the run has finished (LeRobot writes it last)
    # True once the run has gone far enough for now (a training's intermediate checkpoint): the run is
    # stopped there and stays not done, so a later benchmark resumes it.
    stop_when: Callable[[], bool] | None = None


def execute(command: tuple[str, ...], log: Path, stop_when: Callable[[], bool] | None = None) -> int:
    """Run `command` with its output in `log`; the exit status, or 0 if it was stopped by `stop_when`."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as handle:
        proc = subprocess.Popen(
            command, stdout=handle, stderr=subprocess.STDOUT, env={**os.environ, **CHILD_ENV}
        )
        while True:
            try:
                return proc.wait(timeout=POLL_S if stop_when is not None else None)
            except subprocess.TimeoutExpired:
                if stop_when():
                    proc.terminate()
                    try:
                        proc.wait(timeout=60)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.wait()
                    return 0


class Ledger:
    def __init__(self, path: Path, executor: Callable[[tuple[str, ...], Path], int] = execute):
        self.path = Path(path)
        self.executor = executor
        self.entries: dict[str, dict] = json.loads(self.path.read_text()) if self.path.exists() else {}

    def is_done(self, run: Run) -> bool:
        return run.key in self.entries and run.proof.exists()

    def run(self, run: Run, before: Callable[[], None] | None = None) -> bool:
        """Execute `run` unless it is done or has reached its stopping point; True if it was executed.
        `before` clears a partial attempt. A run stopped at its stopping point is not recorded as done."""
        if self.is_done(run) or (run.stop_when is not None and run.stop_when()):
            return False
        if before is not None:
            before()
        start = time.time()
        extra = {} if run.stop_when is None else {"stop_when": run.stop_when}
        status = self.executor(run.command, run.log, **extra)
        wall_s = time.time() - start
        if status == 0 and run.stop_when is not None and run.stop_when() and not run.proof.exists():
            return True
        if status != 0 or not run.proof.exists():
            tail = "\n".join(run.log.read_text().splitlines()[-30:]) if run.log.exists() else "(no log)"
            reason = f"exit status {status}" if status != 0 else f"{run.proof} was not written"
            raise RunError(f"{run.key} failed ({reason}); last lines of {run.log}:\n{tail}")
        self.entries[run.key] = {
            "command": list(run.command),
            "log": str(run.log),
            "wall_s": wall_s,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        self._save()
        return True

    def _save(self) -> None:
        # Entries another process wrote meanwhile (`--evaluate_saved` beside a training) are kept.
        if self.path.exists():
            self.entries = {**json.loads(self.path.read_text()), **self.entries}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.entries, indent=1))
        os.replace(tmp, self.path)
