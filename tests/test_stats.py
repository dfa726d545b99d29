"""The statistics helper: bootstrap, Wilson and difference intervals."""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Callable

import numpy as np
import pytest
from scipy import stats as scipy_stats

from ltbench.core.stats import (
    Interval,
    bootstrap_interval,
    difference_interval,
    proportion_interval,
)

Z95 = 1.959963984540054


def test_hand_computed_example_matches_the_exact_bootstrap_distribution() -> None:
    scores = [0.0, 1.0, 1.0, 0.5]
    # The bootstrap distribution of the mean of 4 scores is exactly the mean
    # of each of the 4**4 = 256 equally likely ordered resamples. Its CDF:
    # P(mean <= 0.125) = 5/256 = 0.0195 < 0.025 < P(mean <= 0.25) = 19/256
    # and P(mean <= 0.875) = 240/256 = 0.9375 < 0.975, so the 2.5% and 97.5%
    # percentiles are 0.25 and 1.0, with a wide margin for Monte Carlo error.
    means = np.array([np.mean(r) for r in itertools.product(scores, repeat=4)])
    assert np.mean(means <= 0.125) == 5 / 256 and np.mean(means <= 0.875) == 240 / 256
    exact_low, exact_high = np.percentile(means, [2.5, 97.5])
    assert (exact_low, exact_high) == (0.25, 1.0)

    flat = bootstrap_interval(scores)
    assert flat.mean == 0.625 and flat.n == 4
    assert flat.low == pytest.approx(exact_low) and flat.high == pytest.approx(exact_high)
    assert bootstrap_interval(scores, groups=["7"] * 4)[:3] == pytest.approx(flat[:3])

    # full successes (score == 1): 2 of 4, Wilson by hand:
    # centre (p + z^2/2n) / (1 + z^2/n), half-width z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n)
    k, n = sum(s == 1.0 for s in scores), len(scores)
    p, z2 = k / n, Z95**2
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = Z95 * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    rate = proportion_interval(k, n)
    assert rate == pytest.approx(Interval(0.5, centre - half, centre + half, 4))
    assert (rate.low, rate.high) == pytest.approx((0.1500, 0.8500), abs=1e-4)


def test_flat_interval_is_scipys_percentile_interval() -> None:
    scores = np.random.default_rng(3).uniform(size=25)
    ours = bootstrap_interval(scores, n_resamples=2000, seed=11)
    theirs = scipy_stats.bootstrap((scores,), np.mean, n_resamples=2000, method="percentile",
                                   rng=np.random.default_rng(11)).confidence_interval
    assert (ours.low, ours.high) == pytest.approx((theirs.low, theirs.high), rel=1e-12)


@pytest.mark.parametrize("scores", [[0.0] * 12, [0.3] * 7, [1.0]])
def test_all_equal_or_single_scores_give_a_zero_width_interval_without_warnings(
    scores: list[float],
) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        flat = bootstrap_interval(scores)
        nested = bootstrap_interval(scores, groups=list(range(len(scores))))
        gap = difference_interval(scores, [0.0, 0.0])
    for interval in (flat, nested):
        assert interval.low == interval.mean == interval.high == pytest.approx(scores[0])
        assert interval.width == 0.0 and not any(math.isnan(v) for v in interval[:3])
    assert gap.low == gap.mean == gap.high == pytest.approx(scores[0])
    assert gap.n == len(scores) + 2


def test_hierarchical_with_one_training_seed_behaves_like_the_flat_bootstrap() -> None:
    scores = np.random.default_rng(5).normal(0.5, 0.2, size=40)
    flat = bootstrap_interval(scores, seed=1)
    nested = bootstrap_interval(scores, groups=[0] * 40, seed=2)
    assert nested.mean == flat.mean
    assert nested.low == pytest.approx(flat.low, abs=0.01)
    assert nested.high == pytest.approx(flat.high, abs=0.01)


