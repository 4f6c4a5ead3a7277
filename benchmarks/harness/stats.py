"""Interval estimates and paired tests for success rates and per-episode scores.

Every function takes plain arrays (one entry per episode or initial condition) and returns plain
floats, so a driver's report stays a table of numbers. Bootstrap intervals are seeded: a rerun of a
report prints the same digits.
"""

from __future__ import annotations

import numpy as np

BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED = 10_000, 0


def wilson(successes: int, n: int) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    from scipy.stats import binomtest

    interval = binomtest(successes, n).proportion_ci(confidence_level=0.95, method="wilson")
    return float(interval.low), float(interval.high)


def bootstrap_ci(
    values: np.ndarray, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED
) -> tuple[float, float]:
    """Percentile 95% interval of the mean, resampling the entries (initial conditions) with replacement."""
    values = np.asarray(values, dtype=float)
    indices = np.random.default_rng(seed).integers(0, len(values), size=(resamples, len(values)))
    low, high = np.percentile(values[indices].mean(axis=1), [2.5, 97.5])
    return float(low), float(high)


def paired_difference(first: np.ndarray, second: np.ndarray) -> dict:
    """Mean of first - second over initial conditions (paired), with its bootstrap 95% interval."""
    first, second = np.asarray(first, dtype=float), np.asarray(second, dtype=float)
    if first.shape != second.shape:
        raise ValueError(f"Paired arrays differ in shape: {first.shape} vs {second.shape}.")
    diff = first - second
    low, high = bootstrap_ci(diff)
    return {"mean": float(diff.mean()), "ci95": [low, high], "n": int(diff.size)}


def stratified_paired_difference(
    pairs: list[tuple[np.ndarray, np.ndarray]],
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> dict:
    """Pooled first - second over several (training seed) strata of paired initial conditions.

    The estimate is the mean over strata of each stratum's mean difference (every training seed
    weighs the same); the 95% interval resamples initial conditions with replacement inside each
    stratum, so it covers the evaluation noise of every seed, not the spread between seeds.
    """
    diffs = [np.asarray(a, dtype=float) - np.asarray(b, dtype=float) for a, b in pairs]
    if not diffs or any(d.ndim != 1 or d.size == 0 for d in diffs):
        raise ValueError("Give at least one stratum of paired, one-dimensional, non-empty arrays.")
    rng = np.random.default_rng(seed)
    means = np.zeros(resamples)
    for d in diffs:
        means += d[rng.integers(0, d.size, size=(resamples, d.size))].mean(axis=1)
    means /= len(diffs)
    low, high = np.percentile(means, [2.5, 97.5])
    return {
        "mean": float(np.mean([d.mean() for d in diffs])),
        "ci95": [float(low), float(high)],
        "n": int(sum(d.size for d in diffs)),
        "strata": len(diffs),
    }


def mcnemar_exact(first: np.ndarray, second: np.ndarray) -> dict:
    """Exact (binomial) McNemar test of paired successes: only discordant pairs count.

    Returns the two discordant counts (first alone succeeded, second alone succeeded) and the
    two-sided p-value of "either arm is as likely to win a discordant pair".
    """
    from scipy.stats import binomtest

    first, second = np.asarray(first, dtype=bool), np.asarray(second, dtype=bool)
    if first.shape != second.shape:
        raise ValueError(f"Paired arrays differ in shape: {first.shape} vs {second.shape}.")
    first_only, second_only = int((first & ~second).sum()), int((second & ~first).sum())
    discordant = first_only + second_only
    p = 1.0 if discordant == 0 else float(binomtest(first_only, discordant, 0.5).pvalue)
    return {"first_only": first_only, "second_only": second_only, "p": p}
