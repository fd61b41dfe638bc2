"""The coordinator in continuous operation: one session, one ADMM solve per period (``extods operate``).

``PeriodSession`` is the ``CoordinatorMachine``'s session for this (``CoordinatorMachine(...,
session=PeriodSession(...))``, built by ``extods.case.builder.build_coordinator``); it adds
``PeriodTransfer`` and ``MeasurementRequests`` (``protocol/period_transfer.py``) to the machine's
components. After registration (configuration, probes) the machine does not iterate by itself: it
waits in phase ``between`` until its driver starts a period with ``begin_period`` (the period's data
per area, warm or cold start, the deadline). Then:
``period_data`` (PeriodChunks to every configured area; the period's solve starts once every area
has applied its data, or after ``ready_timeout_s`` without the missing ones) -> ``iterating``
(``IterationWindow.start`` again, iteration numbers going on from the previous period's) ->
``finishing`` (the period's setpoints to every agent) -> ``between`` again, with a ``PeriodOutcome``
(the driver event ``PeriodEnded``). ``request_measurements`` (phase ``measuring``) asks the agents'
measurement hooks first when the driver wants them (``MeasurementsDone``); the machine's ``close`` ends
the session (Shutdown to every agent).

Warm start keeps tau, lambda and the per-entry penalties of the previous period (the ADMM state is not
touched between periods; Anderson's memory is cleared: ``ConsensusState.new_period``); a cold start puts
them back to the case's start (``new_period(cold=True)``). The threshold policy is the same object all
day, so its state carries across periods. A period that has not converged by its deadline
(``deadline_s`` after ``begin_period``, on the driver's clock: virtual time in the simulator) ends with
status ``deadline`` and its agents get the fallback, never the unconverged values: ``hold`` sends the
last converged setpoints (an area with none gets the Volt-VAR hand-back), ``volt-var`` sends ``converged
= false`` with no rows: the inverters follow their own Volt-VAR curve (docs/protocol.md section 10).

An area that is not ready for the period (lost, restarting, refusing the data) is still broadcast to,
but its updates are not used until it has applied the period's data; the policy decides how long the
others wait for it, and the period cannot converge without it (it falls back at its deadline and is
reported in ``PeriodOutcome.missing``). An agent that registers again mid-day is configured again and
then sent the current period's data: it rejoins within the period, or at the next.
"""

from __future__ import annotations

import collections
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from extods.protocol.coordinator import CoordinatorMachine, CoordinatorSession, Setpoints
from extods.protocol.events import Action, MeasurementsDone, PeriodEnded, Send
from extods.protocol.period_transfer import MeasurementRequests, PeriodTransfer
from extods.protocol.phases import Phase
from extods.protocol.recorder import INFEASIBLE, RunOutcome
from extods.protocol.status import RunStatus
from extods.wire.messages import ClockProbe, Measurement, Message, PeriodAck

FALLBACKS = ("hold", "volt-var")
OUTCOMES_KEPT = 16  # PeriodOutcomes the session keeps (about 4 KiB each with 20 PV phases)


@dataclass(frozen=True)
class PeriodOutcome:
    """How one period ended, for the driver (one row of periods.csv, with what the driver adds)."""

    period: int
    status: RunStatus  # converged | deadline | max_iter | inconsistent | implausible | policy_error | infeasible
    converged: bool
    iterations: int  # ADMM iterations of this period
    k_first: int  # its first iteration number (-1: none ran)
    started_at: float  # begin_period's now
    ready_at: float | None  # when its iterations began (every area ready, or the ready timeout)
    ended_at: float  # when its setpoints were acknowledged (or the final timeout passed)
    fallback_used: str  # "" (the DOPF's setpoints applied), "hold" or "volt-var"
    missing: tuple[int, ...]  # areas that did not apply the period's data before its iterations began, or
    #                           did not acknowledge its setpoints (an agent killed mid-period)
    setpoints: Mapping[int, tuple[tuple[str, str, float, float], ...]]  # what each area was told to apply
    message: str = ""


