"""Small pure statistics of the experiments: spread, Thr* selection, the no-intercept threshold fit.

Everything here takes plain numbers and returns plain numbers, so each function is tested against
values worked out by hand (tests/test_experiments.py). Conventions, stated once:

- spread is the sample standard deviation (``ddof=1``); one value has spread 0.0 (nothing observable);
- percentiles are ``numpy.percentile`` with linear interpolation (the same as the dynamic policy);
- ``R^2 = 1 - SSE / SST`` with ``SST`` about the mean of the observed values, also for the model
  without intercept (so it compares against predicting the mean; it can be negative on held-out data);
- ``RMSE = sqrt(SSE / n)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

__all__ = [
    "DDOF",
    "LinearFit",
    "ThresholdOutcome",
    "fit_through_origin",
    "mean_std",
    "percentile",
    "r2_score",
    "reduction_percent",
    "rmse",
    "select_thr_star",
    "split_indices",
]

DDOF = 1  # sample standard deviation


def _finite(values: Sequence[float | None]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def mean_std(values: Sequence[float | None], ddof: int = DDOF) -> tuple[float | None, float | None]:
    """Mean and standard deviation (``ddof``) of the finite values; ``(None, None)`` when there are none.

    A single value has std 0.0 (with ``ddof=1`` the sample std is undefined; nothing spread is observed).
    """
    xs = _finite(values)
    if not xs:
        return None, None
    mean = float(np.mean(xs))
    if len(xs) <= ddof:
        return mean, 0.0
    return mean, float(np.std(xs, ddof=ddof))


def percentile(values: Sequence[float | None], q: float) -> float | None:
    """The ``q``-th percentile (0..100, linear interpolation) of the finite values; None when empty."""
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"percentile q must be in [0, 100], got {q!r}")
    xs = _finite(values)
    return float(np.percentile(xs, q)) if xs else None


@dataclass(frozen=True, slots=True)
class ThresholdOutcome:
    """What Thr* selection needs of one static threshold: did every rep converge, and the mean total time."""

    threshold_s: float
    converged_all: bool
    total_time_s_mean: float | None


def select_thr_star(outcomes: Sequence[ThresholdOutcome], tie_rel_tol: float = 1e-9) -> float | None:
    """Thr*: the threshold with the lowest mean total time among those where every rep converged.

    A threshold where any rep failed is not a candidate, however fast its other reps were. Mean total
    times within ``tie_rel_tol`` (relative) of the best count as a tie, won by the smallest threshold
    (the one that waits least). None when no threshold converged in every rep.
    """
    ok = [o for o in outcomes if o.converged_all and o.total_time_s_mean is not None
          and math.isfinite(o.total_time_s_mean)]
    if not ok:
        return None
    best = min(o.total_time_s_mean for o in ok)  # type: ignore[type-var]
    assert best is not None
    tied = [o.threshold_s for o in ok if o.total_time_s_mean <= best + abs(best) * tie_rel_tol]  # type: ignore[operator]
    return float(min(tied))


def reduction_percent(reference: float | None, value: float | None) -> float | None:
    """``100 * (reference - value) / reference``: how much faster ``value`` is; None if undefined."""
    if reference is None or value is None or not math.isfinite(reference) or not math.isfinite(value):
        return None
    if reference == 0.0:
        return None
    return 100.0 * (reference - value) / reference


@dataclass(frozen=True, slots=True)
class LinearFit:
    """Least squares ``y ~ X @ coef`` without intercept, with its classical standard errors.

    ``cov = s^2 (X^T X)^-1`` with ``s^2 = SSE / (n - p)``; ``ci95[i] = coef[i] -+ t(0.975, n - p) * se[i]``.
    """

    coef: tuple[float, ...]
    se: tuple[float, ...]
    ci95: tuple[tuple[float, float], ...]
    dof: int
    s2: float
    sse: float
    n: int

    def predict(self, x: np.ndarray | Sequence[Sequence[float]]) -> np.ndarray:
        return np.asarray(x, dtype=float) @ np.asarray(self.coef)


def fit_through_origin(x: np.ndarray | Sequence[Sequence[float]], y: np.ndarray | Sequence[float]) -> LinearFit:
    """Fit ``y = X coef`` (no intercept) by least squares; 95 % confidence intervals from the t distribution.

    ``x`` is ``n x p``; needs ``n > p`` and ``X`` of full column rank (ValueError otherwise).
    """
    X = np.asarray(x, dtype=float)
    Y = np.asarray(y, dtype=float)
    if X.ndim != 2 or Y.ndim != 1 or X.shape[0] != Y.shape[0]:
        raise ValueError(f"fit needs X of shape (n, p) and y of shape (n,), got {X.shape} and {Y.shape}")
    n, p = X.shape
    if n <= p:
        raise ValueError(f"fit needs more points than coefficients: {n} point(s) for {p} coefficients")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Y))):
        raise ValueError("fit needs finite values")
    coef, _res, rank, _sv = np.linalg.lstsq(X, Y, rcond=None)
    if rank < p:
        raise ValueError(f"fit: the predictors are collinear (rank {rank} < {p})")
    resid = Y - X @ coef
    sse = float(resid @ resid)
    dof = n - p
    s2 = sse / dof
    cov = s2 * np.linalg.inv(X.T @ X)
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    t = float(sps.t.ppf(0.975, dof))
    ci = tuple((float(c - t * s), float(c + t * s)) for c, s in zip(coef, se, strict=True))
    return LinearFit(tuple(float(c) for c in coef), tuple(float(s) for s in se), ci, dof, float(s2), sse, n)


def r2_score(y: Sequence[float] | np.ndarray, y_hat: Sequence[float] | np.ndarray) -> float | None:
    """``1 - SSE/SST``, SST about the mean of ``y``; None for fewer than two points or constant ``y``."""
    Y = np.asarray(y, dtype=float)
    H = np.asarray(y_hat, dtype=float)
    if Y.size < 2:
        return None
    sst = float(np.sum((Y - Y.mean()) ** 2))
    if sst == 0.0:
        return None
    return 1.0 - float(np.sum((Y - H) ** 2)) / sst


def rmse(y: Sequence[float] | np.ndarray, y_hat: Sequence[float] | np.ndarray) -> float | None:
    """``sqrt(mean((y - y_hat)^2))``; None when empty."""
    Y = np.asarray(y, dtype=float)
    H = np.asarray(y_hat, dtype=float)
    if Y.size == 0:
        return None
    return float(np.sqrt(np.mean((Y - H) ** 2)))


def split_indices(n: int, train_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """A random train/validation split of ``range(n)``: ``floor(train_fraction * n + 0.5)`` points to
    train (43 of 57 at 0.75, as the paper).

    The permutation comes from ``numpy.random.default_rng(seed)``, so a seed gives the same split;
    both lists are returned sorted. ``train_fraction = 1`` keeps every point for training.
    """
    if not 0.0 < train_fraction <= 1.0:
        raise ValueError(f"train fraction must be in (0, 1], got {train_fraction!r}")
    n_train = min(n, max(0, math.floor(train_fraction * n + 0.5)))
    order = np.random.default_rng(seed).permutation(n)
    return sorted(int(i) for i in order[:n_train]), sorted(int(i) for i in order[n_train:])
