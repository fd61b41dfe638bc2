"""The built-in threshold policies: ``wait-all``, ``static`` and the paper's ``dynamic``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from extods.policy.base import DelaySample, PolicyError, ThresholdPolicy, register_policy

__all__ = ["BatchUpdate", "DynamicThreshold", "StaticThreshold", "WaitAll", "load_fit_file"]


def finite_param(policy: str, field: str, value: Any) -> float:
    """``value`` as a finite float, or a one-line ValueError naming the policy and parameter."""
    try:
        if isinstance(value, bool):
            raise TypeError
        out = float(value)
    except (TypeError, ValueError):
        raise PolicyError(f"policy {policy!r}: {field} must be a number, got {value!r}") from None
    if not math.isfinite(out):
        raise PolicyError(f"policy {policy!r}: {field} must be finite, got {value!r}")
    return out


def _positive(policy: str, field: str, value: Any) -> float:
    out = finite_param(policy, field, value)
    if out <= 0.0:
        raise PolicyError(f"policy {policy!r}: {field} must be > 0, got {value!r}")
    return out


@register_policy
class WaitAll(ThresholdPolicy):
    """Wait for every area ("No Thr"); ``ceiling_s`` only keeps a lost packet from deadlocking the run."""

    name = "wait-all"
    waits_for_all = True

    def __init__(self, ceiling_s: float = 30.0) -> None:
        self.ceiling_s: float = _positive(self.name, "ceiling_s", ceiling_s)

    def threshold_s(self, k: int) -> float:
        return self.ceiling_s


@register_policy
class StaticThreshold(ThresholdPolicy):
    """The same window ``threshold_s`` in every iteration."""

    name = "static"

    def __init__(self, threshold_s: float) -> None:
        self._threshold_s: float = _positive(self.name, "threshold_s", threshold_s)

    def threshold_s(self, k: int) -> float:
        return self._threshold_s

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "threshold_s": self._threshold_s}


FiniteFloat = Annotated[float, Field(strict=True, allow_inf_nan=False)]


class _FitFile(BaseModel):
    """The part of a fit.json the dynamic policy reads (other keys, e.g. fit statistics, are ignored)."""

    model_config = ConfigDict(extra="ignore")
    alpha: FiniteFloat
    beta: FiniteFloat


def load_fit_file(path: str | Path) -> tuple[float, float]:
    """``(alpha, beta)`` from a JSON object file; ValueError naming the file and key otherwise."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise PolicyError(f"fit file {path}: cannot read: {reason}") from None
    try:
        fit = _FitFile.model_validate_json(text)
    except ValidationError as exc:
        err = exc.errors()[0]
        if err["type"] == "json_invalid":
            raise PolicyError(f"fit file {path}: not valid JSON ({err.get('ctx', {}).get('error', '')})") from None
        key = ".".join(str(part) for part in err["loc"])
        if not key:
            raise PolicyError(f"fit file {path}: must be a JSON object with keys alpha and beta") from None
        got = "" if err["type"] == "missing" else f", got {err['input']!r}"
        raise PolicyError(f"fit file {path}: key {key!r}: {err['msg'].lower()}{got}") from None
    return fit.alpha, fit.beta


@dataclass(frozen=True, slots=True)
class BatchUpdate:
    """One closed batch that had samples: what it was computed from and what it set."""

    batch: int  # 0 for the batch starting at the first iteration seen
    first_iteration: int  # first iteration of the batch
    applies_from: int  # first iteration that uses the new threshold
    area: int  # A_max: the area with the largest mean d_s in the batch
    n_samples: int  # samples of A_max in the batch
    rtt_p_s: float  # percentile of A_max's rtt_s in the batch
    t_lo_p_s: float  # percentile of A_max's t_lo_s in the batch
    threshold_s: float  # the new threshold, after clipping


