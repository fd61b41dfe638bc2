"""The day's metrics of a PV strategy, from its AC solves (issue 12 item 5, issue 20 item 4; docs/operation.md
"Baselines and metrics").

Per period (one :class:`~extods.operation.ac_check.ACResult`):

- ``nodes_outside``: phase nodes of the feeder model with |V| outside the band (default [0.95, 1.05] pu);
- ``worst_violation_pu``: the largest distance of a node's |V| outside the band (0 when none is);
- ``objective``: sum over those nodes of (|V| - 1)^2, |V| from OpenDSS (the OPF's objective, measured in AC);
- ``available_kwh``: the units' available power, each capped at its kVA rating, x the period's hours;
- ``curtailed_kwh``: (available power, capped at each unit's kVA rating, minus produced) x the period's hours;
- ``reactive_kvarh``: sum over the units of |Q| x the period's hours (absolute: absorbing counts too);
- ``losses_kwh``: the network's losses in OpenDSS (Circuit.Losses) x the period's hours;
- ``tap_operations``: tap steps every regulator moved since the strategy's previous period (the first period:
  since the feeder file's taps), from the tap positions the AC solve reports (:class:`TapCounter`).

Over the day the counts and energies add up (``node_periods_outside`` is the sum of ``nodes_outside``), the
voltage extremes and the worst violation are the day's, and ``curtailed_percent`` is 100 x curtailed /
available energy. The same functions serve the baselines and the DOPF's applied setpoints.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # the metrics need no OpenDSS themselves
    from extods.operation.ac_check import ACResult

#: operation_summary.json's "strategies", in order: the baselines (extods.operation.baselines), then the DOPF
STRATEGIES = ("no-control", "volt-var", "volt-watt", "pf-0.95-absorbing", "dopf")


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
    worst_violation_pu: float = 0.0
    available_kwh: float = 0.0
    losses_kwh: float = math.nan
    tap_operations: int = 0
    regulators: int = 0  # regulators the AC model has (0: the feeder has none, tap operations are n/a)
    taps_controlled: bool = False  # their RegControls were enabled (else the taps are held fixed)


class TapCounter:
    """Tap-changer operations per strategy: how many tap steps each regulator moved between a strategy's
    consecutive AC solves, from the taps the solves report (``ACResult.tap_ratios_pu`` over the regulator's
    ``tap_steps_pu``; the first solve against ``initial``, the feeder file's taps). Taps held fixed give 0."""

    def __init__(self, initial: Mapping[str, float] | None = None) -> None:
        self.initial = dict(initial or {})
        self.last: dict[str, dict[str, float]] = {}

    def operations(self, strategy: str, ratios: Mapping[str, float], steps: Mapping[str, float]) -> int:
        before = self.last.get(strategy, self.initial)
        self.last[strategy] = dict(ratios)
        return int(sum(round(abs(r - before.get(name, r)) / steps[name]) for name, r in ratios.items()
                       if steps.get(name, 0.0) > 0))


def period_metrics(ac: ACResult, *, period: int, period_s: float, tap_operations: int = 0) -> PeriodMetrics:
    """The metrics of one AC solve of a period of ``period_s`` seconds (``tap_operations``: from a
    :class:`TapCounter`; 0 when the caller counts none)."""
    hours = period_s / 3600.0
    return PeriodMetrics(
        period=period,
        v_min_pu=float(ac.v_min_pu),
        v_max_pu=float(ac.v_max_pu),
        nodes_outside=int(ac.nodes_outside),
        objective=float(sum((v - 1.0) ** 2 for v in ac.v_pu.values())),
        curtailed_kwh=float(ac.curtailed_kw) * hours,
        reactive_kvarh=float(sum(abs(q) for q in ac.pv_kvar.values())) * hours,
        worst_violation_pu=float(ac.worst_violation_pu),
        available_kwh=float(ac.available_kw) * hours,
        losses_kwh=float(ac.losses_kw) * hours,
        tap_operations=int(tap_operations),
        regulators=len(ac.tap_ratios_pu),
        taps_controlled=bool(ac.taps_controlled),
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
    worst_violation_pu: float = 0.0
    available_kwh: float = 0.0
    losses_kwh: float = 0.0
    tap_operations: int = 0
    regulators: int = 0
    taps_controlled: bool = False

    @property
    def envelope(self) -> list[tuple[int, float, float]]:
        """(period, v_min_pu, v_max_pu) per period."""
        return [(m.period, m.v_min_pu, m.v_max_pu) for m in self.per_period]

    @property
    def curtailed_percent(self) -> float | None:
        """Curtailed energy in % of the available PV energy (None when none was available)."""
        return 100.0 * self.curtailed_kwh / self.available_kwh if self.available_kwh > 0 else None

    def as_dict(self, *, per_period: bool = False) -> dict[str, Any]:
        """The JSON form (the keys of operation_summary.json's ``strategies`` entries)."""
        out: dict[str, Any] = {
            "periods": self.periods,
            "node_periods_outside": self.node_periods_outside,
            "worst_violation_pu": self.worst_violation_pu,
            "objective": self.objective,
            "available_pv_kwh": self.available_kwh,
            "curtailed_kwh": self.curtailed_kwh,
            "curtailed_percent": self.curtailed_percent,
            "reactive_kvarh": self.reactive_kvarh,
            "losses_kwh": self.losses_kwh if math.isfinite(self.losses_kwh) else None,
            "tap_operations": self.tap_operations if self.regulators else None,
            "regulators": self.regulators,
            "taps_controlled": self.taps_controlled,
            "v_min_pu": self.v_min_pu,
            "v_max_pu": self.v_max_pu,
        }
        if per_period:
            out["per_period"] = [vars(m) for m in self.per_period]
        return out


def _min(a: float, b: float) -> float:
    return b if not math.isfinite(a) else a if not math.isfinite(b) else min(a, b)


def _max(a: float, b: float) -> float:
    return b if not math.isfinite(a) else a if not math.isfinite(b) else max(a, b)


def add_period(total: StrategyMetrics | None, m: PeriodMetrics, *, strategy: str = "",
               keep: bool = True) -> StrategyMetrics:
    """``total`` with one more period ``m`` (None: the first); ``keep``: also keep ``m`` in ``per_period``."""
    t = total or StrategyMetrics(strategy=strategy, periods=0, node_periods_outside=0, objective=0.0,
                                 curtailed_kwh=0.0, reactive_kvarh=0.0, v_min_pu=math.nan, v_max_pu=math.nan)
    return replace(
        t, periods=t.periods + 1, node_periods_outside=t.node_periods_outside + m.nodes_outside,
        objective=t.objective + m.objective, curtailed_kwh=t.curtailed_kwh + m.curtailed_kwh,
        reactive_kvarh=t.reactive_kvarh + m.reactive_kvarh, v_min_pu=_min(t.v_min_pu, m.v_min_pu),
        v_max_pu=_max(t.v_max_pu, m.v_max_pu), per_period=(*t.per_period, m) if keep else (),
        worst_violation_pu=max(t.worst_violation_pu, m.worst_violation_pu),
        available_kwh=t.available_kwh + m.available_kwh, losses_kwh=t.losses_kwh + m.losses_kwh,
        tap_operations=t.tap_operations + m.tap_operations, regulators=max(t.regulators, m.regulators),
        taps_controlled=t.taps_controlled or m.taps_controlled)


def day_metrics(strategy: str, periods: Iterable[PeriodMetrics]) -> StrategyMetrics:
    """Add a strategy's periods up (periods whose solve failed are simply not in ``periods``)."""
    total = StrategyMetrics(strategy=strategy, periods=0, node_periods_outside=0, objective=0.0, curtailed_kwh=0.0,
                            reactive_kvarh=0.0, v_min_pu=math.nan, v_max_pu=math.nan)
    for m in periods:
        total = add_period(total, m)
    return total


class DayTotals:
    """Every strategy's day so far, added up period by period in constant memory (a ``--serve`` day runs for
    months; periods.csv and strategies.csv keep the per-period values)."""

    def __init__(self) -> None:
        self.totals: dict[str, StrategyMetrics] = {}
        self.seen: set[str] = set()  # strategies solved at least once (also when every solve failed)

    def add(self, strategy: str, m: PeriodMetrics | None) -> None:
        """One more period of ``strategy`` (None: its AC solve failed, the period is not counted)."""
        self.seen.add(strategy)
        if m is not None:
            self.totals[strategy] = add_period(self.totals.get(strategy), m, strategy=strategy, keep=False)

    def as_dict(self, names: Sequence[str]) -> dict[str, dict[str, Any]]:
        """operation_summary.json's ``strategies``: those of ``names`` that ran, in that order."""
        return {name: self.totals[name].as_dict() if name in self.totals else _empty(name)
                for name in names if name in self.seen}


def _finite(values: Iterable[float]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def _empty(name: str) -> dict[str, Any]:
    """A strategy every AC solve of which failed: its counts 0, its numbers unknown (null)."""
    out = day_metrics(name, ()).as_dict()
    out.update({k: None for k in ("objective", "curtailed_kwh", "reactive_kvarh", "v_min_pu", "v_max_pu",
                                  "worst_violation_pu", "available_pv_kwh", "losses_kwh", "tap_operations")})
    return out


def strategy_metrics(rows: Sequence[Any], name: str) -> dict[str, Any]:
    """The day's metrics of one strategy from rows that carry their ``strategies`` (``PeriodRow``): what
    :class:`DayTotals` adds up as the day goes. Periods whose AC solve failed are not counted."""
    totals = DayTotals()
    for r in rows:
        s = r.strategies.get(name)
        if s is not None:
            totals.add(name, s.metrics(int(r.period)) if s.ok else None)
    return totals.as_dict([name])[name]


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
                corrections: Sequence[float] = (), totals: DayTotals | None = None) -> dict[str, Any]:
    """The day's part of operation_summary.json (everything periods.csv adds up to); ``totals``: the strategies'
    day as it was added up (else from the rows' own ``strategies``)."""
    iterations = [int(r.iterations) for r in rows]
    gaps = _finite((r.objective - r.centralized_objective) / abs(r.centralized_objective)
                   for r in rows if r.converged and math.isfinite(r.objective)
                   and math.isfinite(r.centralized_objective) and r.centralized_objective != 0)
    strategies = (totals.as_dict(STRATEGIES) if totals is not None else {
        name: strategy_metrics(rows, name) for name in STRATEGIES if any(name in r.strategies for r in rows)})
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
