"""The day's metrics of a PV strategy, from its AC solves (issue 12, item 5; docs/operation.md "Baselines").

Per period (one :class:`~extods.operation.ac_check.ACResult`):

- ``nodes_outside``: phase nodes of the feeder model with |V| outside the band (default [0.95, 1.05] pu);
- ``objective``: sum over those nodes of (|V| - 1)^2, |V| from OpenDSS (the OPF's objective, measured in AC);
- ``curtailed_kwh``: (available power, capped at each unit's kVA rating, minus produced) x the period's hours;
- ``reactive_kvarh``: sum over the units of |Q| x the period's hours (absolute: absorbing counts too).

Over the day the counts and energies add up (``node_periods_outside`` is the sum of ``nodes_outside``), the
voltage extremes are the day's. The same functions serve the baselines and the DOPF's applied setpoints.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from extods.operation.ac_check import ACResult

STRATEGIES = ("no-control", "volt-var", "dopf")  # operation_summary.json's "strategies", in order


@dataclass(frozen=True)
class PeriodMetrics:
    """One strategy in one period."""

    period: int
    v_min_pu: float
    v_max_pu: float
    nodes_outside: int
    objective: float
    curtailed_kwh: float
    reactive_kvarh: float


def period_metrics(ac: ACResult, *, period: int, period_s: float) -> PeriodMetrics:
    """The metrics of one AC solve of a period of ``period_s`` seconds."""
    hours = period_s / 3600.0
    return PeriodMetrics(
        period=period,
        v_min_pu=float(ac.v_min_pu),
        v_max_pu=float(ac.v_max_pu),
        nodes_outside=int(ac.nodes_outside),
        objective=float(sum((v - 1.0) ** 2 for v in ac.v_pu.values())),
        curtailed_kwh=float(ac.curtailed_kw) * hours,
        reactive_kvarh=float(sum(abs(q) for q in ac.pv_kvar.values())) * hours,
    )


@dataclass(frozen=True)
class StrategyMetrics:
    """One strategy over the periods run, with its per-period values (the voltage envelope of the figures)."""

    strategy: str
    periods: int
    node_periods_outside: int
    objective: float
    curtailed_kwh: float
    reactive_kvarh: float
    v_min_pu: float
    v_max_pu: float
    per_period: tuple[PeriodMetrics, ...] = ()

    @property
    def envelope(self) -> list[tuple[int, float, float]]:
        """(period, v_min_pu, v_max_pu) per period."""
        return [(m.period, m.v_min_pu, m.v_max_pu) for m in self.per_period]

    def as_dict(self, *, per_period: bool = False) -> dict[str, Any]:
        """The JSON form (the keys of operation_summary.json's ``strategies`` entries)."""
        out: dict[str, Any] = {
            "periods": self.periods,
            "node_periods_outside": self.node_periods_outside,
            "objective": self.objective,
            "curtailed_kwh": self.curtailed_kwh,
            "reactive_kvarh": self.reactive_kvarh,
            "v_min_pu": self.v_min_pu,
            "v_max_pu": self.v_max_pu,
        }
        if per_period:
            out["per_period"] = [vars(m) for m in self.per_period]
        return out


def day_metrics(strategy: str, periods: Iterable[PeriodMetrics]) -> StrategyMetrics:
    """Add a strategy's periods up (periods whose solve failed are simply not in ``periods``)."""
    rows: Sequence[PeriodMetrics] = tuple(periods)
    finite = [m for m in rows if math.isfinite(m.v_min_pu)]
    return StrategyMetrics(
        strategy=strategy,
        periods=len(rows),
        node_periods_outside=sum(m.nodes_outside for m in rows),
        objective=float(sum(m.objective for m in rows)),
        curtailed_kwh=float(sum(m.curtailed_kwh for m in rows)),
        reactive_kvarh=float(sum(m.reactive_kvarh for m in rows)),
        v_min_pu=min((m.v_min_pu for m in finite), default=math.nan),
        v_max_pu=max((m.v_max_pu for m in finite), default=math.nan),
        per_period=tuple(rows),
    )


def _finite(values: Iterable[float]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def strategy_metrics(rows: Sequence[Any], name: str) -> dict[str, Any]:
    """The day's metrics of one strategy (issue item 5, ``day_metrics``): node-periods
    outside the band, the AC objective sum (|V| - 1)^2 over the day, curtailed PV energy, reactive energy; the
    extreme voltages. Periods whose AC solve failed are not counted."""
    periods = [PeriodMetrics(period=int(r.period), v_min_pu=s.v_min_pu, v_max_pu=s.v_max_pu,
                             nodes_outside=s.nodes_outside, objective=s.objective, curtailed_kwh=s.curtailed_kwh,
                             reactive_kvarh=s.reactive_kvarh)
               for r in rows if (s := r.strategies.get(name)) is not None and s.ok]
    out = day_metrics(name, periods).as_dict()
    if not periods:
        out.update({k: None for k in ("objective", "curtailed_kwh", "reactive_kvarh", "v_min_pu", "v_max_pu")})
    return out


def warm_start_stats(iterations: Sequence[int], cold: Sequence[int] | None = None) -> dict[str, Any]:
    """Medians over the periods after the first (the first has nothing to start from)."""
    after = [float(i) for i in iterations[1:]]
    out: dict[str, Any] = {
        "iterations_first": int(iterations[0]) if iterations else None,
        "iterations_median": float(np.median(after)) if after else None,
        "iterations_mean": float(np.mean(after)) if after else None,
        "iterations_total": int(sum(iterations)),
    }
    if cold is not None:
        cold_after = [float(i) for i in cold[1:]]
        out["cold_iterations_median"] = float(np.median(cold_after)) if cold_after else None
        out["cold_iterations_total"] = int(sum(cold))
        if out["iterations_median"] is not None and out["cold_iterations_median"]:
            out["median_ratio"] = out["iterations_median"] / out["cold_iterations_median"]
    return out


def day_summary(rows: Sequence[Any], *, settings: Mapping[str, Any], cold_iterations: Sequence[int] | None = None,
                corrections: Sequence[float] = ()) -> dict[str, Any]:
    """The day's part of operation_summary.json (everything periods.csv adds up to)."""
    iterations = [int(r.iterations) for r in rows]
    gaps = _finite((r.objective - r.centralized_objective) / abs(r.centralized_objective)
                   for r in rows if r.converged and math.isfinite(r.objective)
                   and math.isfinite(r.centralized_objective) and r.centralized_objective != 0)
    strategies = {name: strategy_metrics(rows, name) for name in STRATEGIES
                  if any(name in r.strategies for r in rows)}
    out: dict[str, Any] = {
        **settings,
        "periods_run": len(rows),
        "converged_periods": sum(1 for r in rows if r.converged),
        "fallback_periods": {k: sum(1 for r in rows if r.fallback_used == k) for k in ("hold", "volt-var")},
        "periods_with_missing_areas": sum(1 for r in rows if r.missing_areas),
        "total_time_s": float(sum(r.total_time_s for r in rows)),
        "objective_gap_rel_median": float(np.median(gaps)) if gaps else None,
        "objective_gap_rel_max": float(max(gaps, key=abs)) if gaps else None,
        "strategies": strategies,
        "warm_start": {"enabled": bool(settings.get("warm_start", True)), **warm_start_stats(iterations,
                                                                                             cold_iterations)},
    }
    if corrections:
        out["ac_correction_max_offset"] = {"first": float(corrections[0]), "last": float(corrections[-1])}
    dopf, vv = strategies.get("dopf"), strategies.get("volt-var")
    if dopf and vv and dopf["objective"] is not None and vv["objective"] is not None:
        out["dopf_vs_volt_var"] = {
            "node_periods_outside": [dopf["node_periods_outside"], vv["node_periods_outside"]],
            "objective": [dopf["objective"], vv["objective"]],
            "fewer_outside": dopf["node_periods_outside"] < vv["node_periods_outside"],
            "lower_objective": dopf["objective"] < vv["objective"],
        }
    return out
