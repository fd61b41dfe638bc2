"""The coordinator in continuous operation: one session, one ADMM solve per period (``extods operate``).

``OperationCoordinator`` composes the single-run machine's components (``ConfigTransfer``,
``ClockProbes``, ``IterationWindow``, ``RunRecorder``) with ``PeriodTransfer`` and
``MeasurementRequests`` (``protocol/period_transfer.py``). After registration (configuration,
probes) it does not iterate by itself: it waits in phase ``between`` until its driver starts a
period with ``begin_period`` (the period's data per area, warm or cold start, the deadline). Then:
``period_data`` (PeriodChunks to every configured area; the period's solve starts once every area
has applied its data, or after ``ready_timeout_s`` without the missing ones) -> ``iterating``
(``IterationWindow.start`` again, iteration numbers going on from the previous period's) ->
``finishing`` (the period's setpoints to every agent) -> ``between`` again, with a ``PeriodOutcome``
for the driver. ``request_measurements`` (phase ``measuring``) asks the agents' measurement hooks
first when the driver wants them; ``close`` ends the session (Shutdown to every agent).

Warm start keeps tau, lambda and the per-entry penalties of the previous period (the ADMM state is
not touched between periods; Anderson's memory is cleared); a cold start puts them back to the case's
start (``cold_start``). The threshold policy is the same object all day, so its state carries across
periods. A period that has not converged by its deadline (``deadline_s`` after ``begin_period``, on
the driver's clock: virtual time in the simulator) ends with status ``deadline`` and its agents get
the fallback, never the unconverged values: ``hold`` sends the last converged setpoints (an area with
none gets the Volt-VAR hand-back), ``volt-var`` sends ``converged = false`` with no rows: the inverters
follow their own Volt-VAR curve (docs/protocol.md section 10).

An area that is not ready for the period (lost, restarting, refusing the data) is still broadcast to,
but its updates are not used until it has applied the period's data; the policy decides how long the
others wait for it, and the period cannot converge without it (it falls back at its deadline and is
reported in ``PeriodOutcome.missing``). An agent that registers again mid-day is configured again and
then sent the current period's data: it rejoins within the period, or at the next.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from extods.admm.consensus import ConsensusState
from extods.protocol.coordinator import CoordinatorMachine
from extods.protocol.events import Action, OpenSession, Send
from extods.protocol.period_transfer import MeasurementRequests, PeriodTransfer
from extods.protocol.recorder import RunOutcome
from extods.protocol.status import RunStatus
from extods.wire.messages import (
    ClockProbe,
    ConfigAck,
    Hello,
    Hello2,
    LocalUpdate,
    Measurement,
    Message,
    PeriodAck,
    SetpointsAck,
)

FALLBACKS = ("hold", "volt-var")


@dataclass(frozen=True)
class PeriodOutcome:
    """How one period ended, for the driver (one row of periods.csv, with what the driver adds)."""

    period: int
    status: RunStatus  # converged | deadline | max_iter | inconsistent | implausible | policy_error
    converged: bool
    iterations: int  # ADMM iterations of this period
    k_first: int  # its first iteration number (-1: none ran)
    started_at: float  # begin_period's now
    ready_at: float | None  # when its iterations began (every area ready, or the ready timeout)
    ended_at: float  # when its setpoints were acknowledged (or the final timeout passed)
    fallback_used: str  # "" (the DOPF's setpoints applied), "hold" or "volt-var"
    missing: tuple[int, ...]  # areas that did not apply the period's data before its iterations began
    setpoints: Mapping[int, tuple[tuple[str, str, float, float], ...]]  # what each area was told to apply
    message: str = ""


class OperationCoordinator(CoordinatorMachine):
    """``CoordinatorMachine`` that runs one ADMM solve per period in one session (module docstring)."""

    def __init__(self, *, cold_start: Callable[[], ConsensusState], fallback: str = "hold",
                 ready_timeout_s: float = 10.0, keepalive_s: float = 5.0, **kwargs) -> None:
        super().__init__(**kwargs)
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback {fallback!r}: expected one of {', '.join(FALLBACKS)}")
        self.fallback = fallback
        self.cold_start = cold_start
        self.ready_timeout_s = float(ready_timeout_s)
        self.keepalive_s = float(keepalive_s)
        self.periods = PeriodTransfer(self.area_ids, self.settings, counters=self.counters,
                                      configured=self.config.configured)
        self.measuring = MeasurementRequests(self.settings, counters=self.counters, configured=self.config.configured,
                                             areas=self.area_ids)
        self.period = -1
        self.outcomes: list[PeriodOutcome] = []
        self.held: dict[int, tuple[tuple[str, str, float, float], ...]] = {}  # last converged, per area
        self._period_started = 0.0
        self._period_deadline = np.inf
        self._ready_deadline = np.inf
        self._ready_at: float | None = None
        self._k_first = -1
        self._missing: tuple[int, ...] = ()
        self._closing = False
        self._next_keepalive = np.inf
        self.ready_for_periods_at: float | None = None

    @property
    def measurements(self) -> dict[int, dict[int, bytes]]:
        """period -> area -> the measurement hook's encoded answer, of the latest ``request_measurements`` only."""
        return self.measuring.answers

    # -- the driver's side ---------------------------------------------------------------------
    @property
    def waiting_for_period(self) -> bool:
        """Registered (or a period ended): the driver may call ``begin_period``."""
        return self.phase == "between"

    def begin_period(self, now: float, period: int, payloads: Mapping[int, bytes], *, deadline_s: float,
                     warm: bool = True) -> list[Action]:
        """Start period ``period``: its data (a PeriodData payload per area), its deadline, warm or cold."""
        if self.phase != "between":
            raise RuntimeError(f"begin_period in phase {self.phase!r}")
        if period <= self.period:
            raise ValueError(f"period {period} is not after period {self.period}")
        if set(payloads) != set(self.area_ids):
            raise ValueError(f"period {period}: data for areas {sorted(payloads)}, the case has "
                             f"{sorted(self.area_ids)}")
        self.period = period
        if not warm:
            self.consensus = self.window.consensus = self.cold_start()
        else:
            acc = getattr(self.consensus, "_anderson", None)
            if acc is not None:
                acc.reset()  # the fixed-point map of a new period is another one
        self.outcome = None
        self.final_report = None
        self._final_acked = set()
        self._period_started = now
        self._period_deadline = now + float(deadline_s)
        self._ready_deadline = now + self.ready_timeout_s
        self._ready_at = None
        self._k_first = -1
        self._missing = ()
        self.phase = "period_data"
        return self.periods.begin(now, period, payloads) + self._maybe_iterate(now)

    def request_measurements(self, now: float, period: int, t_start: float, period_s: float, *,
                             timeout_s: float) -> list[Action]:
        """Ask every configured agent for its measurements of ``period`` (the agent-side measurement hook);
        the machine is back ``between`` once all answered or after ``timeout_s``: ``measurements[period]``."""
        if self.phase != "between":
            raise RuntimeError(f"request_measurements in phase {self.phase!r}")
        self.phase = "measuring"
        out = self.measuring.begin(now, period, t_start, period_s, timeout_s)
        if not any(self.config.configured(a) for a in self.area_ids):
            self._end_measuring(now)
        return out

    def close(self, now: float, reason: str = "done") -> list[Action]:
        """End the session: Shutdown to every agent (between periods, or cutting the current one short)."""
        self._closing = True
        if self.phase == "done":
            return []
        self.window.open = False
        return self._shutdown(reason)

    # -- the period's course -----------------------------------------------------------------------
    def _maybe_iterate(self, now: float) -> list[Action]:
        """Begin the period's solve once every area applied its data (or at the ready timeout)."""
        if self.phase != "period_data":
            return []
        missing = self.periods.missing()
        if missing and now < self._ready_deadline:
            return []
        self._missing = missing
        if missing:
            self.counters["period_missing_areas"] += len(missing)
        self._ready_at = now
        self._k_first = self.k + 1
        self.phase = "iterating"
        return self.window.start(now, k0=self._k_first)

    def _solve_ended(self, now: float, reason: RunStatus, message: str) -> list[Action]:
        """The period's solve ended: its setpoints (or the fallback) to the agents, then ``between``."""
        out = self._finish(now, reason, message)
        if self.outcome is not None and self.outcome.status == RunStatus.CONVERGED:
            for a in self.area_ids:
                self.held[a] = super().setpoints_of(a)
        return out

    def _period_timeout(self, now: float) -> list[Action]:
        """The period's deadline passed before it converged: stop it; the fallback goes out."""
        self.counters["period_deadline"] += 1
        if self.phase == "period_data":
            self._missing = self.periods.missing()
        self.window.open = False  # the open iteration's late answers are measured, never used
        span = self._period_deadline - self._period_started
        return self._finish(now, RunStatus.DEADLINE, f"not converged {span:g} s after the period began")

    def setpoints_of(self, area: int) -> tuple[tuple[str, str, float, float], ...]:
        """The period's setpoints of ``area``: the DOPF's if it converged, else the fallback's."""
        if self.outcome is not None and self.outcome.status == RunStatus.CONVERGED:
            return super().setpoints_of(area)
        if self.fallback == "hold":
            return self.held.get(area, ())
        return ()

    def _end_period(self, now: float) -> list[Action]:
        self.window.flush_lost()  # every (area, k) of the period gets its one outcome now
        outcome = self.outcome or RunOutcome(RunStatus.DEADLINE, 0)
        converged = outcome.status == RunStatus.CONVERGED
        fallback = "" if converged else (self.fallback if self.fallback == "volt-var" or self.held else "volt-var")
        ran = self._ready_at is not None
        self.outcomes.append(PeriodOutcome(
            period=self.period, status=outcome.status, converged=converged,
            iterations=self.window.iterations if ran else 0, k_first=self._k_first if ran else -1,
            started_at=self._period_started, ready_at=self._ready_at, ended_at=now, fallback_used=fallback,
            missing=self._missing, setpoints={a: self.setpoints_of(a) for a in self.area_ids},
            message=outcome.message,
        ))
        self.phase = "between"
        self._period_deadline = np.inf
        self._next_keepalive = now + self.keepalive_s
        return []

    def _end_measuring(self, now: float) -> None:
        self.measuring.end()
        self.phase = "between"
        self._next_keepalive = now + self.keepalive_s

    # -- overrides of the single-run machine ------------------------------------------------------
    def _maybe_begin(self, now: float) -> list[Action]:
        """Registration complete: wait for the driver's first period instead of iterating."""
        if self.phase != "registering" or not self.clock.complete():
            return []
        self.phase = "between"
        self.started_iterating_at = now
        self.ready_for_periods_at = now
        self._next_keepalive = now + self.keepalive_s
        return []

    def on_handshake(self, now: float, area: int, msg: Hello | Hello2, *, addr: object, size: int) -> list[Action]:
        out = super().on_handshake(now, area, msg, addr=addr, size=size)
        if any(isinstance(x, OpenSession) for x in out):
            self.periods.forget(area)  # a new session: the period's data must go again once configured
        return out

    def _on_config_ack(self, now: float, area: int, msg: ConfigAck) -> list[Action]:
        was = self.config.configured(area)
        out = super()._on_config_ack(now, area, msg)
        if not was and self.config.configured(area) and self.phase in ("period_data", "iterating"):
            out += self.periods.restart(now, area)  # a re-registered agent: the current period's data
        return out

    # -- inputs ----------------------------------------------------------------------------------
    def on_message(self, now: float, sender: int, message: Message) -> list[Action]:
        if sender not in self.config.areas:
            return super().on_message(now, sender, message)
        if isinstance(message, PeriodAck):
            out, ready = self.periods.on_ack(now, sender, message)
            return out + (self._maybe_iterate(now) if ready else [])
        if isinstance(message, Measurement):
            if self.phase == "measuring" and self.measuring.on_measurement(sender, message):
                self._end_measuring(now)
            elif self.phase != "measuring":
                self.counters["stale_measurement"] += 1
            return []
        if isinstance(message, LocalUpdate) and not self.periods.ready(sender):
            self.counters["update_without_period_data"] += 1  # solved with another period's data
            return []
        if isinstance(message, SetpointsAck) and self.phase == "finishing" and not self._closing:
            self._final_acked.add(sender)
            if all(a in self._final_acked or not self.config.configured(a) for a in self.area_ids):
                return self._end_period(now)
            return []
        return super().on_message(now, sender, message)

    def next_deadline(self) -> float | None:
        reconfigure = self.config.due_times()
        if self.phase == "between":
            return min([self._next_keepalive, *reconfigure])
        if self.phase == "measuring":
            return min([self.measuring.deadline, self.measuring.next_send, *reconfigure])
        if self.phase == "period_data":
            return min([self._ready_deadline, self._period_deadline, *self.periods.due_times(), *reconfigure])
        if self.phase == "iterating":
            return min([self.window.next_deadline(), self._period_deadline, *self.periods.due_times(), *reconfigure])
        return super().next_deadline()

    def on_timer(self, now: float) -> list[Action]:
        if self.phase == "between":
            out = self.config.resend_due(now)
            if now >= self._next_keepalive:  # a probe keeps the agents' silence timers quiet
                self._next_keepalive = now + self.keepalive_s
                out += [Send(a, ClockProbe(t1=self._wall(now))) for a in self.area_ids if self.config.configured(a)]
            return out
        if self.phase == "measuring":
            out = self.config.resend_due(now)
            if now >= self.measuring.deadline:
                self._end_measuring(now)
                return out
            return out + (self.measuring.send(now) if now >= self.measuring.next_send else [])
        if self.phase in ("period_data", "iterating") and now >= self._period_deadline:
            return self._period_timeout(now)
        if self.phase == "period_data":
            return self.config.resend_due(now) + self.periods.resend_due(now) + self._maybe_iterate(now)
        if self.phase == "iterating":
            return self.config.resend_due(now) + self.periods.resend_due(now) + super().on_timer(now)
        if self.phase == "finishing" and not self._closing and now >= self._final_deadline:
            return self._end_period(now)  # an agent that never acked its setpoints: the day goes on
        return super().on_timer(now)