def test_hierarchical_interval_carries_the_spread_between_training_seeds() -> None:
    rng = np.random.default_rng(6)
    seed_means = np.repeat([0.2, 0.5, 0.8], 20)
    scores = seed_means + rng.normal(0.0, 0.02, size=60)
    groups = np.repeat(["0", "1", "2"], 20)
    flat = bootstrap_interval(scores)
    nested = bootstrap_interval(scores, groups=groups)
    assert nested.mean == pytest.approx(flat.mean)
    assert nested.width > 2.0 * flat.width
    # resampling 3 seeds: the mean of seed means ranges over [0.2, 0.8] in
    # steps of 0.1; P(all three seeds are the 0.2 one) = 1/27 > 2.5%
    assert nested.low == pytest.approx(0.2, abs=0.02)
    assert nested.high == pytest.approx(0.8, abs=0.02)


def test_intervals_are_deterministic_for_a_seed() -> None:
    scores = np.random.default_rng(8).uniform(size=30)
    groups = np.arange(30) % 3
    assert bootstrap_interval(scores, seed=4) == bootstrap_interval(scores, seed=4)
    assert bootstrap_interval(scores, groups, seed=4) == bootstrap_interval(scores, groups, seed=4)
    assert bootstrap_interval(scores, seed=4) != bootstrap_interval(scores, seed=5)
    a, b = scores[:15], scores[15:]
    assert difference_interval(a, b, seed=9) == difference_interval(a, b, seed=9)


def test_large_normal_sample_interval_has_the_normal_width_and_holds_the_mean() -> None:
    n, sd, true_mean = 2000, 1.0, 0.3
    scores = np.random.default_rng(10).normal(true_mean, sd, size=n)
    interval = bootstrap_interval(scores)
    assert interval.low < true_mean < interval.high
    assert interval.width == pytest.approx(2 * Z95 * sd / math.sqrt(n), rel=0.2)


def test_interval_coverage_is_near_the_nominal_level() -> None:
    rng = np.random.default_rng(12)
    hits = 0
    for trial in range(200):
        sample = rng.normal(0.0, 1.0, size=30)
        interval = bootstrap_interval(sample, n_resamples=999, seed=trial)
        hits += interval.low < 0.0 < interval.high
    # the percentile bootstrap undercovers a little at n = 30 (~93%)
    assert 0.88 <= hits / 200 <= 0.99


def test_difference_interval_of_a_memory_gap() -> None:
    rng = np.random.default_rng(13)
    oracle, memoryless = rng.normal(0.8, 0.1, size=400), rng.normal(0.5, 0.2, size=300)
    gap = difference_interval(oracle, memoryless)
    assert gap.mean == pytest.approx(oracle.mean() - memoryless.mean())
    assert gap.low < 0.3 < gap.high and gap.n == 700
    expected = 2 * Z95 * math.sqrt(0.1**2 / 400 + 0.2**2 / 300)
    assert gap.width == pytest.approx(expected, rel=0.2)
    by_seed = difference_interval(oracle, memoryless, groups_a=np.arange(400) % 4,
                                  groups_b=np.arange(300) % 3)
    assert by_seed.mean == gap.mean and by_seed.low < gap.mean < by_seed.high


def test_proportion_interval_keeps_width_at_zero_and_all() -> None:
    none, every = proportion_interval(0, 20), proportion_interval(20, 20)
    assert none.mean == 0.0 and none.low == 0.0 and 0.1 < none.high < 0.2
    assert every.mean == 1.0 and every.high == pytest.approx(1.0) and 0.8 < every.low < 0.9


@pytest.mark.parametrize(("call", "match"), [
    (lambda: bootstrap_interval([]), "scores is empty"),
    (lambda: bootstrap_interval([0.5, float("nan")]), r"must be finite; scores\[1\] is nan"),
    (lambda: bootstrap_interval([[0.5, 1.0]]), "one-dimensional"),
    (lambda: bootstrap_interval([0.5, 1.0], groups=[0]), "one label per score"),
    (lambda: bootstrap_interval([0.5, 1.0], confidence=95), r"confidence must be in \(0, 1\)"),
    (lambda: bootstrap_interval([0.5, 1.0], n_resamples=0), "n_resamples must be a positive"),
    (lambda: difference_interval([0.5], []), "b is empty"),
    (lambda: proportion_interval(3, 2), "0 <= k <= n"),
    (lambda: proportion_interval(0, 0), "n >= 1"),
])
def test_bad_input_raises_a_clear_error(call: Callable[[], object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call()
