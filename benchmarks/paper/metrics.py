"""Table I's success metrics: SR1/SR3/SR5 over checkpoints, then mean +- std over seeds; and the
binomial uncertainty of one checkpoint's success rate.

SRk is the mean of the k highest checkpoint success rates of one training run (paper IV-E, DP3's
protocol). Across seeds the paper reports mean and standard deviation without saying which std; we use
the population std (ddof=0, numpy's default, as DP3's result scripts do), and say so in the report.
A checkpoint's success rate is k successes in n episodes; `wilson_interval` is its Wilson score
interval (95% by default), which stays inside [0, 1] and is not degenerate at 0 or n successes.
"""

import math

TOP_K = (1, 3, 5)
# Two-sided 95% standard normal quantile, Phi^-1(0.975).
Z_95 = 1.959963984540054


def top_k_mean(success_rates: list[float], k: int) -> float:
    """Mean of the `k` highest values; with fewer than `k` checkpoints, the mean of all of them."""
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if not success_rates:
        raise ValueError("top_k_mean needs at least one checkpoint success rate")
    best = sorted(success_rates, reverse=True)[:k]
    return sum(best) / len(best)


def sr_metrics(success_rates: list[float]) -> dict[str, float]:
    """{"SR1": ..., "SR3": ..., "SR5": ...} of one run's checkpoint success rates (percent)."""
    return {f"SR{k}": top_k_mean(success_rates, k) for k in TOP_K}


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and population standard deviation (ddof=0)."""
    if not values:
        raise ValueError("mean_std needs at least one value")
    mean = sum(values) / len(values)
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))


def aggregate_seeds(per_seed: list[dict[str, float]]) -> dict[str, tuple[float, float]]:
    """SR metrics of several seeds -> {"SR1": (mean, std), ...}."""
    return {key: mean_std([metrics[key] for metrics in per_seed]) for key in per_seed[0]}


def successes(pc_success: float, n_episodes: int) -> int:
    """Successful episodes behind LeRobot's `pc_success` (percent) over `n_episodes` episodes."""
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    count = round(pc_success * n_episodes / 100)
    if not 0 <= count <= n_episodes or abs(count - pc_success * n_episodes / 100) > 1e-6 * n_episodes:
        raise ValueError(
            f"pc_success {pc_success} is not a whole number of successes out of {n_episodes} episodes"
        )
    return count


def wilson_interval(k: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k / n, as fractions in [0, 1]."""
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"wilson_interval needs 0 <= k <= n and n >= 1, got k={k}, n={n}")
    p = k / n
    denominator = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / denominator
    half_width = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / denominator
    return max(0.0, centre - half_width), min(1.0, centre + half_width)
