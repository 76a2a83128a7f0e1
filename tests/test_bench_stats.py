"""The round-by-round ratios of the benchmarks and the confidence interval of their median."""

import numpy as np
import pytest
import scipy.stats

from viscobal.bench_stats import median_interval, paired_ratio


@pytest.mark.parametrize("n", [1, 2, 3, 5, 6, 10, 20, 60, 61])
def test_the_coverage_is_the_binomial_one_and_the_largest_k_that_reaches_the_level(n):
    values = list(range(100, 100 + n))
    low, high, coverage = median_interval(values)
    k = low - 100 + 1
    assert high == 100 + n - k  # symmetric order statistics r_(k), r_(n+1-k)
    binom = scipy.stats.binom(n, 0.5)
    assert coverage == pytest.approx(1.0 - 2.0 * binom.cdf(k - 1), abs=1e-12)
    if n >= 6:
        assert coverage >= 0.95 and 1.0 - 2.0 * binom.cdf(k) < 0.95  # k + 1 would fall short
    else:  # too few for 95 %: the whole range
        assert (low, high) == (100, 100 + n - 1) and coverage < 0.95


def test_ten_rounds_give_the_second_and_ninth_ratio():
    low, high, coverage = median_interval([5.0, 1.0, 9.0, 3.0, 7.0, 2.0, 8.0, 4.0, 6.0, 10.0])
    assert (low, high) == (2.0, 9.0) and coverage == pytest.approx(1.0 - 22.0 / 1024.0)


def test_the_interval_covers_a_known_median_as_often_as_it_says():
    """Seeded Monte Carlo: lognormal ratios (median exp(1)), 10 rounds, 4000 trials."""
    rng = np.random.default_rng(20261222)
    hits = 0
    trials = 4000
    for _ in range(trials):
        low, high, coverage = median_interval(rng.lognormal(1.0, 0.3, size=10).tolist())
        hits += low <= np.e <= high
    # nominal 0.9785; the binomial standard error of the hit rate over 4000 trials is 0.0023
    assert abs(hits / trials - coverage) < 5 * 0.0023


def test_paired_ratio_divides_round_by_round():
    out = paired_ratio([30.0, 60.0, 33.0], [10.0, 30.0, 10.0])
    assert out == {"median": 3.0, "low": 2.0, "high": 3.3, "coverage": 0.75}


def test_bad_input_is_refused_with_the_parameter_named():
    with pytest.raises(ValueError, match="values must hold at least one value"):
        median_interval([])
    with pytest.raises(ValueError, match=r"level must be in \(0, 1\), got 1.0"):
        median_interval([1.0], level=1.0)
    with pytest.raises(ValueError, match="same rounds, got 2 and 3"):
        paired_ratio([1.0, 2.0], [1.0, 2.0, 3.0])
