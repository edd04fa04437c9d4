"""`lerobot-train --config_path=<ckpt>/pretrained_model/train_config.json --resume=true` continues the run.

`pretrained_model/model.safetensors` holds the acting weights (the EMA of the weights); the online
weights, the EMA's update count and the consistency target are saved in the checkpoint's
`training_state/` and loaded from there by `from_pretrained` of `<checkpoint>/pretrained_model`, the
path `--resume` takes.

Reference: one uninterrupted 4-step run (batch 36 of the 72-frame tiny dataset = 2 steps per epoch,
a checkpoint after every step). Every comparison is bit-exact (tolerance 0): the runs use the same
binary, thread count and inputs on the same CPU, whose kernels are deterministic, so any difference
means some state was not restored. A tolerance would hide e.g. an EMA target rebuilt from the online
weights, which stay close to it.

What LeRobot 0.6.1 itself breaks (found with `train_probe.py`, which records every step):
  1. Data order after resuming in epoch e >= 1. LeRobot restores `EpisodeAwareSampler` to
     (epoch e, offset), but accelerate's `DataLoaderShard.__iter__` then calls
     `sampler.set_epoch(0)` (its own iteration counter restarts at 0), so the resumed run replays
     epoch 0's permutation from that offset. Weights, EMA target, optimizer, scheduler, step and RNG
     are still restored bit-exactly (tested here).
  2. Resuming mid-epoch: the fresh DataLoader iterator draws its `_base_seed` from the global torch
     RNG (one int64), a draw the uninterrupted run made at the epoch start, so the noise/time
     samples of the objective shift by one draw after the resume.
Neither is in the plugin. The exact-continuation test therefore resumes at an epoch boundary
(no extra draw) with `--fix-resume-epoch` (the probe offsets accelerate's epoch by the restored one).
"""

import shutil

import pytest
import torch
from lerobot_cli import group, load_step, probe_cmd, run, train_flags
from safetensors.torch import load_file

STEPS, BATCH = 4, 36  # 72 frames / 36 = 2 steps per epoch: step 2 is an epoch boundary, step 1 is not.


@pytest.fixture(scope="module")
def straight(tiny_dataset, tmp_path_factory):
    """The uninterrupted run: probe records (before each step) and its checkpoints."""
    root = tmp_path_factory.mktemp("resume")
    run(
        probe_cmd(root / "dump_straight", *train_flags(tiny_dataset, root / "run", STEPS, BATCH, save_freq=1))
    )
    final = root / "straight_final"
    shutil.copytree(root / "run" / "checkpoints" / f"{STEPS:06d}", final)
    return root


def resume(root, from_step: int, name: str, *probe_options: str):
    """Resume the straight run from its checkpoint `from_step` into a fresh output dir; returns (dump, run dir)."""
    config = root / "run" / "checkpoints" / f"{from_step:06d}" / "pretrained_model" / "train_config.json"
    out, dump = root / f"run_{name}", root / f"dump_{name}"
    run(probe_cmd(dump, *probe_options, f"--config_path={config}", "--resume=true", f"--output_dir={out}"))
    return dump, out


def assert_equal_groups(a, b, groups):
    for name in groups:
        ga, gb = group(a, name), group(b, name)
        assert ga.keys() == gb.keys(), f"{name}: keys differ {set(ga) ^ set(gb)}"
        differing = [k for k in ga if not torch.equal(ga[k], gb[k])]
        assert not differing, f"{name}: {len(differing)} tensors differ after resume, e.g. {differing[:3]}"


@pytest.fixture(scope="module")
def resumed_at_epoch_boundary(straight):
    return resume(straight, 2, "boundary_fixed", "--fix-resume-epoch")


def test_resume_restores_weights_target_optimizer_scheduler_and_rng_bit_exactly(
    straight, resumed_at_epoch_boundary
):
    dump, _ = resumed_at_epoch_boundary
    before_straight, before_resumed = load_step(straight / "dump_straight", 2), load_step(dump, 2)
    # `lr` is the scheduler's output at the restored step; `online`/`target`/`ema` are the whole state dict.
    assert group(before_straight, "ema"), "the probe recorded no acting EMA: is `ema.enable` on by default?"
    assert_equal_groups(
        before_straight, before_resumed, ["online", "target", "ema", "optim", "lr", "rng", "batch"]
    )
    # The resumed process really started at step 2 (no earlier step recorded).
    assert sorted(p.name for p in dump.iterdir()) == [
        "rank0_step0002.safetensors",
        "rank0_step0003.safetensors",
    ]


def test_n_steps_straight_equal_half_plus_resume_plus_half(straight, resumed_at_epoch_boundary):
    dump, out = resumed_at_epoch_boundary
    for step in (2, 3):
        assert torch.equal(load_step(straight / "dump_straight", step)["loss"], load_step(dump, step)["loss"])
    expected = load_file(str(straight / "straight_final" / "pretrained_model" / "model.safetensors"))
    got = load_file(str(out / "checkpoints" / f"{STEPS:06d}" / "pretrained_model" / "model.safetensors"))
    assert expected.keys() == got.keys()
    # The deployed weights are the acting EMA alone, not the online weights (training state, below).
    assert expected and all(k.startswith("model.") for k in expected)
    online = load_file(
        str(straight / "straight_final" / "training_state" / "kanweflow_online_weights.safetensors")
    )
    assert any(not torch.equal(expected[k], online[k]) for k in expected)
    differing = [k for k in expected if not torch.equal(expected[k], got[k])]
    assert not differing, f"{len(differing)} tensors differ, e.g. {differing[:3]}"
    # The training state written at the end (EMA target, optimizer, scheduler, RNG, step) matches too.
    for name in (
        "kanweflow_ema_target.safetensors",
        "kanweflow_online_weights.safetensors",
        "optimizer_state.safetensors",
        "optimizer_param_groups.json",
        "scheduler_state.json",
        "rng_state.safetensors",
        "training_step.json",
    ):
        a = straight / "straight_final" / "training_state" / name
        b = out / "checkpoints" / f"{STEPS:06d}" / "training_state" / name
        if name.endswith(".safetensors"):
            ta, tb = load_file(str(a)), load_file(str(b))
            assert ta.keys() == tb.keys() and all(torch.equal(ta[k], tb[k]) for k in ta), name
        else:
            assert a.read_text() == b.read_text(), name
