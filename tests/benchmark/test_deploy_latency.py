"""Plumbing of `python -m lerobot_kanweflow.benchmark.deploy_latency` (figures are printed, never asserted)."""

import pytest

pytest.importorskip("metaworld")
pytest.importorskip("grpc")


def test_the_benchmark_prints_every_path(capsys):
    from lerobot_kanweflow.benchmark import deploy_latency

    deploy_latency.main(["--size=tiny", "--ticks=6", "--image_size=32", "--fps=20"])
    out = capsys.readouterr().out
    for line in ("machine:", "commit:", "load average", "sync", "rtc", "async", "chunk round trip"):
        assert line in out, out
    assert out.count("median") == 6, out
