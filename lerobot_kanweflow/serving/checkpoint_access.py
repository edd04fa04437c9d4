"""Which checkpoint and device a client may make the server load, with one answer for every refusal.

LeRobot's protocol lets the client name the checkpoint (`pretrained_name_or_path`) and the device. The
server loads only a checkpoint directory under its `--checkpoint_root` (the path resolved, symlinks
included, must stay under it), whose processors consist of registered steps (LeRobot's pipeline
loader imports and instantiates whatever `"class"` a processor JSON names) and name their state
files inside the directory. Every refusal gives the client the same `REFUSED_CHECKPOINT` text, so
the answers do not tell which paths exist on the server; the reason goes to the server's log.
"""

import json
from pathlib import Path

import torch

from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

REFUSED_CHECKPOINT = (
    "pretrained_name_or_path is not a checkpoint this server serves: it serves checkpoint directories under its "
    "--checkpoint_root (a path relative to that root, or absolute inside it) whose processors use registered steps"
)
CHECKPOINT_FILES = ("config.json", "model.safetensors")
PROCESSOR_FILES = tuple(
    f"{name}.json" for name in (POLICY_PREPROCESSOR_DEFAULT_NAME, POLICY_POSTPROCESSOR_DEFAULT_NAME)
)


class CheckpointRefused(ValueError):
    """A checkpoint the server does not load. `str()` is the reason, for the server's log only."""


def _inside(path: Path, root: Path, what: str) -> Path:
    try:
        resolved = path.resolve(strict=True)
    except (OSError, RuntimeError) as error:  # missing, unreadable, a symlink loop
        raise CheckpointRefused(f"{what}: {error}") from error
    if not resolved.is_relative_to(root):
        raise CheckpointRefused(f"{what} resolves to {resolved}, outside the checkpoint root {root}")
    return resolved


def servable_checkpoint(root: Path, path) -> Path:
    """The resolved checkpoint directory `path` names under `root` (itself resolved), if the server may load it.

    Raises `CheckpointRefused` (its text for the log; answer the client `REFUSED_CHECKPOINT`).
    """
    if type(path) is not str or not path or "\x00" in path:
        raise CheckpointRefused(f"pretrained_name_or_path is not a non-empty str path: {type(path).__name__}")
    directory = _inside(root / path, root, repr(path))
    if not directory.is_dir():
        raise CheckpointRefused(f"{directory} is not a directory")
    for name in (*CHECKPOINT_FILES, *PROCESSOR_FILES):
        if not _inside(directory / name, root, str(directory / name)).is_file():
            raise CheckpointRefused(f"{directory / name} is not a file")
    for name in PROCESSOR_FILES:
        file = directory / name
        try:
            steps = json.loads(file.read_text())["steps"]
            unregistered = [step.get("class", step) for step in steps if "registry_name" not in step]
            state_files = [step["state_file"] for step in steps if "state_file" in step]
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
            raise CheckpointRefused(f"{file}: not a readable processor file ({error!r})") from error
        if unregistered:
            raise CheckpointRefused(f"{file} names processor steps by import path {unregistered}")
        for state_file in state_files:
            if (
                type(state_file) is not str
                or Path(state_file).name != state_file
                or state_file in ("", ".", "..")
            ):
                raise CheckpointRefused(f"{file} names a state file outside its directory: {state_file!r}")
            _inside(directory / state_file, root, str(directory / state_file))
    return directory


def validated_device(device: str) -> str:
    """`device` as the cache keys it ("cuda" is the current CUDA device's "cuda:N"); ValueError unless it is
    "cpu", "cuda" or "cuda:N" of a device this machine has, or "mps" where available."""
    if device == "cpu":
        return "cpu"
    if device == "mps" and torch.backends.mps.is_available():
        return "mps"
    named_cuda = device == "cuda" or (
        device.startswith("cuda:") and device[5:].isdigit() and device[5:] == str(int(device[5:]))
    )
    if named_cuda and torch.cuda.is_available():
        index = torch.cuda.current_device() if device == "cuda" else int(device[5:])
        if index < torch.cuda.device_count():
            return f"cuda:{index}"
    available = ["cpu", *(f"cuda:{i}" for i in range(torch.cuda.device_count()))]
    if torch.backends.mps.is_available():
        available.append("mps")
    raise ValueError(f"device {device[:40]!r} is not one this server has: {available}")
