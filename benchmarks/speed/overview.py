"""Speed of the KAN-We-Flow policy, every figure from one run (docs/speed.md):

    python -m benchmarks.speed                  # this CPU, paper-size model
    python -m benchmarks.speed --device=cuda    # a GPU
    python -m benchmarks.speed --quick          # tiny sizes: checks the plumbing

Input: Meta-World's (1024-point xyz cloud, 9-d state, 4-d action, horizon 4, 2 observation steps).

1. Acting, one chunk at batch 1 (`KANWeFlowModel.sample_chunk`: encoders, one network evaluation,
   Euler step, clip) through every backend side by side: eager PyTorch; `torch.compile` (on CUDA
   with CUDA graphs, mode "reduce-overhead"), with its compile time; ONNX Runtime on the file
   `kanweflow-export` writes, at several thread counts, and on its CUDA provider when installed; the
   int8-weight export with its largest |action change| against eager. Next to them the weight-read
   floor (a matrix-vector product over as many bytes as the weights, which a batch-1 pass must read)
   and the ratio of the fastest backend to it. The DP3 ConditionalUnet1D control, eager.
2. Training: samples/s of the policy's update step (forward with the EMA target, backward, gradient
   clipping, fused AdamW, EMA update: what `lerobot-train` times as `updt_s`) at batch 128 and 32,
   with peak memory; LeRobot's Diffusion Policy (the benchmark's `diffusion` arm) at batch 32.
3. Data: samples/s of LeRobot's own loader in one process for a 1024-point dataset (map-style and
   `--dataset.streaming=true`), and a short `lerobot-train` run's update and data times, i.e.
   end-to-end samples/s against the model-only step.
4. What bounds the CPU figures: op count x per-op cost, FLOPs / matmul rate.

`--json PATH` writes every figure (with the machine, load average and git commit).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import resource
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import Tensor, nn
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from ..arms import ARMS, arm_overrides, override_flags
from ..figures import source_revision, write_figures
from ..widths import QUICK_WIDTHS

NUM_POINTS = 1024
SECTIONS = ("act", "unet", "train", "diffusion", "data", "bounds")
FEATURE_SHAPES = {
    "observation.state": (9,),
    "observation.pointcloud": (NUM_POINTS, 3),
    "observation.image": (3, 84, 84),
}


@dataclass
class Timing:
    """Wall-clock statistics of repeated calls, in milliseconds, plus the process CPU time per call.

    `cpu_median_ms` counts every thread of this process. On an idle machine it is about
    `threads * median_ms`; much less means other processes took the cores and the wall-clock
    figures are inflated (on shared cores, compare `cpu_median_ms` between runs).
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

    def as_dict(self) -> dict:
        return {**asdict(self), "core_share": self.core_share}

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
        statistics.median(samples),
        deciles[0],
        deciles[-1],
        samples[0],
        repeats,
        statistics.median(cpu_samples),
    )


def count_parameters(*modules: nn.Module) -> int:
    return sum(p.numel() for module in modules for p in module.parameters())


