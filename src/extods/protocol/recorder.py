"""The coordinator's record and statistics emitter: the one interface ``results/`` reads a run through.

The iteration window tells a ``RunRecorder`` what happened (one ``IterationRecord`` per closed window,
one ``AreaIterationRecord`` per (area, k), the per-area tallies and delay samples); nothing outside
``protocol/`` reads the window's or the other components' own state. Two outputs:

- ``drain()``: the records appended since the last call (the trace files, the progress line);
- ``CoordinatorMachine.statistics()``: a frozen ``RunStatistics`` snapshot (per area an
  ``AreaStatistics``) of everything summary.json, setpoints.csv and the setpoint gaps need.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from extods.protocol.events import AreaIterationRecord, IterationRecord
from extods.protocol.status import RunStatus
from extods.protocol.verify import FinalReport

NAN = float("nan")


INFEASIBLE = RunStatus.INFEASIBLE  # the case (or an area's problem) has no feasible point; ended before iterating


@dataclass(frozen=True)
class RunOutcome:
    status: RunStatus  # converged, max_iter, registration_timeout, implausible, inconsistent, policy_error, deadline,
    # infeasible
    iterations: int
    message: str = ""


def mean_finite(values: Iterable[float]) -> float:
    """The mean of the finite values, NaN when there is none."""
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else NAN


RECENT_D = 64  # delay samples D kept per area for ``recent_d`` (the re-broadcast timeout reads the last 10)


@dataclass
class RunningMean:
    """The mean of the finite values added so far, in constant memory (a long ``--serve`` adds forever)."""

    n: int = 0
    total: float = 0.0

    def add(self, value: float) -> None:
        if math.isfinite(value):
            self.n += 1
            self.total += value

    def mean(self) -> float:
        """NaN when no finite value was added."""
        return self.total / self.n if self.n else NAN


@dataclass
class AreaTally:
    """What the recorder counts for one area (mutable, owned by the recorder)."""

    on_time: int = 0
    late: int = 0
    lost: int = 0
    failed: int = 0
    implausible: int = 0  # updates dropped by the verifier
    rebroadcasts: int = 0
    ambiguous: int = 0  # updates of re-broadcast iterations: no delay sample (Karn's rule)
    rtt: RunningMean = field(default_factory=RunningMean)
    t_lo: RunningMean = field(default_factory=RunningMean)
    d: RunningMean = field(default_factory=RunningMean)
    hold: RunningMean = field(default_factory=RunningMean)  # (t3 - t2) - Tlo: the agent's time beyond its solve
    dd: RunningMean = field(default_factory=RunningMean)  # the split by the clock source (estimated or one way)
    du: RunningMean = field(default_factory=RunningMean)
    recent_d: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=RECENT_D))


@dataclass(frozen=True)
class AreaStatistics:
    """One area's share of a run, as summary.json's ``areas`` and the setpoint outputs want it."""

    area: int
    on_time: int
    late: int
    lost: int
    implausible: int
    solve_failed: int
    rebroadcasts: int
    delay_samples_skipped: int
    rtt_mean_s: float
    t_lo_mean_s: float
    d_mean_s: float
    agent_hold_mean_s: float
    clock_offset_s: float
    objective: float  # of the area's last used update (NaN: none yet)
    pv_count: int  # PVs the area's agent reports (its setpoints once it has reported)
    setpoints: tuple[tuple[str, str, float, float], ...]  # (pv, phase, p_kw, q_kvar); () before any update
    clock_offset_bound_s: float | None = None  # the true offset is within clock_offset_s +- this (None: no sample)
    dd_mean_s: float = NAN  # means of the split of the delay samples (as the clock source splits them)
    du_mean_s: float = NAN


@dataclass(frozen=True)
class RunStatistics:
    """A snapshot of a coordinator run (``CoordinatorMachine.statistics()``), read by ``results/``."""

    outcome: RunOutcome | None
    iterations: int  # the outcome's, or the iterations begun so far
    agents_objective: float  # the sum of the areas' reported objectives (NaN before any iteration)
    final_report: FinalReport | None  # the coordinator's own power flow at the final setpoints
    max_primal_residual: float
    max_dual_residual: float
    epsilon: float
    rebroadcast: str
    rebroadcasting: bool
    policy: Mapping[str, Any]
    admm: Mapping[str, object]
    counters: Mapping[str, int]
    started_iterating_at: float | None  # the driver's clock at the first broadcast
    areas: tuple[AreaStatistics, ...]  # in the machine's area order
    clock_source: str = "estimated"  # how dD and dU were split (CoordinatorSettings.clock_source)

    def area(self, area: int) -> AreaStatistics:
        for a in self.areas:
            if a.area == area:
                return a
        raise KeyError(area)


class RunRecorder:
    """Collects the records and per-area tallies the iteration window emits."""

    def __init__(self, areas: Iterable[int]) -> None:
        self.tallies: dict[int, AreaTally] = {a: AreaTally() for a in areas}
        self._iterations: list[IterationRecord] = []
        self._areas: list[AreaIterationRecord] = []
        self._radio_kpis: dict[int, dict[str, float | str]] = {}  # area -> its newest KPIs (bounded: one per area)

    # -- what the window emits -------------------------------------------------------------------
    def iteration(self, record: IterationRecord) -> None:
        self._iterations.append(record)

    def area_record(self, record: AreaIterationRecord) -> None:
        self._areas.append(record)
        if record.kpi:
            self._radio_kpis[record.area] = dict(record.kpi)

    def radio_kpis(self) -> dict[int, dict[str, float | str]]:
        """Per area, the radio KPIs of its newest update that carried any (``extods-agent --kpi-cmd``): the
        accessor for metrics and the status page (``CoordinatorMachine.radio_kpis``)."""
        return {a: dict(v) for a, v in self._radio_kpis.items()}

    def delay_sample(self, area: int, *, rtt_s: float, t_lo_s: float, d_s: float, hold_s: float,
                     dd_s: float | None = None, du_s: float | None = None) -> None:
        t = self.tallies[area]
        if dd_s is not None and du_s is not None:
            t.dd.add(dd_s)
            t.du.add(du_s)
        t.rtt.add(rtt_s)
        t.t_lo.add(t_lo_s)
        t.d.add(d_s)
        t.hold.add(hold_s)
        t.recent_d.append(d_s)

    def count(self, area: int, what: str) -> None:
        """Add one to ``what`` (an ``AreaTally`` counter) of ``area``."""
        t = self.tallies[area]
        setattr(t, what, getattr(t, what) + 1)

    # -- what drivers and the window read ----------------------------------------------------------
    def drain(self) -> tuple[list[IterationRecord], list[AreaIterationRecord]]:
        """The records appended since the last call."""
        its, self._iterations = self._iterations, []
        ars, self._areas = self._areas, []
        return its, ars

    def recent_d(self, area: int, n: int) -> list[float]:
        """The area's last ``n`` (at most ``RECENT_D``) delay samples D (seconds)."""
        recent = self.tallies[area].recent_d
        return list(recent)[-n:] if n > 0 else []

    def on_time_counts(self) -> dict[int, int]:
        """On-time updates per area so far (the progress line's LU counts)."""
        return {a: t.on_time for a, t in self.tallies.items()}

    def area_statistics(self, area: int, *, clock_offset_s: float, objective: float, pv_count: int,
                        setpoints: tuple[tuple[str, str, float, float], ...],
                        clock_offset_bound_s: float | None = None) -> AreaStatistics:
        t = self.tallies[area]
        return AreaStatistics(
            area=area, on_time=t.on_time, late=t.late, lost=t.lost, implausible=t.implausible,
            solve_failed=t.failed, rebroadcasts=t.rebroadcasts, delay_samples_skipped=t.ambiguous,
            rtt_mean_s=t.rtt.mean(), t_lo_mean_s=t.t_lo.mean(), d_mean_s=t.d.mean(),
            agent_hold_mean_s=t.hold.mean(), clock_offset_s=clock_offset_s, objective=objective,
            pv_count=pv_count, setpoints=setpoints, clock_offset_bound_s=clock_offset_bound_s,
            dd_mean_s=t.dd.mean(), du_mean_s=t.du.mean(),
        )
