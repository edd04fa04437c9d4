"""What every benchmark records beside its figures: the machine, the code's revision, the load at the end.

A command's figures are one JSON object with the machine (`hardware()`) and the commit
(`source_revision()`) beside the numbers; `write_figures` stamps the load average when the command ends.
"""

import json
import os
import platform
import subprocess
from pathlib import Path


def hardware() -> dict:
    import torch

    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        names = [
            line.split(":", 1)[1].strip()
            for line in cpuinfo.read_text().splitlines()
            if line.startswith("model name")
        ]
        cpu = names[0] if names else cpu
    info = {
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
    }
    try:
        from importlib.metadata import version

        info["lerobot"] = version("lerobot")
    except Exception:  # noqa: BLE001 (the version is informative only)
        info["lerobot"] = "unknown"
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def machine_at_start() -> dict:
    """`hardware()` and the load average as a command starts (`write_figures` adds the one at its end)."""
    return {**hardware(), "load_average_start": os.getloadavg()}


def write_figures(figures: dict, path: Path | None) -> None:
    """Stamp the load average at the end on `figures["machine"]` and, given a path, write them there as JSON."""
    figures["machine"]["load_average_end"] = os.getloadavg()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(figures, indent=1, default=str))


def source_revision(directory: Path | None = None) -> dict:
    """The git commit of the code that produced the report and whether its checkout had uncommitted changes.

    directory: inside the checkout to read; default the one holding these benchmarks. Outside a git
    checkout (e.g. an exported copy of the repository): {"commit": None, "dirty": None}.
    `changes` lists `git status --porcelain` lines (ignored files, such as outputs/, are not among them).
    """
    cwd = Path(directory) if directory is not None else Path(__file__).resolve().parent

    def git(*args: str) -> str:
        done = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True, timeout=30)
        return done.stdout.rstrip("\n")

    try:
        commit = git("rev-parse", "HEAD")
        changes = git("status", "--porcelain").splitlines()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None, "changes": []}
    return {"commit": commit, "dirty": bool(changes), "changes": changes}
