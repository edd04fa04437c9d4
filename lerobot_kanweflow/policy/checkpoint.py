"""Which weights a KAN-We-Flow checkpoint keeps where.

The policy holds up to three copies of the network: the online weights the optimizer trains
(`model.`), the consistency target theta^- (`target_model.`, unless the online network is its own
target) and, with `ema.enable`, the EMA of the weights it acts with (`ema_model.`, plus its update
count `ema_updates`). A checkpoint's `model.safetensors` holds the
acting weights only, under `model.` (the EMA when on, else the online weights): what acting needs, and
what a Hub push uploads. The rest is training state and goes into the `training_state/` directory
LeRobot writes beside `pretrained_model/` (with its optimizer and RNG state), where `--resume=true`
finds it: the target, and with the EMA on the online weights and the update count. A directory that
is not a `lerobot-train` checkpoint (a Hub download, a user's `save_pretrained` folder) holds a policy
for acting; loading it starts the online weights, the target and the EMA from the acting weights.

In a process group only rank 0 writes (`writes_checkpoints`): LeRobot 0.6.1 saves on the main process
only, its main branch (0.6.2.dev) saves on every rank and leaves the gate to the policy's
`_save_pretrained`, and every rank holds the same weights under DDP.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.distributed as dist
from huggingface_hub import save_torch_state_dict
from huggingface_hub.constants import SAFETENSORS_SINGLE_FILE
from safetensors.torch import load_file
from torch import Tensor

from lerobot.utils.constants import PRETRAINED_MODEL_DIR, TRAINING_STATE_DIR

ONLINE_PREFIX = "model."
TARGET_PREFIX = "target_model."
EMA_PREFIX = "ema_model."
EMA_UPDATES_KEY = "ema_updates"
TARGET_STATE_FILE = "kanweflow_ema_target.safetensors"
ONLINE_STATE_FILE = "kanweflow_online_weights.safetensors"


def writes_checkpoints() -> bool:
    """Whether this process writes the policy's files: rank 0 of a process group, or a process outside
    one (the rule of LeRobot's and accelerate's main process)."""
    return not (dist.is_available() and dist.is_initialized()) or dist.get_rank() == 0


def training_state_path(pretrained_dir: str | Path, filename: str) -> Path | None:
    """`<checkpoint>/training_state/<filename>` for a `lerobot-train` checkpoint's `pretrained_model`
    directory, or None for any other directory (it has no training state)."""
    pretrained_dir = Path(pretrained_dir)
    if pretrained_dir.name != PRETRAINED_MODEL_DIR:
        return None
    return pretrained_dir.parent / TRAINING_STATE_DIR / filename


def _with_prefix(state: dict[str, Tensor], prefix: str) -> dict[str, Tensor]:
    return {k: v for k, v in state.items() if k.startswith(prefix)}


def _renamed(state: dict[str, Tensor], old: str, new: str) -> dict[str, Tensor]:
    return {new + k.removeprefix(old): v for k, v in state.items() if k.startswith(old)}


def _save_one_file(state: dict[str, Tensor], path: Path) -> None:
    """Write `state` to the safetensors file `path` as LeRobot writes a state dict (no sharding, shared
    tensors written once)."""
    total_bytes = sum(t.numel() * t.element_size() for t in state.values())
    pattern = path.stem + "{suffix}" + path.suffix
    save_torch_state_dict(
        state, str(path.parent), filename_pattern=pattern, max_shard_size=max(total_bytes, 1)
    )


def save_policy_weights(state: dict[str, Tensor], save_directory: str | Path) -> None:
    """Write the policy's full state dict `state` as the module docstring lays it out."""
    save_directory = Path(save_directory)
    has_ema = any(k.startswith(EMA_PREFIX) for k in state)
    online = _with_prefix(state, ONLINE_PREFIX)
    acting = _renamed(state, EMA_PREFIX, ONLINE_PREFIX) if has_ema else online
    _save_one_file(acting, save_directory / SAFETENSORS_SINGLE_FILE)
    training_files = {}
    if any(k.startswith(TARGET_PREFIX) for k in state):
        training_files[TARGET_STATE_FILE] = _with_prefix(state, TARGET_PREFIX)
    if has_ema:
        training_files[ONLINE_STATE_FILE] = {**online, EMA_UPDATES_KEY: state[EMA_UPDATES_KEY]}
    for filename, part in training_files.items():
        path = training_state_path(save_directory, filename)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            _save_one_file(part, path)


def load_policy_weights(model_file: str | Path, with_target: bool, with_ema: bool) -> dict[str, Tensor]:
    """The full state dict of a policy, with a consistency target and an acting EMA when asked, from a
    saved `model.safetensors`.

    Online weights: from the training state if the checkpoint has one, else the acting weights. Target:
    from `model.safetensors` itself (where older checkpoints keep it), else from the
    training state, else a copy of the online weights. EMA: the acting weights, with the update count
    of the training state (0 without one). Loads on the CPU.
    """
    saved = load_file(str(model_file))
    acting = _with_prefix(saved, ONLINE_PREFIX)
    directory = Path(model_file).parent
    online_path = training_state_path(directory, ONLINE_STATE_FILE)
    training_online = load_file(str(online_path)) if online_path is not None and online_path.is_file() else {}
    online = _with_prefix(training_online, ONLINE_PREFIX) or acting
    state = dict(online)
    if with_target:
        target = _with_prefix(saved, TARGET_PREFIX)
        if not target:
            target_path = training_state_path(directory, TARGET_STATE_FILE)
            if target_path is not None and target_path.is_file():
                target = load_file(str(target_path))
            else:
                target = _renamed(online, ONLINE_PREFIX, TARGET_PREFIX)
        state.update(target)
    if with_ema:
        state.update(_renamed(acting, ONLINE_PREFIX, EMA_PREFIX))
        state[EMA_UPDATES_KEY] = training_online.get(EMA_UPDATES_KEY, torch.zeros((), dtype=torch.long))
    return state
