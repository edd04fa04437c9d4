"""Run `lerobot-train` unchanged while recording what enters every optimisation step.

Usage: `python train_probe.py DUMP_DIR [--fix-resume-epoch] <lerobot-train arguments>`
(also under `accelerate launch`).

LeRobot's `update_policy` is wrapped (the training loop itself is LeRobot's own `main()`); before
each step `k` (k = optimizer steps already taken, read from the LR scheduler, so it is right after a resume) rank `r` writes
`DUMP_DIR/rank{r}_step{k:04d}.safetensors` with
  - `online.<name>` / `target.<name>`: the policy's state dict (online model and EMA target),
  - `optim.<param index>.<key>`: the optimizer state (param indices as integers, so the layout
    does not depend on dict order), `lr` (1,),
  - `rng.<key>`: python / numpy / torch RNG states as LeRobot serialises them,
  - `batch.<key>`: the preprocessed batch,
and after the step `loss` (1,), `after.<name>` (the EMA target after `policy.update()`) plus, under
several processes, `ranks_agree` (2,): whether the online weights and the EMA target are
bit-identical on every rank (`accelerator.gather`). The file's metadata holds `distributed_type`,
`num_processes` and the torch.distributed `backend`.

`--fix-resume-epoch` works around a LeRobot 0.6.1 + accelerate 1.16 interaction (see
`test_resume.py`): accelerate's `DataLoaderShard.__iter__` calls `sampler.set_epoch(iteration)`,
with `iteration` counting from 0 in every process, which overwrites the epoch that
`EpisodeAwareSampler.load_state_dict` restored on `--resume`. The fix offsets that epoch by the
restored one, so a resumed run sees the data order the uninterrupted run saw.
"""

import sys
from pathlib import Path

import torch
from safetensors.torch import save_file


def _flat(tensors: dict[str, torch.Tensor]) -> torch.Tensor:
    """All tensors as one float64 vector (B,), in key order, for a cross-rank comparison."""
    return torch.cat([tensors[k].detach().double().flatten() for k in sorted(tensors)])


def _optimizer_tensors(optimizer) -> dict[str, torch.Tensor]:
    out = {"lr": torch.tensor([optimizer.param_groups[0]["lr"]], dtype=torch.float64)}
    for index, state in optimizer.state_dict()["state"].items():
        for key, value in state.items():
            out[f"optim.{int(index)}.{key}"] = torch.as_tensor(value).detach().clone()
    return out


def _group_of(state_key: str) -> str:
    """The record group of a policy state-dict key: the consistency target, the acting EMA, or the online weights."""
    if state_key.startswith("target_model."):
        return "target"
    if state_key.startswith("ema_model.") or state_key == "ema_updates":
        return "ema"
    return "online"


def install(dump_dir: Path, fix_resume_epoch: bool) -> None:
    import lerobot.scripts.lerobot_train as lerobot_train
    from lerobot.utils.random_utils import serialize_rng_state

    dump_dir.mkdir(parents=True, exist_ok=True)
    original_update = lerobot_train.update_policy

    def recording_update(
        train_metrics, policy, batch, optimizer, grad_clip_norm, accelerator, lr_scheduler=None, **kw
    ):
        step = lr_scheduler.scheduler.last_epoch  # AcceleratedScheduler wraps the LambdaLR
        rank = accelerator.process_index
        unwrapped = accelerator.unwrap_model(policy)
        record = {
            **{f"{_group_of(k)}.{k}": v.detach().clone() for k, v in unwrapped.state_dict().items()},
            **_optimizer_tensors(optimizer),
            **{f"rng.{k}": v.clone() for k, v in serialize_rng_state().items()},
            **{f"batch.{k}": v.detach().clone() for k, v in batch.items() if isinstance(v, torch.Tensor)},
        }
        result = original_update(
            train_metrics,
            policy,
            batch,
            optimizer,
            grad_clip_norm,
            accelerator,
            lr_scheduler=lr_scheduler,
            **kw,
        )
        record["loss"] = torch.tensor([train_metrics.loss.val], dtype=torch.float64)
        record.update(
            {
                f"after.{k}": v.detach().clone()
                for k, v in unwrapped.state_dict().items()
                if k.startswith("target_model.")
            }
        )
        if accelerator.num_processes > 1:
            state = unwrapped.state_dict()
            agree = []
            for prefix in ("model.", "target_model."):
                flat = _flat({k: v for k, v in state.items() if k.startswith(prefix)}).unsqueeze(0)
                gathered = accelerator.gather(flat)  # (num_processes, P)
                agree.append(bool((gathered == gathered[0]).all()))
            record["ranks_agree"] = torch.tensor(agree)
        metadata = {
            "distributed_type": str(accelerator.distributed_type),
            "num_processes": str(accelerator.num_processes),
            "backend": torch.distributed.get_backend() if torch.distributed.is_initialized() else "none",
        }
        path = dump_dir / f"rank{rank}_step{step:04d}.safetensors"
        save_file({k: v.contiguous() for k, v in record.items()}, str(path), metadata=metadata)
        return result

    lerobot_train.update_policy = recording_update

    if fix_resume_epoch:
        from lerobot.datasets import sampler as sampler_module

        cls = sampler_module.EpisodeAwareSampler
        original_load, original_set_epoch = cls.load_state_dict, cls.set_epoch

        def load_state_dict(self, state):
            original_load(self, state)
            self._restored_epoch = state["epoch"]

        def set_epoch(self, epoch):
            original_set_epoch(self, epoch + getattr(self, "_restored_epoch", 0))

        cls.load_state_dict, cls.set_epoch = load_state_dict, set_epoch


def main() -> None:
    args = sys.argv[1:]
    dump_dir = Path(args.pop(0))
    fix = "--fix-resume-epoch" in args
    if fix:
        args.remove("--fix-resume-epoch")
    install(dump_dir, fix)
    import lerobot.scripts.lerobot_train as lerobot_train

    sys.argv = ["lerobot-train", *args]
    lerobot_train.main()


if __name__ == "__main__":
    main()
