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
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from extods.operation.ac_check import ACResult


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
