"""Tables II and III for every arm, measured in one process so the ratios are fair.

No training is needed: each arm's policy is built (random weights) for a Meta-World-like feature set
(1024x3 cloud, 9-d state, 128x128 camera for the image arm, 4-d action) and one action chunk is
produced by `policy.predict_action_chunk` at batch 1, as `lerobot-eval` does every `n_action_steps`.

- parameters: the trainable ones, i.e. the network used at inference (KAN-We-Flow's EMA target copy
  is a training device and is not counted, as in the paper's 33.6M);
- FLOPs per chunk: `torch.utils.flop_counter` (2 FLOPs per multiply-add; papers using thop report
  multiply-adds as "FLOPs", i.e. half of ours), over every network evaluation of the chunk;
- memory: weight bytes on the CPU (PyTorch exposes no CPU allocator peak), peak allocated bytes of one
  chunk on CUDA (the paper's "GPU usage");
- latency per chunk at batch 1: warm, median and spread of many calls (`speed.measure_latency`), on the
  CPU always and on CUDA when present. Arms slower than the scale's time budget get fewer calls.
"""

import gc
import os
import time

import torch

from lerobot.configs.types import FeatureType, PolicyFeature

from ..arms import Arm, arm_overrides
from ..speed.overview import count_flops, measure_latency

METAWORLD_FEATURES = {
    "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(9,)),
    "observation.pointcloud": PolicyFeature(type=FeatureType.STATE, shape=(1024, 3)),
    "observation.image": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 128, 128)),
}
MIN_CALLS = 10
ACTION_FEATURE = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,))}


def build_policy(arm: Arm, width_overrides: dict | None, device: str = "cpu"):
    """The arm's LeRobot policy for the Meta-World-like features; None widths = the paper's widths."""
    from lerobot.policies.factory import get_policy_class, make_policy_config

    import lerobot_kanweflow  # noqa: F401  (registers `kanweflow` with LeRobot's policy factory)

    config = make_policy_config(
        arm.policy_type,
        input_features={key: METAWORLD_FEATURES[key] for key in arm.inputs},
        output_features=dict(ACTION_FEATURE),
        device=device,
        **arm_overrides(arm, width_overrides or {}),
    )
    policy = get_policy_class(arm.policy_type)(config)
    return policy.to(device).eval()


def observation_batch(policy, device: str) -> dict[str, torch.Tensor]:
    """One normalised observation window (1, n_obs_steps, ...) for every input of the policy."""
    generator = torch.Generator().manual_seed(0)
    n_obs = policy.config.n_obs_steps
    return {
        key: (torch.rand((1, n_obs, *ft.shape), generator=generator) * 2 - 1).to(device)
        for key, ft in policy.config.input_features.items()
    }


def chunk_fn(policy, device: str):
    """A closure producing one action chunk at batch 1 (synchronised on CUDA so timings are real)."""
    batch = observation_batch(policy, device)

    @torch.no_grad()
    def act():
        policy.reset()  # empty queues: predict from the given window, as at every chunk boundary
        out = policy.predict_action_chunk(batch)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        return out

    return act


def backbone_flops(flops_by_module: dict[str, int]) -> int:
    """FLOPs outside the observation encoders: the velocity / denoising network (the paper's focus)."""
    return sum(v for name, v in flops_by_module.items() if "Encoder" not in name)


def timed_latency(fn, calls: int, warmup: int, budget_s: float) -> dict:
    """`measure_latency` with the call count cut so the timed calls fit in `budget_s`.

    At least 10 calls: `measure_latency`'s p10/p90 are deciles, which need 10 samples to be inside the data.
    """
    start = time.perf_counter()
    fn()  # the first warm-up call: sizes the budget
    probe_s = max(time.perf_counter() - start, 1e-6)
    repeats = max(MIN_CALLS, min(calls, int(budget_s / probe_s)))
    # Further warm-up calls only as far as they fit in a tenth of the budget (one is enough for slow arms).
    extra_warmup = max(0, min(warmup - 1, int(0.1 * budget_s / probe_s)))
    timing = measure_latency(fn, repeats=repeats, warmup=extra_warmup)
    return {
        "median_ms": timing.median_ms,
        "p10_ms": timing.p10_ms,
        "p90_ms": timing.p90_ms,
        "min_ms": timing.min_ms,
        "calls": timing.repeats,
        # Process CPU time per call / (wall time * threads): well below 1 means the cores were shared.
        "cpu_median_ms": timing.cpu_median_ms,
        "core_share": timing.core_share,
    }


def measure_arm(
    arm: Arm,
    width_overrides: dict | None,
    devices: list[str],
    calls: int,
    warmup: int,
    budget_s: float,
) -> dict:
    """Every efficiency number of one arm, as a JSON-ready dict."""
    policy = build_policy(arm, width_overrides, "cpu")
    trainable = [p for p in policy.parameters() if p.requires_grad]
    flops, flops_by_module = count_flops(chunk_fn(policy, "cpu"), by_module=True)
    result = {
        "arm": arm.name,
        "params": sum(p.numel() for p in trainable),
        "weights_mb": sum(p.numel() * p.element_size() for p in trainable) / 2**20,
        "flops_per_chunk": flops,
        "flops_by_module": flops_by_module,
        "backbone_flops_per_chunk": backbone_flops(flops_by_module),
        # KAN-We-Flow keeps its acting settings in the `inference` group, LeRobot's policies at the top.
        "network_evaluations_per_chunk": getattr(
            getattr(policy.config, "inference", policy.config), "num_inference_steps", None
        )
        or getattr(policy.config, "num_train_timesteps", None),
        "latency": {},
    }
    for device in devices:
        policy.to(device)
        fn = chunk_fn(policy, device)
        if device.startswith("cuda"):
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()
            fn()
            result["cuda_peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
        result["latency"][device] = timed_latency(fn, calls, warmup, budget_s)
    del policy, trainable
    gc.collect()
    return result


def efficiency_table(
    arms: list[Arm],
    width_overrides: dict | None,
    calls: int,
    warmup: int,
    budget_s: float,
    progress=None,
) -> dict:
    """{"devices": [...], "threads": n, "arms": {name: measure_arm(...)}} for every arm."""
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    # CPU timings are only as good as the machine is idle: keep the load next to them.
    load_before = os.getloadavg()[0]
    rows = {}
    for arm in arms:
        rows[arm.name] = measure_arm(arm, width_overrides, devices, calls, warmup, budget_s)
        if progress is not None:
            progress(arm.name)
    return {
        "devices": devices,
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "load_average_1min": [load_before, os.getloadavg()[0]],
        "arms": rows,
    }