@register_policy
class DynamicThreshold(ThresholdPolicy):
    """The paper's adaptive threshold: refit every ``batch`` iterations from the slowest area.

    Batches are counted from the first iteration the policy sees (``k0``: the first ``k`` given to any
    method, normally ``threshold_s(k0)``): batch ``b`` holds iterations ``k0 + b*batch`` to
    ``k0 + (b+1)*batch - 1``. Batch ``b`` closes on ``iteration_ended`` of its last iteration (an
    ``iteration_ended(k)`` past several unclosed batches closes them all in order). On closing, with
    the samples whose ``iteration`` lies in the batch (on time and late alike):

    - ``A_max`` = the area with the largest mean ``d_s`` (ties: the lowest area number);
    - ``thr = clip(alpha * P(rtt_s) + beta * P(t_lo_s), min_s, max_s)``, P the ``percentile``-th
      percentile (``numpy.percentile``, linear interpolation) of A_max's samples in the batch;
    - the new threshold applies from ``threshold_s(k + 1)``; a batch without samples keeps the
      previous threshold.

    A sample for an iteration whose batch has closed (or that precedes ``k0``) is ignored and counted
    in :attr:`late_ignored`; one for an open batch counts there, even if it arrived after its own
    iteration's window. A repeated ``(area, iteration)`` replaces the earlier sample. Lost updates
    carry no measurement; they are counted in :attr:`lost` and do not enter the fit.

    :attr:`history` lists ``(iteration, threshold_s)`` at ``k0`` (with ``thr0_s``) and at every
    iteration from which the threshold differs from the one before; :attr:`updates` records every
    batch computation, also those that set the same value.

    ``fit_file`` names a JSON file with keys ``alpha`` and ``beta`` (e.g. from the threshold
    regression); its values override the ``alpha`` and ``beta`` parameters.
    """

    name = "dynamic"

    def __init__(
        self,
        thr0_s: float = 0.20,
        batch: int = 5,
        percentile: float = 90.0,
        alpha: float = 1.27,
        beta: float = 0.92,
        min_s: float = 0.0,
        max_s: float = 30.0,
        fit_file: str | None = None,
    ) -> None:
        n = self.name
        if isinstance(batch, bool) or not isinstance(batch, int | float) or batch != int(batch) or batch < 1:
            raise PolicyError(f"policy {n!r}: batch must be an integer >= 1, got {batch!r}")
        self.batch: int = int(batch)
        self.percentile: float = finite_param(n, "percentile", percentile)
        if not 0.0 <= self.percentile <= 100.0:
            raise PolicyError(f"policy {n!r}: percentile must be in [0, 100], got {percentile!r}")
        self.min_s: float = finite_param(n, "min_s", min_s)
        self.max_s: float = _positive(n, "max_s", max_s)
        if self.min_s < 0.0 or self.min_s > self.max_s:
            raise PolicyError(f"policy {n!r}: need 0 <= min_s <= max_s, got min_s={min_s!r}, max_s={max_s!r}")
        self.thr0_s: float = _positive(n, "thr0_s", thr0_s)
        if not self.min_s <= self.thr0_s <= self.max_s:
            raise PolicyError(
                f"policy {n!r}: thr0_s={thr0_s!r} is outside [min_s, max_s] = [{self.min_s}, {self.max_s}]"
            )
        self.fit_file: str | None = None if fit_file is None else str(fit_file)
        if self.fit_file is not None:
            alpha, beta = load_fit_file(self.fit_file)
        self.alpha: float = finite_param(n, "alpha", alpha)
        self.beta: float = finite_param(n, "beta", beta)

        self.history: list[tuple[int, float]] = []
        self.updates: list[BatchUpdate] = []
        self.late_ignored: int = 0
        self.lost: int = 0
        self._thr_s: float = self.thr0_s
        self._k0: int | None = None
        self._closed: int = -1  # highest closed batch index
        self._open: dict[int, dict[tuple[int, int], DelaySample]] = {}

    # --- driving ---------------------------------------------------------------------------------

    def threshold_s(self, k: int) -> float:
        self._start(k)
        return self._thr_s

    def observe(self, sample: DelaySample) -> None:
        self._start(sample.iteration)
        b = self._batch_of(sample.iteration)
        if b <= self._closed:
            self.late_ignored += 1
            return
        self._open.setdefault(b, {})[(sample.area, sample.iteration)] = sample

    def observe_lost(self, area: int, k: int) -> None:
        self._start(k)
        self.lost += 1

    def iteration_ended(self, k: int) -> None:
        self._start(k)
        last_full = self._batch_of(k + 1) - 1  # batches whose last iteration is <= k
        before_s = self._thr_s
        for b in range(self._closed + 1, last_full + 1):
            self._close(b, applies_from=k + 1)
        if self._thr_s != before_s:
            self.history.append((k + 1, self._thr_s))

    # --- inspection ------------------------------------------------------------------------------

    @property
    def current_s(self) -> float:
        """The threshold the next ``threshold_s`` call returns."""
        return self._thr_s

    @property
    def first_iteration(self) -> int | None:
        """``k0``, the first iteration seen; ``None`` before any call."""
        return self._k0

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "thr0_s": self.thr0_s,
            "batch": self.batch,
            "percentile": self.percentile,
            "alpha": self.alpha,
            "beta": self.beta,
            "min_s": self.min_s,
            "max_s": self.max_s,
            "fit_file": self.fit_file,
        }

    # --- internals -------------------------------------------------------------------------------

    def _start(self, k: int) -> None:
        if self._k0 is None:
            self._k0 = int(k)
            self.history.append((self._k0, self._thr_s))

    def _batch_of(self, k: int) -> int:
        assert self._k0 is not None
        return (k - self._k0) // self.batch  # negative before k0: treated as closed

    def _close(self, b: int, applies_from: int) -> None:
        self._closed = b
        samples = self._open.pop(b, {})
        if not samples:
            return
        by_area: dict[int, list[DelaySample]] = {}
        for s in samples.values():
            by_area.setdefault(s.area, []).append(s)
        # iterate in area order so max() keeps the lowest area number on a tie
        a_max = max(sorted(by_area), key=lambda a: float(np.mean([s.d_s for s in by_area[a]])))
        chosen = by_area[a_max]
        rtt_p_s = float(np.percentile([s.rtt_s for s in chosen], self.percentile))
        t_lo_p_s = float(np.percentile([s.t_lo_s for s in chosen], self.percentile))
        thr_s = float(min(max(self.alpha * rtt_p_s + self.beta * t_lo_p_s, self.min_s), self.max_s))
        assert self._k0 is not None
        self.updates.append(
            BatchUpdate(
                batch=b,
                first_iteration=self._k0 + b * self.batch,
                applies_from=applies_from,
                area=a_max,
                n_samples=len(chosen),
                rtt_p_s=rtt_p_s,
                t_lo_p_s=t_lo_p_s,
                threshold_s=thr_s,
            )
        )
        self._thr_s = thr_s