def weight_read_floor(num_bytes: int, repeats: int = 50, device: str = "cpu") -> Timing:
    """Latency of a float32 (rows x 4096) matrix-vector product over `num_bytes` of matrix."""
    columns = 4096
    rows = max(1, num_bytes // (4 * columns))
    matrix = torch.randn(rows, columns, device=device)
    vector = torch.randn(columns, device=device)
    return measure_latency(_synchronised(lambda: torch.mv(matrix, vector), device), repeats)


def _synchronised(fn: Callable[[], object], device: str) -> Callable[[], object]:
    """`fn`, waiting for the GPU to finish on CUDA, so that wall-clock timings are real."""
    if not device.startswith("cuda"):
        return fn

    def synchronised():
        out = fn()
        torch.cuda.synchronize()
        return out

    return synchronised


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


# --- Policies and batches.
def build_policy(arm_name: str, device: str, quick: bool):
    """The benchmark arm's LeRobot policy with Meta-World features (paper widths unless `quick`)."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.factory import get_policy_class, make_policy_config

    import lerobot_kanweflow  # noqa: F401  (registers `kanweflow` with LeRobot's policy factory)

    arm = ARMS[arm_name]
    features = {
        key: PolicyFeature(
            FeatureType.VISUAL if key == "observation.image" else FeatureType.STATE, FEATURE_SHAPES[key]
        )
        for key in arm.inputs
    }
    config = make_policy_config(
        arm.policy_type,
        input_features=features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        device=device,
        **arm_overrides(arm, QUICK_WIDTHS if quick else {}),
    )
    return get_policy_class(arm.policy_type)(config).to(device)


def random_batch(policy, batch_size: int, device: str, seed: int = 0) -> dict[str, Tensor]:
    """Normalised observations (B, n_obs, ...) in [-1, 1], actions (B, horizon, A) and `action_is_pad`."""
    generator = torch.Generator().manual_seed(seed)
    config = policy.config
    batch = {
        key: torch.rand(batch_size, config.n_obs_steps, *ft.shape, generator=generator) * 2 - 1
        for key, ft in config.input_features.items()
    }
    batch["action"] = (
        torch.rand(batch_size, config.horizon, config.action_feature.shape[0], generator=generator) * 2 - 1
    )
    batch["action_is_pad"] = torch.zeros(batch_size, config.horizon, dtype=torch.bool)
    return {key: value.to(device) for key, value in batch.items()}


def act_inputs(policy, batch_size: int, device: str, seed: int = 0) -> tuple[dict[str, Tensor], Tensor]:
    """Observations in the policy's key order and the flow's start noise, as the act path takes them."""
    batch = random_batch(policy, batch_size, device, seed)
    observations = {key: batch[key] for key in policy.observation_keys}
    noise = torch.randn(batch["action"].shape, generator=torch.Generator().manual_seed(seed + 1)).to(device)
    return observations, noise


def eager_chunk_fn(policy) -> Callable[[dict[str, Tensor], Tensor], Tensor]:
    config = policy.config

    def chunk(observations, noise):
        return policy.model.sample_chunk(
            observations,
            noise,
            policy.objective,
            config.inference.num_inference_steps,
            config.inference.clip_actions,
        )

    return chunk


# --- 1. Acting.
def act_figures(policy, device: str, args) -> dict:
    """Batch-1 chunk latency of every backend, the floor, and the int8 export's accuracy."""
    observations, noise = act_inputs(policy, 1, device)
    eager = eager_chunk_fn(policy)
    results: dict = {"backends": {}}

    def record(name: str, fn: Callable[[], Tensor], setup_s: float | None = None, **extra) -> None:
        with torch.inference_mode():
            timing = measure_latency(_synchronised(fn, device), args.repeats)
        results["backends"][name] = {**timing.as_dict(), "setup_s": setup_s, **extra}
        setup = f", setup {setup_s:.1f} s" if setup_s is not None else ""
        print(f"  {name:28s} {timing}{setup}", flush=True)

    print(f"one chunk at batch 1 ({device}):")
    record("eager", lambda: eager(observations, noise))
    reference = eager(observations, noise)

    if not args.no_compile:
        try:
            from lerobot_kanweflow.export.act_graph import ActGraph

            # The exported graph's module (one Dynamo graph, no graph breaks); on CUDA with CUDA graphs.
            mode = "reduce-overhead" if device.startswith("cuda") else None
            graph = ActGraph(policy).to(device).eval()
            compiled = torch.compile(
                graph, mode=mode, backend=args.compile_backend, fullgraph=True, dynamic=False
            )
            # The graph's last input is the flow's start time: time_eps, a chunk from pure noise.
            start_time = torch.full((noise.shape[0],), policy.config.time_eps, device=device)
            inputs = (*observations.values(), noise, start_time)
            start = time.perf_counter()
            with torch.inference_mode():
                for _ in range(3):  # the first calls compile (and record the CUDA graph)
                    compiled(*inputs)
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            setup_s = time.perf_counter() - start
            with torch.inference_mode():
                difference = (compiled(*inputs) - reference).abs().max().item()
            record(
                f"torch.compile ({args.compile_backend}{', cudagraphs' if mode else ''})",
                lambda: compiled(*inputs),
                setup_s,
                max_abs_action_difference=difference,
            )
        except Exception as error:  # a compiler toolchain problem must not cost the other figures
            results["compile_error"] = f"{type(error).__name__}: {error}"[:500]
            print(f"  torch.compile failed: {results['compile_error']}")

    if not args.no_onnx:
        results.update(onnx_figures(policy, device, observations, noise, reference, record, args))

    floor = weight_read_floor(4 * count_parameters(policy.model), args.repeats, device)
    results["weight_read_floor"] = floor.as_dict()
    results["weight_bytes"] = 4 * count_parameters(policy.model)
    print(f"  {'weight-read floor':28s} {floor}  ({results['weight_bytes'] / 1e6:.0f} MB matvec)")
    backends = results["backends"]
    # Float32 backends compute the eager chunk (to rounding); the int8 one is an approximation of it.
    exact = [name for name, row in backends.items() if row.get("max_abs_action_difference", 0.0) < 1e-4]
    for key, names in (("fastest", exact), ("fastest_any_precision", list(backends))):
        fastest = min(names, key=lambda name: backends[name]["median_ms"])
        ratio = backends[fastest]["median_ms"] / floor.median_ms
        results[key] = {"backend": fastest, "ratio_to_floor": ratio}
        label = "fastest float32" if key == "fastest" else "fastest, reduced precision allowed"
        print(f"  {label}: {fastest}, {ratio:.2f}x the weight-read floor (target <= 2)")
    return results


def onnx_figures(policy, device, observations, noise, reference, record, args) -> dict:
    """Export, then time ONNX Runtime sessions (threads; CUDA provider when there is one; int8)."""
    import onnxruntime as ort

    from lerobot_kanweflow.export.onnx_export import export_onnx, quantize_onnx
    from lerobot_kanweflow.export.onnx_runtime import OnnxRuntimeChunk

    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        path = export_onnx(policy, Path(tmp) / "model.onnx")
        out["onnx_export_s"] = time.perf_counter() - start
        out["onnx_file_mb"] = path.stat().st_size / 1e6
        print(f"  (kanweflow-export: {out['onnx_export_s']:.1f} s, {out['onnx_file_mb']:.0f} MB)")
        variants = [(f"onnxruntime cpu, {n} threads", n, "cpu", False) for n in args.onnx_threads]
        if max(args.onnx_threads) > 1:  # idle threads spin: faster on idle cores, much slower on shared ones
            variants.append(
                (
                    f"onnxruntime cpu, {max(args.onnx_threads)} threads, spinning",
                    max(args.onnx_threads),
                    "cpu",
                    True,
                )
            )
        if device.startswith("cuda") and "CUDAExecutionProvider" in ort.get_available_providers():
            variants.append(("onnxruntime cuda", None, "cuda", False))
        for name, threads, provider_device, spinning in variants:
            start = time.perf_counter()
            runtime = OnnxRuntimeChunk(path, threads=threads, device=provider_device, spinning=spinning)
            setup_s = time.perf_counter() - start
            difference = (runtime(observations, noise) - reference).abs().max().item()
            record(
                name,
                lambda runtime=runtime: runtime(observations, noise),
                setup_s,
                max_abs_action_difference=difference,
            )
        if args.onnx_profile:
            out["onnx_profile"] = onnx_op_profile(path, observations, noise, threads=max(args.onnx_threads))
        quantized = quantize_onnx(path, Path(tmp) / "model.int8.onnx")
        out["onnx_int8_file_mb"] = quantized.stat().st_size / 1e6
        runtime = OnnxRuntimeChunk(quantized, threads=args.onnx_threads[-1])
        # Accuracy of the int8 weights: largest action change over a set of observations (batch 32).
        many_observations, many_noise = act_inputs(policy, 32, device, seed=5)
        with torch.inference_mode():
            exact = eager_chunk_fn(policy)(many_observations, many_noise)
        change = (runtime(many_observations, many_noise) - exact).abs()
        record(
            f"onnxruntime int8, {args.onnx_threads[-1]} threads",
            lambda: runtime(observations, noise),
            max_abs_action_difference=change.max().item(),
            mean_abs_action_difference=change.mean().item(),
        )
        print(
            f"    int8: max |action change| {change.max().item():.4f} (mean {change.mean().item():.4f}) "
            "in normalised units [-1, 1], over 32 observations"
        )
    return out


def onnx_op_profile(path: Path, observations, noise, threads: int, calls: int = 30) -> dict:
    """ONNX Runtime's own per-node profiler: kernel time per call by op type (with the node count).

    The profiler adds a fixed cost per node, so the small ops' shares are inflated; the ranking holds.
    """
    from lerobot_kanweflow.export.onnx_runtime import OnnxRuntimeChunk

    with tempfile.TemporaryDirectory() as tmp:
        runtime = OnnxRuntimeChunk(path, threads=threads, profile_prefix=str(Path(tmp) / "profile"))
        for _ in range(calls):
            runtime(observations, noise)
        events = json.loads(Path(runtime.session.end_profiling()).read_text())
    per_op: dict[str, float] = {}
    nodes: dict[str, set] = {}
    for event in events:
        if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
            op = event["args"]["op_name"]
            per_op[op] = per_op.get(op, 0.0) + event["dur"] / calls
            nodes.setdefault(op, set()).add(event["name"])
    total = sum(per_op.values())
    rows = {
        op: {"us_per_call": us, "nodes": len(nodes[op]), "share": us / total} for op, us in per_op.items()
    }
    print(
        f"    ONNX Runtime profile ({threads} threads, {sum(len(n) for n in nodes.values())} nodes, "
        f"kernel time {total / 1e3:.1f} ms per call with profiling on):"
    )
    for op, row in sorted(rows.items(), key=lambda item: -item[1]["us_per_call"])[:10]:
        print(
            f"      {op:22s} {row['us_per_call'] / 1e3:6.2f} ms  {100 * row['share']:4.1f}%  {row['nodes']:4d} nodes"
        )
    return rows


def unet_figures(device: str, args) -> dict:
    policy = build_policy("flowpolicy", device, args.quick).eval()
    observations, noise = act_inputs(policy, 1, device)
    eager = eager_chunk_fn(policy)
    with torch.inference_mode():
        timing = measure_latency(
            _synchronised(lambda: eager(observations, noise), device), args.unet_repeats, warmup=2
        )
    print(f"DP3 ConditionalUnet1D ({count_parameters(policy.model) / 1e6:.1f}M), batch 1, eager: {timing}")
    return {"params": count_parameters(policy.model), "latency": timing.as_dict()}


# --- 2. Training.
def update_step(policy, batch_size: int, device: str) -> Callable[[], float]:
    """One `lerobot-train` update: forward, backward, gradient clipping, the policy's optimizer, `update()`."""
    policy.train()
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    grad_clip = policy.config.get_optimizer_preset().grad_clip_norm
    batch = random_batch(policy, batch_size, device)

    def step() -> float:
        loss, _ = policy.forward(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), grad_clip)
        optimizer.step()
        if hasattr(policy, "update"):
            policy.update()
        return loss.item()  # synchronises on CUDA

    return step


