"""CPU speed of the KAN-We-Flow network: `python -m lerobot_kanweflow.benchmark.speed`.

Prints, for a Meta-World input (1024-point xyz cloud, 9-d state, 4-d action, horizon 4, 2 obs steps):
- parameter counts of the policy (encoders + RWKV-KAN UNet) and of the DP3 ConditionalUnet1D control;
- one-step chunk latency at batch 1 (encoders + one network evaluation, warm, median and spread);
- the memory-bandwidth floor: a float32 matrix-vector product over as many bytes as the weights,
  measured in the same run, since a batch-1 forward pass has to read every weight once;
- a full training step (encoders, CFM + ACR loss with the EMA target's forward, backward, the
  policy's fused AdamW, EMA update) at batch 128 and 32: seconds per step and samples per second;
- what bounds those figures: the number of tensor ops of a batch-1 forward pass times the measured
  cost of one tiny op (per-op overhead), and the FLOPs of a training step over the measured float32
  matrix-product rate of this CPU;
and the project's targets next to the numbers. The functions are importable for other benchmarks.
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from lerobot_kanweflow.configuration_kanweflow import KANWeFlowConfig
from lerobot_kanweflow.model.conditional_unet1d import ConditionalUnet1D
from lerobot_kanweflow.model.ema import update_ema_
from lerobot_kanweflow.model.flow_matching import ConsistencyFlowMatching
from lerobot_kanweflow.model.observation_encoder import POINTCLOUD_KEY, STATE_KEY, ObservationEncoder
from lerobot_kanweflow.model.rwkv_kan_unet import RWKVKANUNet

# Meta-World setting of the paper (Section IV-C) with DP3's encoders.
ACTION_DIM, STATE_DIM, NUM_POINTS, N_OBS, HORIZON = 4, 9, 1024, 2, 4
ACR_WINDOW = (N_OBS - 1, N_OBS - 1 + 3)
# Reference point for the training target: LeRobot's diffusion policy on this 2-core CPU (REFERENCE.md).
DIFFUSION_SAMPLES_PER_S = 1.6


@dataclass
class Timing:
    """Wall-clock statistics of repeated calls, in milliseconds, plus the process CPU time per call.

    `cpu_median_ms` counts every thread of this process. On an idle machine it is about
    `threads * median_ms`; much less means other processes took the cores and the wall-clock
    figures are inflated (on a shared 2-core machine, compare `cpu_median_ms` between runs).
    """

    median_ms: float
    p10_ms: float
    p90_ms: float
    min_ms: float
    repeats: int
    cpu_median_ms: float

    @property
    def core_share(self) -> float:
        """CPU time / (wall time * threads): ~1 when the cores were ours, low when they were shared."""
        return self.cpu_median_ms / max(self.median_ms * torch.get_num_threads(), 1e-9)

    def __str__(self) -> str:
        return (
            f"median {self.median_ms:8.2f} ms  (p10 {self.p10_ms:.2f}, p90 {self.p90_ms:.2f}, "
            f"min {self.min_ms:.2f}; {self.repeats} calls; cpu {self.cpu_median_ms:.2f} ms, "
            f"core share {self.core_share:.2f})"
        )


def measure_latency(fn: Callable[[], object], repeats: int = 50, warmup: int = 5) -> Timing:
    """Call `fn` `warmup` times untimed, then `repeats` times timed one by one."""
    for _ in range(warmup):
        fn()
    samples, cpu_samples = [], []
    for _ in range(repeats):
        start, cpu_start = time.perf_counter(), time.process_time()
        fn()
        samples.append((time.perf_counter() - start) * 1e3)
        cpu_samples.append((time.process_time() - cpu_start) * 1e3)
    samples.sort()
    deciles = statistics.quantiles(samples, n=10, method="inclusive") if len(samples) > 1 else samples * 9
    return Timing(
        statistics.median(samples), deciles[0], deciles[-1], samples[0], repeats, statistics.median(cpu_samples)
    )


def count_parameters(*modules: nn.Module) -> int:
    return sum(p.numel() for module in modules for p in module.parameters())


def weight_read_floor(num_bytes: int, repeats: int = 50) -> Timing:
    """Latency of a float32 (rows x 4096) matrix-vector product over `num_bytes` of matrix."""
    columns = 4096
    rows = max(1, num_bytes // (4 * columns))
    matrix = torch.randn(rows, columns)
    vector = torch.randn(columns)
    return measure_latency(lambda: torch.mv(matrix, vector), repeats)


def metaworld_encoder() -> ObservationEncoder:
    return ObservationEncoder(state_dim=STATE_DIM, pointcloud_shape=(NUM_POINTS, 3), image_shapes={})


def build_network(backbone: str, global_cond_dim: int) -> nn.Module:
    """"rwkv_kan": the default KAN-We-Flow UNet; "unet": the 255M DP3 ConditionalUnet1D."""
    if backbone == "rwkv_kan":
        return RWKVKANUNet(action_dim=ACTION_DIM, global_cond_dim=global_cond_dim)
    if backbone == "unet":
        return ConditionalUnet1D(action_dim=ACTION_DIM, global_cond_dim=global_cond_dim)
    raise ValueError(f"backbone: expected 'rwkv_kan' or 'unet', got {backbone!r}")


def random_batch(batch_size: int) -> tuple[dict[str, Tensor], Tensor]:
    observations = {
        STATE_KEY: torch.rand(batch_size, N_OBS, STATE_DIM) * 2 - 1,
        POINTCLOUD_KEY: torch.rand(batch_size, N_OBS, NUM_POINTS, 3) * 2 - 1,
    }
    actions = torch.rand(batch_size, HORIZON, ACTION_DIM) * 2 - 1
    return observations, actions


def one_step_inference(encoder: nn.Module, network: nn.Module, objective: ConsistencyFlowMatching, batch_size: int = 1):
    """A closure that encodes a fixed observation and decodes one chunk with one network evaluation."""
    observations, _ = random_batch(batch_size)
    noise = torch.randn(batch_size, HORIZON, ACTION_DIM)

    @torch.no_grad()
    def act() -> Tensor:
        condition = encoder(observations)
        return objective.sample(lambda a, t: network(a, t, condition), noise, num_steps=1)

    return act


def training_step(encoder: nn.Module, network: nn.Module, objective: ConsistencyFlowMatching, batch_size: int):
    """A closure running one full optimisation step (loss with the EMA target, backward, AdamW, EMA)."""
    online = nn.ModuleDict({"encoder": encoder, "network": network}).train()
    target = copy.deepcopy(online).requires_grad_(False).eval()
    optimizer = KANWeFlowConfig().get_optimizer_preset().build(online.parameters())  # the policy's fused AdamW
    observations, actions = random_batch(batch_size)

    def step() -> float:
        condition = online["encoder"](observations)
        with torch.no_grad():
            target_condition = target["encoder"](observations)
        loss, _ = objective.loss(
            lambda a, t: online["network"](a, t, condition),
            lambda a, t: target["network"](a, t, target_condition),
            actions,
            acr_window=ACR_WINDOW,
        )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        update_ema_(target, online, 0.95)
        return loss.item()

    return step


class _OpCounter(TorchDispatchMode):
    """Counts the ATen ops dispatched inside the `with` block (views and in-place ops included)."""

    def __init__(self):
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.count += 1
        return func(*args, **(kwargs or {}))


def count_ops(fn: Callable[[], object]) -> int:
    """ATen ops of one call of `fn`."""
    with _OpCounter() as counter:
        fn()
    return counter.count


def tiny_op_cost(repeats: int = 2000) -> Timing:
    """Latency of one elementwise op on 1024 floats: the per-op overhead of eager PyTorch here."""
    x = torch.randn(1024)
    return measure_latency(lambda: x + x, repeats, warmup=100)


def matmul_gflops(size: int = 1024, repeats: int = 20) -> float:
    """float32 rate of a large square matrix product, in GFLOP/s: what the compute-bound parts can reach."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    timing = measure_latency(lambda: a @ b, repeats)
    return 2 * size**3 / (timing.min_ms / 1e3) / 1e9


