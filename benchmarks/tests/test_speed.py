"""benchmarks.speed: its timing, op-count and loader-rate helpers on functions of known cost, and the
whole command at --quick sizes (the backends agree, the rates follow from the timings)."""

import json
import time

import numpy as np
import pytest
import torch

from benchmarks.speed import data_path, overview as speed
from benchmarks.speed.overview import count_ops, measure_latency


class FakeClock:
    """`time.perf_counter` / `time.process_time` stand-ins that only move when `sleep` is called: the
    timing helpers are checked against known durations without measuring anything."""

    def __init__(self):
        self.wall_s = 1000.0

    def perf_counter(self) -> float:
        return self.wall_s

    def process_time(self) -> float:
        return 0.0  # a sleeping process uses no CPU time

    def sleep(self, ms: float) -> None:
        self.wall_s += ms / 1e3


@pytest.fixture
def clock(monkeypatch) -> FakeClock:
    fake = FakeClock()
    monkeypatch.setattr(time, "perf_counter", fake.perf_counter)
    monkeypatch.setattr(time, "process_time", fake.process_time)
    return fake


def sleeper(clock: FakeClock, durations_ms: list[float]):
    """A function that takes the next of `durations_ms` on each call."""
    queue = list(durations_ms)
    return lambda: clock.sleep(queue.pop(0))


def test_latency_statistics_of_calls_of_known_durations(clock):
    warmup = [30.0, 30.0]
    timed = [100.0, 5.0, 1.0, 9.0, 3.0, 7.0, 2.0, 8.0, 4.0, 6.0]
    timing = measure_latency(sleeper(clock, warmup + timed), repeats=len(timed), warmup=len(warmup))
    assert timing.repeats == len(timed)
    # The reference: numpy's statistics of the durations (its default percentile is the inclusive quantile).
    expected = {
        "min_ms": min(timed),
        "p10_ms": np.percentile(timed, 10),
        "median_ms": np.median(timed),  # 5.5; the mean (14.5) or a timed warm-up call would be far off
        "p90_ms": np.percentile(timed, 90),
    }
    for name, reference in expected.items():
        assert getattr(timing, name) == pytest.approx(reference), (name, timing)
    # The CPU column is process time, not wall time.
    assert timing.cpu_median_ms == 0.0, timing


def test_op_count_of_known_expressions():
    x = torch.randn(4)
    assert count_ops(lambda: (x + x) * 2) == 2
    assert count_ops(lambda: x.view(2, 2).add_(1)) == 2  # views and in-place ops are dispatched ops too
    assert count_ops(lambda: torch.mv(torch.ones(3, 4), x)) == 2


class TimedLoader:
    """Batches of `batch_size` indices; the first takes `first_ms` of `clock` to produce (a shuffle buffer
    filling), every later one `each_ms`. `dataset` is what `loader_throughput` inspects, as on a DataLoader."""

    def __init__(self, clock: FakeClock, dataset, batch_size: int, first_ms: float, each_ms: float):
        self.clock, self.dataset, self.batch_size = clock, dataset, batch_size
        self.first_ms, self.each_ms = first_ms, each_ms

    def __iter__(self):
        for number in range(100):
            self.clock.sleep(self.first_ms if number == 0 else self.each_ms)
            yield {"index": torch.arange(self.batch_size)}


class Streaming(torch.utils.data.IterableDataset):
    def __iter__(self):
        return iter(())


def test_loader_rate_of_a_loader_with_known_batch_times(clock):
    batch, batches, first_ms, each_ms = 8, 5, 100.0, 10.0
    # Map-style: the slow first batch is the untimed warm-up; five batches of 10 ms are timed.
    rate = data_path.loader_throughput(
        TimedLoader(clock, [], batch, first_ms, each_ms), batches, warmup_batches=1
    )
    assert rate == pytest.approx(batch * batches / (batches * each_ms / 1e3))
    # Streaming: a training run waits for the buffer to fill, so by default the first batch is timed too.
    rate = data_path.loader_throughput(TimedLoader(clock, Streaming(), batch, first_ms, each_ms), batches)
    assert rate == pytest.approx(batch * batches / ((first_ms + (batches - 1) * each_ms) / 1e3))
    # Its steady state: an explicit warm-up batch leaves the buffer's filling out.
    rate = data_path.loader_throughput(
        TimedLoader(clock, Streaming(), batch, first_ms, each_ms), batches, warmup_batches=1
    )
    assert rate == pytest.approx(batch * batches / (batches * each_ms / 1e3))


def test_quick_run_reports_every_figure_and_the_backends_agree(tmp_path):
    pytest.importorskip("onnxruntime")
    out = tmp_path / "speed.json"
    speed.main(
        [
            "--quick",
            "--compile-backend=eager",
            "--onnx-threads=1",
            "--onnx-profile",
            "--no-lerobot-train",
            "--json",
            str(out),
        ]
    )
    figures = json.loads(out.read_text())
    assert {
        "machine",
        "params",
        "act",
        "dp3_unet",
        "train",
        "diffusion_train",
        "train_over_diffusion",
        "data",
        "bounds",
    } <= set(figures)
    assert "load_average" in figures["machine"] and "git_commit" in figures["machine"]
    backends = figures["act"]["backends"]
    assert set(backends) == {
        "eager",
        "torch.compile (eager)",
        "onnxruntime cpu, 1 threads",
        "onnxruntime int8, 1 threads",
    }
    for name, row in backends.items():
        assert row["p10_ms"] <= row["median_ms"] <= row["p90_ms"], name
    # The compiled and exported float graphs compute the eager chunk; int8 weights move it a little.
    assert backends["torch.compile (eager)"]["max_abs_action_difference"] < 1e-4
    assert backends["onnxruntime cpu, 1 threads"]["max_abs_action_difference"] < 1e-4
    assert 0 < backends["onnxruntime int8, 1 threads"]["max_abs_action_difference"] < 0.5
    profile = figures["act"]["onnx_profile"]
    assert "MatMul" in profile and sum(row["share"] for row in profile.values()) == pytest.approx(1.0)
    floor = figures["act"]["weight_read_floor"]["median_ms"]
    fastest = figures["act"]["fastest"]
    assert fastest["ratio_to_floor"] == pytest.approx(backends[fastest["backend"]]["median_ms"] / floor)
    # The training rates are the batch over the median update step the same figures report.
    for key in ("train", "diffusion_train"):
        row = figures[key]["8"]
        assert row["samples_per_s"] == pytest.approx(8 / (row["median_ms"] / 1e3)), key
        assert row["p10_ms"] <= row["median_ms"] <= row["p90_ms"], key


def test_cuda_request_without_a_gpu_says_so():
    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    with pytest.raises(SystemExit, match="no CUDA device"):
        speed.main(["--device=cuda", "--quick"])


@pytest.mark.slow
def test_quick_end_to_end_lerobot_train_runs(tmp_path):
    out = tmp_path / "speed.json"
    speed.main(["--quick", "--sections=data", "--json", str(out)])
    data = json.loads(out.read_text())["data"]
    for name in ("lerobot_train_map_style_0_workers", "lerobot_train_streaming_1_workers"):
        row = data[name]
        assert row["update_s"] > 0 and row["data_s"] >= 0
        assert row["samples_per_s"] > 0 and len(row["windows"]) >= 2
