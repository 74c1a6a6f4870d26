"""The paired statistics of the reports: the exact McNemar (sign) test, a paired bootstrap interval, paired
outcome counts over the same worlds, and how a p-value is printed."""
from __future__ import annotations

import math

import numpy as np


def fmt_p(p: float) -> str:
    """A p-value as the tables print it: two decimals, three below 0.01, ``< 0.001`` below that."""
    return "< 0.001" if p < 0.001 else f"{p:.3f}" if p < 0.01 else f"{p:.2f}"


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact McNemar test: the binomial sign test (p = 1/2) on the discordant pairs."""
    n = wins + losses
    if n == 0:
        return 1.0
    k = min(wins, losses)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n)


def bootstrap_diff_ci(a, b, n_boot: int = 10000, seed: int = 0, level: float = 0.95) -> list[float]:
    """Percentile bootstrap interval of the paired difference mean(a) - mean(b) (success rates, worlds
    resampled with replacement, the same resample for both: the pairing is kept); seeded."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size == 0:
        return [0.0, 0.0]
    d = a - b
    idx = np.random.default_rng(seed).integers(0, d.size, (n_boot, d.size))
    means = d[idx].mean(1)
    lo, hi = np.quantile(means, [(1 - level) / 2, 1 - (1 - level) / 2])
    return [float(lo), float(hi)]


def paired_counts(a, b) -> dict:
    """Paired outcome counts of two lists over the same worlds: worlds, successes of each, wins (only ``a``),
    losses (only ``b``) and the exact McNemar p."""
    wins = int(sum(x and not y for x, y in zip(a, b)))
    losses = int(sum(y and not x for x, y in zip(a, b)))
    return {"worlds": len(a), "successes": int(sum(a)), "ref_successes": int(sum(b)), "wins": wins,
            "losses": losses, "p_value": sign_test(wins, losses)}
