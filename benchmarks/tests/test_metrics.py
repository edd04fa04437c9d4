"""SR1/SR3/SR5 and mean +- std against values worked out by hand."""

import math

import pytest

from benchmarks.paper.metrics import (
    aggregate_seeds,
    mean_std,
    sr_metrics,
    top_k_mean,
)


def test_sr_metrics_are_means_of_the_best_checkpoints():
    # Checkpoint success rates of one run, in training order.
    rates = [10.0, 55.0, 40.0, 70.0, 65.0, 20.0, 60.0]
    # Sorted: 70, 65, 60, 55, 40, 20, 10.
    # SR1 = 70; SR3 = (70 + 65 + 60) / 3 = 65; SR5 = (70 + 65 + 60 + 55 + 40) / 5 = 58.
    assert sr_metrics(rates) == {"SR1": 70.0, "SR3": 65.0, "SR5": 58.0}


def test_fewer_checkpoints_than_k_average_all_of_them():
    # Two checkpoints: SR3 = SR5 = (30 + 50) / 2 = 40.
    assert sr_metrics([30.0, 50.0]) == {"SR1": 50.0, "SR3": 40.0, "SR5": 40.0}


def test_top_k_rejects_bad_input():
    with pytest.raises(ValueError, match="k must be"):
        top_k_mean([1.0], 0)
    with pytest.raises(ValueError, match="at least one"):
        top_k_mean([], 1)


def test_mean_std_is_the_population_std():
    # Seeds 0/42/100 at 80, 85, 90: mean 85, std = sqrt((25 + 0 + 25) / 3) = sqrt(50/3) = 4.0825.
    mean, std = mean_std([80.0, 85.0, 90.0])
    assert mean == 85.0
    assert std == pytest.approx(math.sqrt(50 / 3))
    assert mean_std([42.0]) == (42.0, 0.0)


def test_aggregate_seeds():
    per_seed = [
        {"SR1": 70.0, "SR3": 60.0, "SR5": 50.0},
        {"SR1": 90.0, "SR3": 60.0, "SR5": 40.0},
    ]
    out = aggregate_seeds(per_seed)
    assert out["SR1"] == (80.0, 10.0)
    assert out["SR3"] == (60.0, 0.0)
    assert out["SR5"] == (45.0, 5.0)


def test_wilson_interval_closed_forms_and_scipy():
    from benchmarks.paper.metrics import wilson_interval

    z2 = 1.959963984540054**2
    # 0 of n: [0, z^2 / (n + z^2)]; n of n: [n / (n + z^2), 1].
    assert wilson_interval(0, 20) == pytest.approx((0.0, z2 / (20 + z2)))
    assert wilson_interval(20, 20) == pytest.approx((20 / (20 + z2), 1.0))
    # 10 of 20, by hand: centre 1/2, half width z sqrt(1/80 + z^2/1600) / (1 + z^2/20) = 0.20070.
    low, high = wilson_interval(10, 20)
    assert (low, high) == pytest.approx((0.29930, 0.70070), abs=1e-5)
    stats = pytest.importorskip("scipy.stats")
    for k, n in ((3, 10), (17, 20), (1, 60)):
        reference = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        assert wilson_interval(k, n) == pytest.approx((reference.low, reference.high), rel=1e-9)


def test_successes_from_percent_and_bad_input():
    from benchmarks.paper.metrics import successes, wilson_interval

    assert successes(35.0, 20) == 7 and successes(100.0, 3) == 3 and successes(100 / 3, 3) == 1
    with pytest.raises(ValueError, match="whole number"):
        successes(12.5, 20)
    with pytest.raises(ValueError, match="n_episodes"):
        successes(0.0, 0)
    with pytest.raises(ValueError, match="0 <= k <= n"):
        wilson_interval(5, 4)
