"""Delay and compute-time distributions: sample one value from a caller-owned generator, know the mean.

Every distribution clips its samples to ``[min_s, max_s]`` (``min_s`` defaults to 0, so a delay is
never negative; ``max_s`` defaults to no upper bound): a draw outside is replaced by the bound, so
each sample consumes a fixed amount of randomness. :attr:`Distribution.mean_s` is the exact mean of
the *clipped* variable, computed in closed form (or over the samples for an empirical one), so a
sample mean over many draws converges to it.

``scaled(f)`` is the distribution of ``f * X``: every location, scale and bound is multiplied by ``f``
(shape parameters such as the lognormal ``sigma`` stay), which is how a campaign sweeps RTT and Tlo
levels without editing files.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Constant", "Distribution", "Empirical", "LogNormal", "Normal", "Uniform"]

_SQRT2 = math.sqrt(2.0)
_SQRT2PI = math.sqrt(2.0 * math.pi)


def _phi(z: float) -> float:
    """Standard normal density (0 at +-inf)."""
    return 0.0 if math.isinf(z) else math.exp(-0.5 * z * z) / _SQRT2PI


def _cdf(z: float) -> float:
    """Standard normal distribution function (exact limits at +-inf)."""
    return 0.5 * math.erfc(-z / _SQRT2)


def _check_bounds(name: str, min_s: float, max_s: float | None) -> None:
    if not math.isfinite(min_s) or min_s < 0:
        raise ValueError(f"{name}: min_s must be finite and >= 0 (value {min_s!r})")
    if max_s is not None and (not math.isfinite(max_s) or max_s < min_s):
        raise ValueError(f"{name}: max_s must be finite and >= min_s={min_s} (value {max_s!r})")


def _check_finite(name: str, **values: float) -> None:
    for key, value in values.items():
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"{name}: {key} must be finite and >= 0 (value {value!r})")


@dataclass(frozen=True, slots=True)
class Distribution(abc.ABC):
    """A non-negative random duration in seconds, clipped to ``[min_s, max_s]``."""

    min_s: float = field(default=0.0, kw_only=True)
    max_s: float | None = field(default=None, kw_only=True)

    kind: str = field(default="", init=False, repr=False)

    @abc.abstractmethod
    def _draw(self, rng: np.random.Generator) -> float:
        """One unclipped draw."""

    @abc.abstractmethod
    def _clipped_mean(self, lo: float, hi: float) -> float:
        """E[clip(X, lo, hi)] for the unclipped variable X (hi may be +inf)."""

    @abc.abstractmethod
    def _scaled(self, factor: float) -> Distribution:
        """The same family with every location and scale parameter times ``factor``."""

    @abc.abstractmethod
    def _params(self) -> dict[str, Any]:
        """The family's own parameters, for :meth:`describe`."""

    def sample(self, rng: np.random.Generator) -> float:
        """One clipped draw, seconds."""
        x = self._draw(rng)
        if x < self.min_s:
            return self.min_s
        if self.max_s is not None and x > self.max_s:
            return self.max_s
        return x

    def samples(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` clipped draws as an array (for calibration and reports; same law as :meth:`sample`)."""
        return np.array([self.sample(rng) for _ in range(n)], dtype=float)

    @property
    def mean_s(self) -> float:
        """The exact mean of the clipped variable, seconds."""
        hi = math.inf if self.max_s is None else self.max_s
        return self._clipped_mean(self.min_s, hi)

    def scaled(self, factor: float) -> Distribution:
        """The distribution of ``factor * X`` (bounds scaled too); ``factor`` must be > 0."""
        if not math.isfinite(factor) or factor <= 0:
            raise ValueError(f"scale factor must be finite and > 0 (value {factor!r})")
        if factor == 1.0:
            return self
        return self._scaled(factor)

    def _scaled_bounds(self, factor: float) -> dict[str, Any]:
        return {"min_s": self.min_s * factor, "max_s": None if self.max_s is None else self.max_s * factor}

    def describe(self) -> dict[str, Any]:
        """JSON-serialisable: family, parameters as the file spells them, bounds, ``expected_s`` (clipped mean)."""
        out: dict[str, Any] = {"dist": self.kind, **self._params(), "min_s": self.min_s}
        if self.max_s is not None:
            out["max_s"] = self.max_s
        out["expected_s"] = self.mean_s
        return out


@dataclass(frozen=True, slots=True)
class Constant(Distribution):
    """Always ``value_s`` (then clipped)."""

    value_s: float = 0.0
    kind: str = field(default="constant", init=False, repr=False)

    def __post_init__(self) -> None:
        _check_finite("constant", value_s=self.value_s)
        _check_bounds("constant", self.min_s, self.max_s)

    def _draw(self, rng: np.random.Generator) -> float:
        return self.value_s

    def _clipped_mean(self, lo: float, hi: float) -> float:
        return min(max(self.value_s, lo), hi)

    def _scaled(self, factor: float) -> Distribution:
        return Constant(self.value_s * factor, **self._scaled_bounds(factor))

    def _params(self) -> dict[str, Any]:
        return {"value_s": self.value_s}


@dataclass(frozen=True, slots=True)
class Uniform(Distribution):
    """Uniform on ``[low_s, high_s]``."""

    low_s: float
    high_s: float
    kind: str = field(default="uniform", init=False, repr=False)

    def __post_init__(self) -> None:
        _check_finite("uniform", low_s=self.low_s, high_s=self.high_s)
        if self.high_s < self.low_s:
            raise ValueError(f"uniform: high_s must be >= low_s={self.low_s} (value {self.high_s!r})")
        _check_bounds("uniform", self.min_s, self.max_s)

    def _draw(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(self.low_s, self.high_s))

    def _clipped_mean(self, lo: float, hi: float) -> float:
        a, b = self.low_s, self.high_s
        if b == a:
            return min(max(a, lo), hi)
        width = b - a
        below = max(0.0, min(lo, b) - a) / width  # P(X < lo)
        above = max(0.0, b - max(hi, a)) / width  # P(X > hi)
        m_lo, m_hi = max(a, lo), min(b, hi)
        middle = (m_hi * m_hi - m_lo * m_lo) / (2.0 * width) if m_hi > m_lo else 0.0
        return lo * below + (hi * above if above > 0 else 0.0) + middle

    def _scaled(self, factor: float) -> Distribution:
        return Uniform(self.low_s * factor, self.high_s * factor, **self._scaled_bounds(factor))

    def _params(self) -> dict[str, Any]:
        return {"low_s": self.low_s, "high_s": self.high_s}


@dataclass(frozen=True, slots=True)
class Normal(Distribution):
    """Gaussian with mean ``mu_s`` and standard deviation ``sigma_s``, clipped (at 0 by default)."""

    mu_s: float
    sigma_s: float
    kind: str = field(default="normal", init=False, repr=False)

    def __post_init__(self) -> None:
        _check_finite("normal", mean_s=self.mu_s, std_s=self.sigma_s)
        _check_bounds("normal", self.min_s, self.max_s)

    def _draw(self, rng: np.random.Generator) -> float:
        return float(rng.normal(self.mu_s, self.sigma_s))

    def _clipped_mean(self, lo: float, hi: float) -> float:
        m, s = self.mu_s, self.sigma_s
        if s == 0:
            return min(max(m, lo), hi)
        alpha = (lo - m) / s
        beta = (hi - m) / s if math.isfinite(hi) else math.inf
        p_lo, p_hi = _cdf(alpha), 1.0 - _cdf(beta)
        inside = m * (_cdf(beta) - p_lo) + s * (_phi(alpha) - _phi(beta))
        return lo * p_lo + (hi * p_hi if p_hi > 0 else 0.0) + inside

    def _scaled(self, factor: float) -> Distribution:
        return Normal(self.mu_s * factor, self.sigma_s * factor, **self._scaled_bounds(factor))

    def _params(self) -> dict[str, Any]:
        return {"mean_s": self.mu_s, "std_s": self.sigma_s}


@dataclass(frozen=True, slots=True)
class LogNormal(Distribution):
    """``exp(N(ln median_s, sigma^2))``: right-skewed, like cellular delays. Mean ``median_s * exp(sigma^2/2)``."""

    median_s: float
    sigma: float
    kind: str = field(default="lognormal", init=False, repr=False)

    def __post_init__(self) -> None:
        if not math.isfinite(self.median_s) or self.median_s <= 0:
            raise ValueError(f"lognormal: median_s must be finite and > 0 (value {self.median_s!r})")
        _check_finite("lognormal", sigma=self.sigma)
        _check_bounds("lognormal", self.min_s, self.max_s)

    @classmethod
    def from_mean(cls, mean_s: float, sigma: float, *, min_s: float = 0.0, max_s: float | None = None) -> LogNormal:
        """The lognormal whose (unclipped) mean is ``mean_s``."""
        if not math.isfinite(mean_s) or mean_s <= 0:
            raise ValueError(f"lognormal: mean_s must be finite and > 0 (value {mean_s!r})")
        return cls(mean_s * math.exp(-0.5 * sigma * sigma), sigma, min_s=min_s, max_s=max_s)

    def _draw(self, rng: np.random.Generator) -> float:
        return float(rng.lognormal(math.log(self.median_s), self.sigma))

    def _clipped_mean(self, lo: float, hi: float) -> float:
        mu, s = math.log(self.median_s), self.sigma
        if s == 0:
            return min(max(self.median_s, lo), hi)
        z_lo = (math.log(lo) - mu) / s if lo > 0 else -math.inf
        z_hi = (math.log(hi) - mu) / s if math.isfinite(hi) else math.inf
        p_lo, p_hi = _cdf(z_lo), 1.0 - _cdf(z_hi)
        # E[X; lo < X < hi] = exp(mu + s^2/2) * (Phi(z_hi - s) - Phi(z_lo - s))
        inside = math.exp(mu + 0.5 * s * s) * (_cdf(z_hi - s) - _cdf(z_lo - s))
        return lo * p_lo + (hi * p_hi if p_hi > 0 else 0.0) + inside

    def _scaled(self, factor: float) -> Distribution:
        return LogNormal(self.median_s * factor, self.sigma, **self._scaled_bounds(factor))

    def _params(self) -> dict[str, Any]:
        return {"median_s": self.median_s, "sigma": self.sigma}


@dataclass(frozen=True, slots=True, eq=False)
class Empirical(Distribution):
    """Resamples recorded values with replacement (``origin`` says where they came from, for reports)."""

    values_s: np.ndarray
    origin: str | None = None
    kind: str = field(default="empirical", init=False, repr=False)

    def __post_init__(self) -> None:
        values = np.array(self.values_s, dtype=float).reshape(-1)
        if values.size == 0:
            raise ValueError("empirical: needs at least one sample")
        bad = values[~np.isfinite(values) | (values < 0)]
        if bad.size:
            raise ValueError(f"empirical: samples must be finite and >= 0 (value {float(bad[0])!r})")
        values.setflags(write=False)
        object.__setattr__(self, "values_s", values)
        _check_bounds("empirical", self.min_s, self.max_s)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Empirical):
            return NotImplemented
        return (self.min_s, self.max_s, self.origin) == (other.min_s, other.max_s, other.origin) and bool(
            np.array_equal(self.values_s, other.values_s)
        )

    def __hash__(self) -> int:
        return hash((self.kind, self.min_s, self.max_s, self.origin, self.values_s.tobytes()))

    def _draw(self, rng: np.random.Generator) -> float:
        return float(self.values_s[rng.integers(self.values_s.size)])

    def _clipped_mean(self, lo: float, hi: float) -> float:
        return float(np.mean(np.clip(self.values_s, lo, hi)))

    def _scaled(self, factor: float) -> Distribution:
        return Empirical(self.values_s * factor, self.origin, **self._scaled_bounds(factor))

    def _params(self) -> dict[str, Any]:
        out: dict[str, Any] = {"n_samples": int(self.values_s.size)}
        if self.origin is not None:
            out["file"] = self.origin
        if self.values_s.size <= 32:
            out["samples_s"] = [float(v) for v in self.values_s]
        return out