class PeriodSession(CoordinatorSession):
    """One ADMM solve per period in one session of a ``CoordinatorMachine`` (module docstring)."""

    def __init__(self, *, fallback: str = "hold", ready_timeout_s: float = 10.0, keepalive_s: float = 5.0) -> None:
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback {fallback!r}: expected one of {', '.join(FALLBACKS)}")
        self.fallback = fallback
        self.ready_timeout_s = float(ready_timeout_s)
        self.keepalive_s = float(keepalive_s)
        self.period = -1
        # the latest periods' outcomes only (a --serve session runs for months; drivers read outcomes[-1])
        self.outcomes: collections.deque[PeriodOutcome] = collections.deque(maxlen=OUTCOMES_KEPT)
        self.held: dict[int, Setpoints] = {}  # last converged, per area
        self.deadline = np.inf  # the running period's
        self._period_started = 0.0
        self._ready_deadline = np.inf
        self._ready_at: float | None = None
        self._k_first = -1
        self._missing: tuple[int, ...] = ()
        self._next_keepalive = np.inf
        self.ready_for_periods_at: float | None = None

    def bind(self, machine: CoordinatorMachine) -> None:
        super().bind(machine)
        m = machine
        self.periods = PeriodTransfer(m.area_ids, m.settings, counters=m.counters, configured=m.configured)
        self.measuring = MeasurementRequests(m.settings, counters=m.counters, configured=m.configured,
                                             areas=m.area_ids)

    @property
    def measurements(self) -> dict[int, dict[int, bytes]]:
        """period -> area -> the measurement hook's encoded answer, of the latest ``request_measurements`` only."""
        return self.measuring.answers

    # -- the driver's side ---------------------------------------------------------------------
    @property
    def waiting_for_period(self) -> bool:
        """Registered (or a period ended): the driver may call ``begin_period``."""
        return self.machine.phase == Phase.BETWEEN

    def begin_period(self, now: float, period: int, payloads: Mapping[int, bytes], *, deadline_s: float,
                     warm: bool = True, infeasible: str | None = None) -> list[Action]:
        """Start period ``period``: its data (a PeriodData payload per area), its deadline, warm or cold.

        ``infeasible``: the driver found that the period has no feasible point (this says why): the data
        still goes out, but the period ends at once with status ``infeasible`` and the fallback, no solve."""
        m = self.machine
        if m.phase != Phase.BETWEEN:
            raise RuntimeError(f"begin_period in phase {m.phase.value!r}")
        if period <= self.period:
            raise ValueError(f"period {period} is not after period {self.period}")
        if set(payloads) != set(m.area_ids):
            raise ValueError(f"period {period}: data for areas {sorted(payloads)}, the case has "
                             f"{sorted(m.area_ids)}")
        self.period = period
        m.consensus.new_period(cold=not warm)
        m.forget_solve()
        self._period_started = now
        self.deadline = now + float(deadline_s)
        self._ready_deadline = now + self.ready_timeout_s
        self._ready_at = None
        self._k_first = -1
        self._missing = ()
        m.enter(Phase.PERIOD_DATA)
        out = self.periods.begin(now, period, payloads)
        if infeasible is not None:
            m.counters["period_infeasible"] += 1
            return out + m.finish(now, INFEASIBLE, infeasible)
        return out + self._maybe_iterate(now)

    def request_measurements(self, now: float, period: int, t_start: float, period_s: float, *,
                             timeout_s: float) -> list[Action]:
        """Ask every configured agent for its measurements of ``period`` (the agent-side measurement hook);
        the machine is back ``between`` once all answered or after ``timeout_s`` (``MeasurementsDone``)."""
        m = self.machine
        if m.phase != Phase.BETWEEN:
            raise RuntimeError(f"request_measurements in phase {m.phase.value!r}")
        m.enter(Phase.MEASURING)
        out = self.measuring.begin(now, period, t_start, period_s, timeout_s)
        if not any(m.configured(a) for a in m.area_ids):
            self._end_measuring(now)
        return out

    # -- the machine's questions ---------------------------------------------------------------
    def registered(self, now: float) -> list[Action]:
        """Registration complete: wait for the driver's first period instead of iterating."""
        self.machine.enter(Phase.BETWEEN)
        self.ready_for_periods_at = now
        self._next_keepalive = now + self.keepalive_s
        return []

    def solve_ended(self, now: float, outcome: RunOutcome) -> None:
        if outcome.status == RunStatus.CONVERGED:
            for a in self.machine.area_ids:
                self.held[a] = self.machine.solved_setpoints(a)

    def setpoints_of(self, area: int) -> Setpoints:
        """The period's setpoints of ``area``: the DOPF's if it converged, else the fallback's."""
        outcome = self.machine.outcome
        if outcome is not None and outcome.status == RunStatus.CONVERGED:
            return self.machine.solved_setpoints(area)
        if self.fallback == "hold":
            return self.held.get(area, ())
        return ()

    def setpoints_delivered(self, now: float) -> list[Action]:
        """The period's setpoints are acknowledged (or the final timeout passed): the day goes on."""
        m = self.machine
        m.window.flush_lost()  # every (area, k) of the period gets its one outcome now
        outcome = m.outcome or RunOutcome(RunStatus.DEADLINE, 0)
        converged = outcome.status == RunStatus.CONVERGED
        fallback = "" if converged else (self.fallback if self.fallback == "volt-var" or self.held else "volt-var")
        ran = self._ready_at is not None
        # missing: not ready when the iterations began, or gone before acknowledging the period's setpoints
        # (an agent killed mid-period)
        self._missing = tuple(sorted(set(self._missing) | set(m.unacknowledged())))
        period_outcome = PeriodOutcome(
            period=self.period, status=outcome.status, converged=converged,
            iterations=m.window.iterations if ran else 0, k_first=self._k_first if ran else -1,
            started_at=self._period_started, ready_at=self._ready_at, ended_at=now, fallback_used=fallback,
            missing=self._missing, setpoints={a: self.setpoints_of(a) for a in m.area_ids},
            message=outcome.message,
        )
        self.outcomes.append(period_outcome)
        m.enter(Phase.BETWEEN)
        self.deadline = np.inf
        self._next_keepalive = now + self.keepalive_s
        m.emit(PeriodEnded(now, period_outcome))
        return []

    def accepts_update(self, area: int) -> bool:
        if self.periods.ready(area):
            return True
        self.machine.counters["update_without_period_data"] += 1  # solved with another period's data
        return False

    def area_reopened(self, area: int) -> None:
        self.periods.forget(area)  # a new session: the period's data must go again once configured

    def area_configured(self, now: float, area: int) -> list[Action]:
        if self.machine.phase in (Phase.PERIOD_DATA, Phase.ITERATING):
            return self.periods.restart(now, area)  # a re-registered agent: the current period's data
        return []

    def on_message(self, now: float, sender: int, message: Message) -> list[Action] | None:
        if isinstance(message, PeriodAck):
            out, ready = self.periods.on_ack(now, sender, message)
            return out + (self._maybe_iterate(now) if ready else [])
        if isinstance(message, Measurement):
            if self.machine.phase == Phase.MEASURING and self.measuring.on_measurement(sender, message):
                self._end_measuring(now)
            elif self.machine.phase != Phase.MEASURING:
                self.machine.counters["stale_measurement"] += 1
            return []
        return None

    # -- the period's course -----------------------------------------------------------------------
    def _maybe_iterate(self, now: float) -> list[Action]:
        """Begin the period's solve once every area applied its data (or at the ready timeout)."""
        m = self.machine
        if m.phase != Phase.PERIOD_DATA:
            return []
        missing = self.periods.missing()
        if missing and now < self._ready_deadline:
            return []
        self._missing = missing
        if missing:
            m.counters["period_missing_areas"] += len(missing)
        self._ready_at = now
        self._k_first = m.k + 1
        return m.begin_solve(now, k0=self._k_first)

    def deadline_passed(self, now: float) -> list[Action]:
        """The period's deadline passed before it converged: stop it; the fallback goes out."""
        m = self.machine
        m.counters["period_deadline"] += 1
        if m.phase == Phase.PERIOD_DATA:
            self._missing = self.periods.missing()
        m.window.stop()  # the open iteration's late answers are measured, never used
        span = self.deadline - self._period_started
        return m.finish(now, RunStatus.DEADLINE, f"not converged {span:g} s after the period began")

    def _end_measuring(self, now: float) -> None:
        period = self.measuring.request.period if self.measuring.request is not None else self.period
        self.measuring.end()
        self.machine.enter(Phase.BETWEEN)
        self._next_keepalive = now + self.keepalive_s
        self.machine.emit(MeasurementsDone(now, period, dict(self.measuring.answers.get(period, {}))))

    # -- timers ------------------------------------------------------------------------------------
    def iterating_due_times(self) -> list[float]:
        return [self.deadline, *self.periods.due_times(), *self.machine.config.due_times()]

    def resend_due(self, now: float) -> list[Action]:
        return self.machine.config.resend_due(now) + self.periods.resend_due(now)

    def next_deadline(self) -> float | None:
        m = self.machine
        reconfigure = m.config.due_times()
        if m.phase == Phase.BETWEEN:
            return min([self._next_keepalive, *reconfigure])
        if m.phase == Phase.MEASURING:
            return min([self.measuring.deadline, self.measuring.next_send, *reconfigure])
        return min([self._ready_deadline, self.deadline, *self.periods.due_times(), *reconfigure])  # period_data

    def on_timer(self, now: float) -> list[Action]:
        m = self.machine
        if m.phase == Phase.BETWEEN:
            out = m.config.resend_due(now)
            if now >= self._next_keepalive:  # a probe keeps the agents' silence timers quiet
                self._next_keepalive = now + self.keepalive_s
                out += [Send(a, ClockProbe(t1=m.wall(now))) for a in m.area_ids if m.configured(a)]
            return out
        if m.phase == Phase.MEASURING:
            out = m.config.resend_due(now)
            if now >= self.measuring.deadline:
                self._end_measuring(now)
                return out
            return out + (self.measuring.send(now) if now >= self.measuring.next_send else [])
        if now >= self.deadline:  # period_data
            return self.deadline_passed(now)
        return m.config.resend_due(now) + self.periods.resend_due(now) + self._maybe_iterate(now)
