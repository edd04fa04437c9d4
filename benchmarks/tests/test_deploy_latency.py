"""`python -m benchmarks.speed.deploy_latency`: its table states the raw samples' statistics, and a real run
times what each row names (the sample counts follow from the ticks; a network tick costs more than a pop)."""

import re

import numpy as np
import pytest

from benchmarks.speed import deploy_latency

ROW = re.compile(r"^  (.+?)\s+median\s+([\d.]+) ms\s+p90\s+([\d.]+) ms\s+\((\d+) samples\)$")


def rows(text: str) -> dict[str, tuple[float, float, int]]:
    """{row name: (median, p90, sample count)} of the table's timing rows."""
    return {m[1]: (float(m[2]), float(m[3]), int(m[4])) for m in map(ROW.match, text.splitlines()) if m}


def test_the_table_states_the_median_and_p90_of_the_samples_it_was_given():
    rng = np.random.default_rng(0)
    sync = {"observation": [4.0], "tick": list(rng.exponential(2.0, 9)), "chunk": [50.0, 70.0, 60.0, 1000.0]}
    rtc = {
        "tick": list(rng.uniform(0, 1, 12)),
        "chunk": [30.0, 10.0, 20.0],
        "starved": [0.0, 1.0, 1.0, 0.0, 1.0],
    }
    remote = {"chunk": list(np.arange(1.0, 11.0))}
    table = deploy_latency.report_lines(sync, rtc, remote, fps=10.0)
    found = rows("\n".join(table))
    expected = {
        "robot observation (simulator render, not policy)": sync["observation"],
        "per control tick: get_action": sync["tick"],
        "ticks that ran the network": sync["chunk"],
        "per control tick: get_action (queue pop)": rtc["tick"],
        "one chunk in the RTC thread": rtc["chunk"],
        "chunk round trip: observation -> actions": remote["chunk"],
    }
    assert set(found) == set(expected)
    for name, samples in expected.items():
        median, p90, count = found[name]
        # numpy's default (linear) percentile is the inclusive quantile the table promises.
        assert median == pytest.approx(np.median(samples), abs=1e-3), name
        assert p90 == pytest.approx(np.percentile(samples, 90), abs=1e-3), name
        assert count == len(samples), name
    assert found["chunk round trip: observation -> actions"][:2] == (5.5, 9.1)
    assert any(re.search(r"ticks with no action queued\s+3 of 5$", line) for line in table)
    assert any("a chunk of 3 lasts 300 ms at 10 fps" in line for line in table)


def test_a_run_times_each_path_where_its_row_says():
    pytest.importorskip("metaworld")
    pytest.importorskip("grpc")
    import io
    from contextlib import redirect_stdout

    ticks = 6
    out = io.StringIO()
    with redirect_stdout(out):
        deploy_latency.main(["--size=tiny", f"--ticks={ticks}", "--image_size=32", "--fps=20"])
    found = rows(out.getvalue())
    n_action_steps = 3  # KANWeFlowConfig's default: the sync engine runs the network every third tick
    assert found["per control tick: get_action"][2] == ticks
    assert found["ticks that ran the network"][2] == ticks // n_action_steps
    assert found["per control tick: get_action (queue pop)"][2] == ticks
    assert found["one chunk in the RTC thread"][2] == max(ticks // n_action_steps, 3)
    assert found["chunk round trip: observation -> actions"][2] == max(ticks // 3, 3)
    assert found["robot observation (simulator render, not policy)"][2] == ticks
    # Of six sync ticks, the two that ran the network are the slowest, so their median exceeds that of
    # all six (the median of four queue pops); timing the wrong ticks would not.
    assert found["ticks that ran the network"][0] > found["per control tick: get_action"][0]
    # An RTC tick only pops the queue the planning thread fills: cheaper than the chunk that thread computes.
    assert found["per control tick: get_action (queue pop)"][0] < found["one chunk in the RTC thread"][0]
    assert re.search(r"^commit: [0-9a-f]{7}", out.getvalue(), re.M)