def count_flops(fn: Callable[[], object], by_module: bool = False):
    """FLOPs (2 per multiply-add, `torch.utils.flop_counter`) of one call of `fn`.

    With `by_module`, also {top-level module class: FLOPs}.
    """
    with FlopCounterMode(display=False) as counter:
        fn()
    if not by_module:
        return counter.get_total_flops()
    modules = {
        name: sum(ops.values())
        for name, ops in counter.get_flop_counts().items()
        if "." not in name and name != "Global"
    }
    return counter.get_total_flops(), modules


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (the project machine has 2 cores)")
    parser.add_argument("--repeats", type=int, default=50, help="timed calls per latency figure")
    parser.add_argument("--train-steps", type=int, default=5, help="timed training steps per batch size")
    parser.add_argument("--unet-repeats", type=int, default=10, help="timed calls for the 255M UNet")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    objective = ConsistencyFlowMatching()

    encoder = metaworld_encoder().eval()
    global_cond_dim = N_OBS * encoder.feature_dim
    ours = build_network("rwkv_kan", global_cond_dim).eval()
    n_ours = count_parameters(encoder, ours)
    load = ", ".join(f"{value:.1f}" for value in os.getloadavg())
    # Other processes on the same cores inflate every figure below; the load average says how much.
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} CPUs, load average {load}")
    print(f"KAN-We-Flow policy parameters: {n_ours / 1e6:.2f}M (encoders {count_parameters(encoder) / 1e6:.3f}M)")

    latency = measure_latency(one_step_inference(encoder, ours, objective), args.repeats)
    floor = weight_read_floor(4 * n_ours, args.repeats)
    print(f"one-step chunk latency, batch 1:        {latency}")
    print(f"weight-read floor ({4 * n_ours / 1e6:.0f} MB matvec):    {floor}")

    unet = build_network("unet", global_cond_dim).eval()
    n_unet = count_parameters(encoder, unet)
    unet_latency = measure_latency(one_step_inference(encoder, unet, objective), args.unet_repeats, warmup=2)
    print(f"DP3 ConditionalUnet1D parameters: {n_unet / 1e6:.2f}M")
    print(f"DP3 UNet one-step latency, batch 1:     {unet_latency}")
    del unet

    throughput, step_flops = {}, {}
    for batch_size in (128, 32):
        step = training_step(metaworld_encoder(), build_network("rwkv_kan", global_cond_dim), objective, batch_size)
        timing = measure_latency(step, args.train_steps, warmup=2)
        throughput[batch_size] = batch_size / (timing.median_ms / 1e3)
        step_flops[batch_size] = count_flops(step)
        print(f"training step, batch {batch_size:3d}: {timing}  -> {throughput[batch_size]:.1f} samples/s")

    # What bounds the figures above on this machine.
    ops = count_ops(one_step_inference(encoder, ours, objective))
    op_cost = tiny_op_cost()
    gflops = matmul_gflops()
    print("bounds:")
    print(
        f"  batch-1 chunk: {ops} tensor ops x {op_cost.median_ms * 1e3:.1f} us per tiny op = "
        f"{ops * op_cost.median_ms:.1f} ms of per-op overhead, plus the {floor.median_ms:.1f} ms weight read"
    )
    for batch_size, flops in step_flops.items():
        print(
            f"  training step, batch {batch_size:3d}: {flops / 1e9:.1f} GFLOP / {gflops:.0f} GFLOP/s (1024^3 float32 "
            f"matmul) = {flops / gflops / 1e6:.0f} ms if every op ran at matmul speed"
        )

    # The floor's matrix-vector product runs on one thread, so only the latency's share says anything.
    if latency.core_share < 0.7:
        print(
            "note: core share < 0.7, other processes used the cores; wall-clock figures are inflated. "
            "With OpenMP's default busy-waiting a contended 2-thread run can be 4-5x slower than one thread; "
            "rerun with OMP_WAIT_POLICY=PASSIVE (set before Python starts) or --threads 1."
        )
    print("targets:")
    ratio_floor = latency.median_ms / floor.median_ms
    speedup = unet_latency.median_ms / latency.median_ms
    gain = throughput[32] / DIFFUSION_SAMPLES_PER_S
    print(f"  latency / weight-read floor = {ratio_floor:.2f} (target <= 3): {'met' if ratio_floor <= 3 else 'MISSED'}")
    print(f"  DP3 UNet / ours one-step    = {speedup:.1f}x (target >= 5): {'met' if speedup >= 5 else 'MISSED'}")
    print(
        f"  training at batch 32        = {throughput[32]:.1f} samples/s = {gain:.0f}x LeRobot diffusion's "
        f"{DIFFUSION_SAMPLES_PER_S} (target >= 50x): {'met' if gain >= 50 else 'MISSED'}"
    )


if __name__ == "__main__":
    main()
