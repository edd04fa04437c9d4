"""benchmarks.speed: its timing, op-count and loader-rate helpers on functions of known cost, and the
whole command at --quick sizes (the backends agree, the rates follow from the timings)."""

import json
import time

import numpy as np
import pytest
import torch

from benchmarks import data_path, speed
from benchmarks.speed import count_ops, measure_latency

# What a sleep may overrun by on a busy machine; far below the gaps between the statistics checked.
SLACK_MS = 5.0


def sleeper(durations_ms: list[float]):
    """A function that sleeps the next of `durations_ms` on each call."""
    queue = list(durations_ms)
    return lambda: time.sleep(queue.pop(0) / 1e3)


def test_latency_statistics_of_calls_that_sleep_known_times():
    warmup = [30.0, 30.0]
    timed = [100.0, 5.0, 1.0, 9.0, 3.0, 7.0, 2.0, 8.0, 4.0, 6.0]
    timing = measure_latency(sleeper(warmup + timed), repeats=len(timed), warmup=len(warmup))
    assert timing.repeats == len(timed)
    # A sleep lasts at least its duration: each statistic lies in [reference, reference + slack], the
    # reference being numpy's on the durations (its default percentile is the inclusive quantile).
    expected = {
        "min_ms": min(timed),
        "p10_ms": np.percentile(timed, 10),
        "median_ms": np.median(timed),  # 5.5; the mean (14.5) or a timed warm-up call would be far off
        "p90_ms": np.percentile(timed, 90),
    }
    for name, reference in expected.items():
        assert reference <= getattr(timing, name) <= reference + SLACK_MS, (name, timing)
    # Sleeping costs no CPU time: the CPU column is process time, not wall time.
    assert timing.cpu_median_ms < 0.5 * timing.median_ms, timing


def test_op_count_of_known_expressions():
    x = torch.randn(4)
    assert count_ops(lambda: (x + x) * 2) == 2
    assert count_ops(lambda: x.view(2, 2).add_(1)) == 2  # views and in-place ops are dispatched ops too
    assert count_ops(lambda: torch.mv(torch.ones(3, 4), x)) == 2


class TimedLoader:
    """Batches of `batch_size` indices; the first takes `first_ms` to produce (a shuffle buffer filling),
    every later one `each_ms`. `dataset` is what `loader_throughput` inspects, as on a DataLoader."""

    def __init__(self, dataset, batch_size: int, first_ms: float, each_ms: float):
        self.dataset, self.batch_size, self.first_ms, self.each_ms = dataset, batch_size, first_ms, each_ms

    def __iter__(self):
        for number in range(100):
            time.sleep((self.first_ms if number == 0 else self.each_ms) / 1e3)
            yield {"index": torch.arange(self.batch_size)}


class Streaming(torch.utils.data.IterableDataset):
    def __iter__(self):
        return iter(())


def test_loader_rate_of_a_loader_with_known_batch_times():
    batch, batches, first_ms, each_ms = 8, 5, 100.0, 10.0

    def rate_bounds(elapsed_ms: float) -> tuple[float, float]:
        return batch * batches / ((elapsed_ms + batches * SLACK_MS) / 1e3), batch * batches / (elapsed_ms / 1e3)

    # Map-style: the slow first batch is the untimed warm-up; five batches of 10 ms are timed.
    rate = data_path.loader_throughput(TimedLoader([], batch, first_ms, each_ms), batches, warmup_batches=1)
    low, high = rate_bounds(batches * each_ms)
    assert low <= rate <= high, rate
    # Streaming: a training run waits for the buffer to fill, so the first batch is timed too.
    rate = data_path.loader_throughput(TimedLoader(Streaming(), batch, first_ms, each_ms), batches, warmup_batches=1)
    low, high = rate_bounds(first_ms + (batches - 1) * each_ms)
    assert low <= rate <= high, rate


def test_quick_run_reports_every_figure_and_the_backends_agree(tmp_path):
    pytest.importorskip("onnxruntime")
    out = tmp_path / "speed.json"
    speed.main([
        "--quick", "--compile-backend=eager", "--onnx-threads=1", "--onnx-profile", "--no-lerobot-train", "--json", str(out),
    ])
    figures = json.loads(out.read_text())
    assert {"machine", "params", "act", "dp3_unet", "train", "diffusion_train", "train_over_diffusion", "data", "bounds"} <= set(figures)
    assert "load_average" in figures["machine"] and "git_commit" in figures["machine"]
    backends = figures["act"]["backends"]
    assert set(backends) == {
        "eager", "torch.compile (eager)", "onnxruntime cpu, 1 threads", "onnxruntime int8, 1 threads"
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
        assert row["samples_per_s"] == pytest.approx(row["batch_size"] / (row["update_s"] + row["data_s"]))
