"""Statistics for success rates: Wilson intervals, paired bootstrap and McNemar's exact test."""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import binom


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95% by default); (0, 1) when n = 0.

    Unlike the normal approximation it stays inside [0, 1] and is sensible at 0% and 100%, which
    is where scripted experts and random baselines live.
    """
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def chain_rates(num_done: list[int], k_max: int) -> list[float]:
    """CALVIN-style: share of episodes with at least k subgoals done in order, k = 1..k_max."""
    if not num_done:
        return [0.0] * k_max
    arr = np.asarray(num_done)
    return [float((arr >= k).mean()) for k in range(1, k_max + 1)]


def mcnemar_exact_p(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sided exact McNemar p-value for paired binary outcomes `a`, `b` (same episodes)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    only_a = int((a & ~b).sum())
    only_b = int((~a & b).sum())
    discordant = only_a + only_b
    if discordant == 0:
        return 1.0
    return float(min(1.0, 2 * binom.cdf(min(only_a, only_b), discordant, 0.5)))


def paired_bootstrap_ci(
    a: np.ndarray, b: np.ndarray, resamples: int = 10000, seed: int = 0
) -> tuple[float, float]:
    """95% percentile-bootstrap CI of mean(b) - mean(a), resampling paired episodes."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) == 0:
        return 0.0, 0.0
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(a), size=(resamples, len(a)))
    diffs = b[idx].mean(axis=1) - a[idx].mean(axis=1)
    lo, hi = np.percentile(diffs, [2.5, 97.5])
    return float(lo), float(hi)


def percentiles_ms(samples_s: list[float]) -> dict:
    """p50/p95/p99 in milliseconds of latency samples given in seconds."""
    if not samples_s:
        return dict(p50_ms=None, p95_ms=None, p99_ms=None, calls=0)
    ms = np.asarray(samples_s) * 1000.0
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    return dict(
        p50_ms=round(float(p50), 4), p95_ms=round(float(p95), 4), p99_ms=round(float(p99), 4), calls=len(ms)
    )
