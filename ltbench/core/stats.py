"""The one statistics helper every reporting command uses (DESIGN 7).

Three intervals, all returned as an :class:`Interval` ``(mean, low, high, n)``:

- :func:`bootstrap_interval`: the mean of per-episode scores with a
  percentile bootstrap interval. Flat (episodes independent) it is
  ``scipy.stats.bootstrap(method="percentile")``. With ``groups`` (the
  training seed of each score) it is a *hierarchical* percentile bootstrap,
  written here with numpy because scipy has none: each resample draws as
  many training seeds as there are, with replacement, then within each drawn
  seed as many of its episodes as it has, with replacement, and takes the
  mean over every drawn episode. The point estimate is the plain mean of all
  scores (with equal episodes per seed, also the mean of the seed means).
- :func:`proportion_interval`: ``k`` of ``n`` (full successes, recoveries,
  probe accuracy) with the Wilson score interval.
- :func:`difference_interval`: a gap such as the memory gap (oracle minus
  memoryless), bootstrapping the two samples independently (each flat or
  hierarchical, as above) and taking percentiles of the difference of means.

Both bootstrap flavours take their percentiles the way scipy does
(``np.percentile`` of the bootstrap means at ``(1 - confidence) / 2`` and
``(1 + confidence) / 2``), so flat and hierarchical results are on one
footing, and one ``numpy.random.Generator`` seeded with ``seed`` drives every
draw: a fixed seed gives the same interval every time.

Degenerate samples give a zero-width interval, never NaN and never a
warning: a single score (there is nothing to resample; the interval says
"no spread seen", not "no uncertainty") and all-equal scores (every
resample has the same mean). Empty or non-finite input raises
``ValueError``.

Why Wilson for proportions: at 0/n or n/n, common for memoryless policies
and for the expert, a bootstrap collapses to zero width and so claims
certainty that 20 episodes do not give; Wilson stays inside [0, 1] and keeps
an honest width there. It treats the ``n`` trials as independent (training
seeds are not resampled): use :func:`bootstrap_interval` on 0/1 scores with
``groups`` for a seed-aware success-rate interval.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from functools import cache
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

DEFAULT_RESAMPLES = 9999
"""Bootstrap resamples (scipy's default)."""

_MAX_DRAWS_PER_BLOCK = 2_000_000
"""Episode indices drawn at once by either bootstrap (bounds memory)."""



@cache
def _scipy_stats() -> Any:
    """``scipy.stats``, imported on first use (it takes seconds; the CLI imports this module)."""
    from scipy import stats

    return stats


@cache
def _scipy_rng_arg() -> str:
    """scipy >= 1.15 takes ``rng``; older ones (the project allows >= 1.11) ``random_state``."""
    return "rng" if "rng" in inspect.signature(_scipy_stats().bootstrap).parameters \
        else "random_state"


class Interval(NamedTuple):
    """A point estimate with its confidence interval, from ``n`` observations."""

    mean: float
    low: float
    high: float
    n: int

    @property
    def width(self) -> float:
        return self.high - self.low

    def format(self, digits: int = 3) -> str:
        """``0.625 [0.250, 1.000]``."""
        return f"{self.mean:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"


# ----------------------------------------------------------------- checks
def _as_scores(scores: Sequence[float] | npt.ArrayLike, name: str = "scores",
               ) -> npt.NDArray[np.float64]:
    values = np.asarray(scores, dtype=np.float64)
    if values.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {values.shape}")
    if values.size == 0:
        raise ValueError(f"{name} is empty: an interval needs at least one value")
    if not np.all(np.isfinite(values)):
        bad = int(np.flatnonzero(~np.isfinite(values))[0])
        raise ValueError(f"{name} must be finite; {name}[{bad}] is {values[bad]}")
    return values


def _group_codes(groups: Sequence[Any] | npt.ArrayLike, n: int) -> npt.NDArray[np.intp]:
    labels = np.asarray(groups)
    if labels.ndim != 1 or labels.size != n:
        raise ValueError(f"groups must give one label per score: got shape {labels.shape} "
                         f"for {n} scores")
    _, codes = np.unique(labels, return_inverse=True)
    return np.asarray(codes, dtype=np.intp).reshape(-1)


def _check_settings(confidence: float, n_resamples: int) -> None:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if int(n_resamples) != n_resamples or n_resamples < 1:
        raise ValueError(f"n_resamples must be a positive integer, got {n_resamples}")


# ------------------------------------------------------- bootstrap means
def _flat_means(values: npt.NDArray[np.float64], n_resamples: int,
                rng: np.random.Generator) -> npt.NDArray[np.float64]:
    """Bootstrap means with episodes resampled independently (scipy)."""
    result = _scipy_stats().bootstrap(
        (values,), np.mean, n_resamples=n_resamples, method="percentile", vectorized=True,
        batch=max(1, _MAX_DRAWS_PER_BLOCK // values.size), **{_scipy_rng_arg(): rng},
    )
    return np.asarray(result.bootstrap_distribution, dtype=np.float64).reshape(-1)


def _hierarchical_means(values: npt.NDArray[np.float64], codes: npt.NDArray[np.intp],
                        n_resamples: int, rng: np.random.Generator,
                        ) -> npt.NDArray[np.float64]:
    """Bootstrap means resampling groups (training seeds), then episodes in each."""
    members = [values[codes == g] for g in range(int(codes.max()) + 1)]
    sizes = np.array([m.size for m in members])
    picks = rng.integers(0, len(members), size=(n_resamples, len(members)))  # (B, G)
    totals = np.zeros(n_resamples)
    counts = sizes[picks].sum(axis=1)
    for g, member in enumerate(members):
        # every (resample, slot) that drew seed g draws |g| of its episodes anew
        rows = np.nonzero(picks == g)[0]
        block = max(1, _MAX_DRAWS_PER_BLOCK // member.size)
        for start in range(0, rows.size, block):
            chunk = rows[start:start + block]
            draws = rng.integers(0, member.size, size=(chunk.size, member.size))
            np.add.at(totals, chunk, member[draws].sum(axis=1))
    return totals / counts


def _bootstrap_means(values: npt.NDArray[np.float64], groups: Sequence[Any] | npt.ArrayLike | None,
                     n_resamples: int, rng: np.random.Generator) -> npt.NDArray[np.float64]:
    """The bootstrap distribution of the mean (constant for a degenerate sample)."""
    codes = None if groups is None else _group_codes(groups, values.size)
    if values.size == 1 or np.all(values == values[0]):
        return np.full(n_resamples, values.mean())
    if codes is None:
        return _flat_means(values, n_resamples, rng)
    return _hierarchical_means(values, codes, n_resamples, rng)


def _percentiles(distribution: npt.NDArray[np.float64], confidence: float) -> tuple[float, float]:
    if np.all(distribution == distribution[0]):
        return float(distribution[0]), float(distribution[0])
    alpha = (1.0 - confidence) / 2.0
    low, high = np.percentile(distribution, [100.0 * alpha, 100.0 * (1.0 - alpha)])
    return float(low), float(high)


# ------------------------------------------------------------ public API
def bootstrap_interval(
    scores: Sequence[float] | npt.ArrayLike, groups: Sequence[Any] | npt.ArrayLike | None = None,
    confidence: float = 0.95, n_resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
) -> Interval:
    """The mean of ``scores`` with a percentile bootstrap interval.

    ``groups`` gives the training seed of each score: the bootstrap then
    resamples training seeds and then episodes within each (see the module
    docstring); without it episodes are resampled independently
    (``scipy.stats.bootstrap``). One score, or all-equal scores, give a
    zero-width interval at that value. Raises ``ValueError`` on empty or
    non-finite scores, a ``groups`` of the wrong length, or bad settings.
    """
    _check_settings(confidence, n_resamples)
    values = _as_scores(scores)
    means = _bootstrap_means(values, groups, int(n_resamples), np.random.default_rng(seed))
    low, high = _percentiles(means, confidence)
    return Interval(float(values.mean()), low, high, int(values.size))


def proportion_interval(k: int, n: int, confidence: float = 0.95) -> Interval:
    """``k`` successes of ``n`` trials: the rate ``k / n`` with its Wilson interval.

    ``Interval.n`` is ``n``. Raises ``ValueError`` unless ``0 <= k <= n`` and
    ``n >= 1``.
    """
    _check_settings(confidence, 1)
    if int(k) != k or int(n) != n:
        raise ValueError(f"k and n must be integers, got k={k}, n={n}")
    if n < 1:
        raise ValueError(f"a proportion needs n >= 1 trials, got n={n}")
    if not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    ci = _scipy_stats().binomtest(int(k), int(n)).proportion_ci(
        confidence_level=confidence, method="wilson")
    return Interval(k / n, float(ci.low), float(ci.high), int(n))


def difference_interval(
    a: Sequence[float] | npt.ArrayLike, b: Sequence[float] | npt.ArrayLike,
    groups_a: Sequence[Any] | npt.ArrayLike | None = None,
    groups_b: Sequence[Any] | npt.ArrayLike | None = None,
    confidence: float = 0.95, n_resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
) -> Interval:
    """``mean(a) - mean(b)`` with a percentile bootstrap interval.

    The two samples are independent (different policies' episodes): each is
    resampled on its own, flat or by training seed (``groups_a``,
    ``groups_b``) as in :func:`bootstrap_interval`, and the interval is taken
    from the differences of the resampled means. ``Interval.n`` is
    ``len(a) + len(b)``. Two degenerate samples give a zero-width interval.
    """
    _check_settings(confidence, n_resamples)
    va, vb = _as_scores(a, "a"), _as_scores(b, "b")
    rng = np.random.default_rng(seed)
    diffs = (_bootstrap_means(va, groups_a, int(n_resamples), rng)
             - _bootstrap_means(vb, groups_b, int(n_resamples), rng))
    low, high = _percentiles(diffs, confidence)
    return Interval(float(va.mean() - vb.mean()), low, high, int(va.size + vb.size))
