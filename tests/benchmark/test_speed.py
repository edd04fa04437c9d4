"""benchmark.speed: the statistics helper, and the whole command's plumbing at --quick sizes (no timing thresholds)."""

import json

import pytest
import torch

from lerobot_kanweflow.benchmark import speed
from lerobot_kanweflow.benchmark.speed import measure_latency


def test_measure_latency_calls_and_statistics():
    calls = []
    timing = measure_latency(lambda: calls.append(sum(range(2000))), repeats=12, warmup=3)
    assert len(calls) == 15 and timing.repeats == 12
    assert 0 <= timing.min_ms <= timing.p10_ms <= timing.median_ms <= timing.p90_ms
    assert timing.cpu_median_ms >= 0 and timing.core_share >= 0
    assert "core share" in str(timing)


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
    assert figures["train"]["8"]["samples_per_s"] > 0 and figures["diffusion_train"]["8"]["samples_per_s"] > 0
    assert figures["data"]["loader_map_style_samples_per_s"] > 0
    assert figures["data"]["loader_streaming_samples_per_s"] > 0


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
