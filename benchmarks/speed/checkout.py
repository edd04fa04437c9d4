"""Another commit's files beside this checkout, to measure both with the same command."""

import subprocess
import tarfile
from pathlib import Path

# This checkout's root: the plugin and the benchmarks a measurement compares against a baseline commit.
REPOSITORY = Path(__file__).resolve().parents[2]


def full_commit(revision: str) -> str:
    """The full hash `revision` (a branch, tag or short hash) names in this checkout."""
    return subprocess.run(
        ["git", "-C", str(REPOSITORY), "rev-parse", revision], capture_output=True, text=True, check=True
    ).stdout.strip()


def unpack_commit(commit: str, into: Path) -> Path:
    """The files of `commit` under `into` (a folder to put first on PYTHONPATH)."""
    archive = subprocess.run(
        ["git", "-C", str(REPOSITORY), "archive", "--format=tar", commit], capture_output=True, check=True
    ).stdout
    into.mkdir(parents=True, exist_ok=True)
    archive_path = into.parent / f"{into.name}.tar"
    archive_path.write_bytes(archive)
    with tarfile.open(archive_path) as tar:
        tar.extractall(into, filter="data")
    archive_path.unlink()
    return into
