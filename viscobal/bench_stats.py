"""Ratios of benchmark lines timed in turns, and how far the machine's noise lets them move.

Lines that are compared are timed in rounds, one run of each line per round (``bench_vector``,
``bench_train``), so that a slow spell of the machine falls on all of them alike. Besides the
ratio of the lines' medians, ``paired_ratio`` gives the ratios round by round (line A's run over
line B's run of the same round) and a distribution-free confidence interval of their median:
with the n ratios sorted, r_(1) <= ... <= r_(n), the interval [r_(k), r_(n+1-k)] holds the
median of their distribution with probability at least

    coverage(k) = 1 - 2 P(X <= k - 1),  X ~ Binomial(n, 1/2),

whatever that distribution is (exactly coverage(k) for a continuous one), the rounds taken as
independent. That is an assumption, not a measurement: the pairing is meant to cancel a slow
spell of the machine that outlasts a round (it moves both runs of the round), and a spell
shorter than a round still falls on one run of the pair only. k is the largest with
coverage(k) >= ``level``. With too few
rounds for the level (n < 6 for 95 %) the interval is the whole range, k = 1, with the smaller
coverage it has. A verdict such as "A is at least 3x B in this run" holds beyond the machine's
noise only if the interval's low end is above it.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from math import comb

LEVEL = 0.95  # the interval's wanted coverage


def median_interval(values: Sequence[float], level: float = LEVEL) -> tuple[float, float, float]:
    """(low, high, coverage): the order-statistic confidence interval of the median of ``values``."""
    n = len(values)
    if n == 0:
        raise ValueError("values must hold at least one value, got none")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    ordered = sorted(values)
    # tail[j] = P(X <= j) for X ~ Binomial(n, 1/2), exactly in integers
    tail = [0] * (n + 1)
    running = 0
    for j in range(n + 1):
        running += comb(n, j)
        tail[j] = running
    k = 1
    for candidate in range(1, n // 2 + 1):
        if 1.0 - 2.0 * tail[candidate - 1] / 2**n >= level:
            k = candidate
    coverage = 1.0 - 2.0 * tail[k - 1] / 2**n
    return ordered[k - 1], ordered[n - k], coverage


def paired_ratio(numerators: Sequence[float], denominators: Sequence[float], digits: int = 3) -> dict:
    """The round-by-round ratios' median and its interval (module docstring), rounded to ``digits``."""
    if len(numerators) != len(denominators):
        raise ValueError(
            f"numerators and denominators must come from the same rounds, got {len(numerators)} and "
            f"{len(denominators)} runs"
        )
    ratios = [a / b for a, b in zip(numerators, denominators, strict=True)]
    low, high, coverage = median_interval(ratios)
    return {
        "median": round(statistics.median(ratios), digits),
        "low": round(low, digits),
        "high": round(high, digits),
        "coverage": round(coverage, 3),
    }