def peak_memory_mb(device: str) -> float:
    """CUDA: peak allocated bytes; CPU: the process's peak resident set size (all it ever held)."""
    if device.startswith("cuda"):
        return torch.cuda.max_memory_allocated() / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10


def train_figures(arm_name: str, batch_sizes: tuple[int, ...], device: str, args) -> dict:
    out = {}
    for batch_size in batch_sizes:
        policy = build_policy(arm_name, device, args.quick)
        step = update_step(policy, batch_size, device)
        if device.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats()
        timing = measure_latency(step, args.train_steps, warmup=2)
        rate = batch_size / (timing.median_ms / 1e3)
        out[batch_size] = {
            **timing.as_dict(),
            "samples_per_s": rate,
            "peak_memory_mb": peak_memory_mb(device),
        }
        print(
            f"  {arm_name} update step, batch {batch_size:3d}: {timing} -> {rate:.1f} samples/s, "
            f"peak memory {out[batch_size]['peak_memory_mb']:.0f} MB"
        )
        del policy, step
        gc.collect()
    return out


# --- 3. Data.
def data_figures(device: str, args) -> dict:
    """Loader samples/s per process (map-style and streaming) and a short lerobot-train run."""
    from tests.synthetic_dataset import write_synthetic_dataset

    from . import data_path
    from .train_run import train_run

    config = build_policy("kanweflow", "cpu", quick=True).config  # only its delta indices matter here
    episodes, length = (2, 20) if args.quick else (10, 100)
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = write_synthetic_dataset(
            Path(tmp) / "clouds", num_episodes=episodes, episode_length=length, num_points=NUM_POINTS
        )
        out["dataset"] = {"episodes": episodes, "frames": episodes * length, "points": NUM_POINTS}
        for streaming in (False, True):
            # Streaming in LeRobot 0.6.1 shards over min(files, num_workers): 0 workers would serve nothing.
            dataset = data_path.training_dataset(
                root, config, streaming=streaming, num_workers=1 if streaming else 0
            )
            loader = data_path.training_loader(dataset, 32, num_workers=0)
            batches = episodes * length // 32 if streaming else (2 if args.quick else 8)
            rate = data_path.loader_throughput(loader, batches)
            name = "streaming" if streaming else "map_style"
            out[f"loader_{name}_samples_per_s"] = rate
            print(
                f"  LeRobot loader, {name}, 1 process: {rate:.0f} samples/s ({NUM_POINTS}-point clouds, batch 32)"
            )
        if not args.no_lerobot_train:
            batch_size = args.e2e_batch or (128 if device.startswith("cuda") else 32)
            flags = override_flags(QUICK_WIDTHS["rwkv_kan"] if args.quick else {})
            for streaming, workers in ((False, args.e2e_workers), (True, max(1, args.e2e_workers))):
                run = train_run(
                    root,
                    Path(tmp) / f"train_{streaming}",
                    flags,
                    batch_size,
                    args.e2e_steps,
                    log_freq=max(1, args.e2e_steps // 2),
                    num_workers=workers,
                    streaming=streaming,
                    device=device,
                    timeout_s=900,
                )
                name = f"lerobot_train_{'streaming' if streaming else 'map_style'}_{workers}_workers"
                ratio = run["samples_per_s"] * run["update_s"] / batch_size
                out[name] = {**run, "batch_size": batch_size, "end_to_end_over_model_only": ratio}
                print(
                    f"  lerobot-train, batch {batch_size}, {'streaming' if streaming else 'map-style'}, {workers} workers: "
                    f"updt_s {run['update_s']:.3f}, data_s {run['data_s']:.3f} -> {run['samples_per_s']:.1f} samples/s "
                    f"(wall clock) = {100 * ratio:.0f}% of its updt_s's rate"
                )
    return out


def machine_description(device: str) -> dict:
    info = {
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "cpu": platform.processor() or platform.machine(),
        "load_average": os.getloadavg(),
    }
    try:
        with open("/proc/cpuinfo") as handle:
            info["cpu"] = next(
                line.split(":", 1)[1].strip() for line in handle if line.startswith("model name")
            )
    except (OSError, StopIteration):
        pass
    if device.startswith("cuda"):
        info["gpu"] = torch.cuda.get_device_name(device)
    revision = source_revision()
    if revision["commit"] is not None:
        info["git_commit"] = revision["commit"] + (" (dirty)" if revision["dirty"] else "")
    return info


def parse_args(argv: list[str] | None):
    parser = argparse.ArgumentParser(prog="python -m benchmarks.speed", description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    parser.add_argument(
        "--quick", action="store_true", help="tiny widths, few calls: a check that everything runs"
    )
    parser.add_argument("--sections", default=",".join(SECTIONS), help=f"comma list of {SECTIONS}")
    parser.add_argument("--json", type=Path, default=None, help="write every figure here")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--repeats", type=int, default=50, help="timed calls per latency figure")
    parser.add_argument("--unet-repeats", type=int, default=10, help="timed calls for the 255M DP3 UNet")
    parser.add_argument("--train-steps", type=int, default=5, help="timed update steps per batch size")
    parser.add_argument("--onnx-threads", default=None, help="comma list of ONNX Runtime thread counts")
    parser.add_argument("--compile-backend", default="inductor", help="torch.compile backend")
    parser.add_argument("--no-compile", action="store_true")
    parser.add_argument("--no-onnx", action="store_true")
    parser.add_argument(
        "--onnx-profile", action="store_true", help="print ONNX Runtime's per-op-type kernel times"
    )
    parser.add_argument(
        "--no-lerobot-train", action="store_true", help="skip the end-to-end lerobot-train runs"
    )
    parser.add_argument(
        "--e2e-batch", type=int, default=None, help="lerobot-train batch (default 128 on CUDA, 32 on CPU)"
    )
    parser.add_argument(
        "--e2e-steps", type=int, default=10, help="lerobot-train steps (the last half is timed)"
    )
    parser.add_argument(
        "--e2e-workers",
        type=int,
        default=None,
        help="lerobot-train --num_workers (default 0 on CPU, 4 on CUDA)",
    )
    args = parser.parse_args(argv)
    args.sections = [s for s in args.sections.split(",") if s]
    unknown = sorted(set(args.sections) - set(SECTIONS))
    if unknown:
        parser.error(f"--sections: unknown {unknown}; expected a comma list of {SECTIONS}")
    cores = os.cpu_count() or 1
    args.onnx_threads = (
        [int(n) for n in args.onnx_threads.split(",")]
        if args.onnx_threads
        else sorted({1, min(2, cores), cores})
    )
    if args.e2e_workers is None:
        args.e2e_workers = 4 if args.device.startswith("cuda") else 0
    if args.quick:
        args.repeats, args.unet_repeats, args.train_steps = min(args.repeats, 5), min(args.unet_repeats, 2), 2
        args.e2e_steps = min(args.e2e_steps, 4)
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = args.device
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("--device=cuda: no CUDA device is visible to torch.")
    torch.manual_seed(0)
    figures: dict = {"machine": machine_description(device), "device": device, "quick": args.quick}
    machine = figures["machine"]
    # Other processes on the same cores inflate every figure below; the load average says how much.
    print(
        f"{machine.get('gpu', machine['cpu'])}; torch {machine['torch']}, {machine['threads']} threads, "
        f"{machine['cpu_count']} CPUs, load average {', '.join(f'{x:.1f}' for x in machine['load_average'])}, "
        f"commit {machine.get('git_commit', '?')}"
    )
    policy = build_policy("kanweflow", device, args.quick).eval()
    figures["params"] = count_parameters(policy.model)
    print(
        f"KAN-We-Flow policy parameters: {figures['params'] / 1e6:.2f}M "
        f"(encoders {count_parameters(policy.model.observation_encoder) / 1e6:.3f}M)"
    )

    if "act" in args.sections:
        figures["act"] = act_figures(policy, device, args)
    if "unet" in args.sections:
        figures["dp3_unet"] = unet_figures(device, args)
    if "train" in args.sections:
        print("training (model only):")
        figures["train"] = train_figures("kanweflow", (8,) if args.quick else (128, 32), device, args)
    if "diffusion" in args.sections:
        # LeRobot's Diffusion Policy as the benchmark trains it: the reference for training speed.
        figures["diffusion_train"] = train_figures("diffusion", (8,) if args.quick else (32,), device, args)
    if "train" in figures and "diffusion_train" in figures:
        ours, theirs = (
            figures[key][min(figures[key])]["samples_per_s"] for key in ("train", "diffusion_train")
        )
        figures["train_over_diffusion"] = ours / theirs
        print(
            f"  KAN-We-Flow / LeRobot Diffusion Policy training samples/s at batch {min(figures['train'])}: "
            f"{ours / theirs:.1f}x"
        )
    if "data" in args.sections:
        print("data path:")
        figures["data"] = data_figures(device, args)
    if "bounds" in args.sections and not device.startswith("cuda"):
        figures["bounds"] = bounds(policy, figures)

    write_figures(figures, args.json)
    if args.json is not None:
        print(f"wrote {args.json}")
    return figures


def bounds(policy, figures: dict) -> dict:
    """What bounds the CPU figures: per-op overhead of eager PyTorch and the matmul rate."""
    observations, noise = act_inputs(policy, 1, "cpu")
    eager = eager_chunk_fn(policy)
    with torch.inference_mode():
        ops = count_ops(lambda: eager(observations, noise))
    op_cost = tiny_op_cost()
    gflops = matmul_gflops()
    out = {"act_ops": ops, "tiny_op_us": op_cost.median_ms * 1e3, "matmul_gflops": gflops}
    print("bounds:")
    print(
        f"  batch-1 chunk, eager: {ops} tensor ops x {op_cost.median_ms * 1e3:.1f} us per tiny op = "
        f"{ops * op_cost.median_ms:.1f} ms of per-op overhead"
    )
    for batch_size, row in figures.get("train", {}).items():
        step = update_step(build_policy("kanweflow", "cpu", figures["quick"]), batch_size, "cpu")
        flops = count_flops(step)
        out[f"train_gflop_batch_{batch_size}"] = flops / 1e9
        print(
            f"  update step, batch {batch_size:3d}: {flops / 1e9:.1f} GFLOP / {gflops:.0f} GFLOP/s (1024^3 float32 "
            f"matmul) = {flops / gflops / 1e6:.0f} ms if every op ran at matmul speed (measured "
            f"{row['median_ms']:.0f} ms)"
        )
    return out


if __name__ == "__main__":
    main()
