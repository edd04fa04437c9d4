"""Data parallel training on LeRobot's own engine: `accelerate launch ... lerobot-train` with 2 CPU processes.

`accelerate launch --cpu --num_processes 2` does not do this: with `--cpu` accelerate's simple
launcher starts ONE process (world size 1, "Effective batch size: 8 x 1"). Two gloo processes on
a CPU-only machine come from `--multi_gpu --num_processes 2` (torchrun) with `--policy.device=cpu`,
which makes `lerobot-train` build `Accelerator(cpu=True)` -> MULTI_CPU over gloo.

`train_probe.py` runs LeRobot's unchanged `main()` in each rank and, after every optimizer step
and `policy.update()`, gathers the online weights and the EMA target of every rank
(`accelerator.gather`) and records whether they are bit-identical.
"""

import pytest
import torch
from lerobot_cli import BIN, group, load_metadata, load_step, probe_cmd, run, train_flags
from safetensors.torch import load_file

STEPS = 3
# `accelerate launch` of two data-parallel processes on this machine (gloo on a CPU).
TWO_PROCESSES = [
    BIN / "accelerate",
    "launch",
    "--multi_gpu",
    "--num_processes",
    "2",
    "--num_machines",
    "1",
    "--mixed_precision",
    "no",
    "--dynamo_backend",
    "no",
]


@pytest.fixture(scope="module")
def ddp_run(tiny_dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    dump, out = root / "dump", root / "run"
    run(
        [
            *TWO_PROCESSES,
            *probe_cmd(dump, *train_flags(tiny_dataset, out, STEPS, batch_size=8, save_freq=STEPS))[1:],
        ]
    )
    return dump, out


def test_two_gloo_processes_train_on_different_data(ddp_run):
    dump, _ = ddp_run
    meta = load_metadata(dump, 0)
    assert meta == {
        "distributed_type": "DistributedType.MULTI_CPU",
        "num_processes": "2",
        "backend": "gloo",
    }, meta
    for step in range(STEPS):
        a, b = load_step(dump, step, rank=0), load_step(dump, step, rank=1)
        # Each rank gets its own shard of the global batch.
        assert not torch.equal(a["batch.action"], b["batch.action"])


def test_ema_target_is_identical_on_every_rank_after_each_step(ddp_run):
    dump, _ = ddp_run
    for step in range(STEPS):
        for rank in (0, 1):
            online_agree, target_agree = load_step(dump, step, rank)["ranks_agree"].tolist()
            assert online_agree and target_agree, (
                f"step {step}, rank {rank}: online {online_agree}, target {target_agree}"
            )
        # Also before the first step (DDP broadcasts all parameters from rank 0, the frozen target included).
        a, b = load_step(dump, step, 0), load_step(dump, step, 1)
        assert all(torch.equal(a[k], b[k]) for k in group(a, "target"))
    # The target really moved (a no-op update would pass the comparison trivially).
    first, last = load_step(dump, 0), load_step(dump, STEPS - 1)
    assert any(
        not torch.equal(first[k], last[f"after.{k.removeprefix('target.')}"]) for k in group(first, "target")
    )


def test_ddp_checkpoint_loads_in_one_process_with_rank_1s_target(ddp_run, tiny_dataset):
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_kanweflow import KANWeFlowPolicy

    dump, out = ddp_run
    checkpoint = out / "checkpoints" / f"{STEPS:06d}" / "pretrained_model"
    saved = load_file(str(checkpoint / "model.safetensors"))
    saved_target = load_file(str(checkpoint.parent / "training_state" / "kanweflow_ema_target.safetensors"))
    # No DDP `module.` prefix; the target on disk (written by rank 0) is rank 1's target after the last step.
    assert not any(k.startswith("module.") for k in (*saved, *saved_target))
    rank1_after = group(load_step(dump, STEPS - 1, rank=1), "after")
    assert rank1_after and all(
        torch.equal(saved_target[k.removeprefix("after.")], v) for k, v in rank1_after.items()
    )

    policy = KANWeFlowPolicy.from_pretrained(checkpoint).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    frame = tiny_dataset[0]
    action = post(policy.select_action(pre({k: frame[k] for k in policy.config.input_features})))
    assert action.shape == (1, 4) and torch.isfinite(action).all()


@pytest.mark.slow
def test_the_documented_command_with_the_real_lerobot_train_script(tiny_dataset, tmp_path):
    """docs/design.md's command as typed (`$(which lerobot-train)`, no probe), then the checkpoint in one process."""
    from lerobot_kanweflow import KANWeFlowPolicy

    out = tmp_path / "run"
    proc = run(
        [
            *TWO_PROCESSES,
            BIN / "lerobot-train",
            *train_flags(tiny_dataset, out, 2, batch_size=8, save_freq=2),
        ]
    )
    assert "Effective batch size: 8 x 2 = 16" in proc.stdout + proc.stderr
    policy = KANWeFlowPolicy.from_pretrained(out / "checkpoints" / "000002" / "pretrained_model")
    assert any(
        not torch.equal(a, b)
        for a, b in zip(policy.model.parameters(), policy.target_model.parameters(), strict=True)
    )


@pytest.mark.slow
def test_accelerate_cpu_flag_starts_a_single_process(tiny_dataset, tmp_path):
    """Pins accelerate 1.16 behaviour behind docs/design.md's advice: `--cpu --num_processes 2` is NOT data parallel."""
    proc = run(
        [
            BIN / "accelerate",
            "launch",
            "--cpu",
            "--num_processes",
            "2",
            "--num_machines",
            "1",
            "--mixed_precision",
            "no",
            "--dynamo_backend",
            "no",
            BIN / "lerobot-train",
            *train_flags(tiny_dataset, tmp_path / "run", 1, batch_size=8, save_freq=1),
        ]
    )
    # One process in a world of one (two independent processes would each log this line).
    assert (proc.stdout + proc.stderr).count("Effective batch size: 8 x 1 = 8") == 1
