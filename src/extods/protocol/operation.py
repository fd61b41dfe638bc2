"""The coordinator in continuous operation: one session, one ADMM run per period (``extods operate``).

After registration (configuration, probes) the machine does not iterate by itself: it waits in phase
``between`` until its driver starts a period with ``begin_period`` (the period's data per area, the
warm or cold start, the deadline). Then: ``period_data`` (PeriodChunks to every configured area,
acked and resent as configuration chunks; the period's iterations start once every area has applied
its data, or after ``ready_timeout_s`` without the missing ones) -> ``iterating`` (the same iteration
window as a single run; iteration numbers go on counting across periods) -> ``finishing`` (the
period's setpoints to every agent) -> ``between`` again, with a ``PeriodOutcome`` for the driver.
``close`` ends the session (Shutdown to every agent).

Warm start keeps tau, lambda and the per-entry penalties of the previous period (the ADMM state is
not touched between periods); a cold start puts them back to the case's start (``cold_start``). The
threshold policy is the same object all day, so its state carries across periods. A period that has
not converged by its deadline (``deadline_s`` after ``begin_period``, on the driver's clock: virtual
time in the simulator) ends with status ``deadline`` and its agents get the fallback, never the
unconverged values: ``hold`` sends the last converged setpoints (an area with none gets the Volt-VAR
hand-back), ``volt-var`` sends ``converged = false`` with no rows: the inverters follow their own
Volt-VAR curve (docs/protocol.md section 10).

An area that is not ready for the period (lost, restarting, refusing the data) is still broadcast to
but its updates are not used until it has applied the period's data; the policy decides how long the
others wait for it, and the period cannot converge without it (so it falls back at its deadline and
is reported in ``PeriodOutcome.missing``). An agent that registers again mid-day is configured again
and then sent the current period's data: it rejoins within the period, or at the next.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from extods.admm.consensus import ConsensusState
from extods.protocol.coordinator import AreaSession, CoordinatorMachine, RunOutcome
from extods.protocol.events import Action, Send
from extods.wire.chunks import split_payload
from extods.wire.messages import (
    ClockProbe,
    ConfigAck,
    LocalUpdate,
    Measurement,
    MeasureRequest,
    Message,
    PeriodAck,
    PeriodChunk,
    SetpointsAck,
)

FALLBACKS = ("hold", "volt-var")


@dataclass(frozen=True)
class PeriodOutcome:
    """How one period ended, for the driver (one row of periods.csv, with what the driver adds)."""

    period: int
    status: str  # converged | deadline | max_iter | inconsistent | implausible | policy_error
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


@dataclass
class _PeriodTransfer:
    """One area's PeriodChunks of the current period."""

    chunks: list[PeriodChunk] = field(default_factory=list)
    acked: set[int] = field(default_factory=set)
    sent: set[int] = field(default_factory=set)
    last_send: float = -np.inf
    ready: bool = False


class OperationCoordinator(CoordinatorMachine):
    """``CoordinatorMachine`` that runs one ADMM per period in one session (see the module docstring)."""

    def __init__(self, *, cold_start: Callable[[], ConsensusState], fallback: str = "hold",
                 ready_timeout_s: float = 10.0, keepalive_s: float = 5.0, **kwargs) -> None:
        super().__init__(**kwargs)
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback {fallback!r}: expected one of {', '.join(FALLBACKS)}")
        self.fallback = fallback
        self.cold_start = cold_start
        self.ready_timeout_s = float(ready_timeout_s)
        self.keepalive_s = float(keepalive_s)
        self.max_iter_per_period = self.settings.max_iter
        self.period = -1
        self.outcomes: list[PeriodOutcome] = []
        self.held: dict[int, tuple[tuple[str, str, float, float], ...]] = {}  # last converged, per area
        self._transfers: dict[int, _PeriodTransfer] = {}
        self._payloads: dict[int, bytes] = {}
        self._period_started = 0.0
        self._period_deadline = np.inf
        self._ready_deadline = np.inf
        self._ready_at: float | None = None
        self._k_first = -1
        self._missing: tuple[int, ...] = ()
        self._closing = False
        self._next_keepalive = np.inf
        self.ready_for_periods_at: float | None = None
        self.measurements: dict[int, dict[int, bytes]] = {}  # period -> area -> the hook's encoded answer
        self._measure: MeasureRequest | None = None
        self._measure_deadline = np.inf
        self._measure_next = np.inf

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
        if set(payloads) != set(self.areas):
            raise ValueError(f"period {period}: data for areas {sorted(payloads)}, the case has {sorted(self.areas)}")
        self.period = period
        self._payloads = dict(payloads)
        if not warm:
            self.consensus = self.cold_start()
        else:
            acc = getattr(self.consensus, "_anderson", None)
            if acc is not None:
                acc.reset()  # the fixed-point map of a new period is another one
        self.outcome = None
        self.final_report = None
        self.residuals = type(self.residuals)(np.inf, np.inf)
        self._period_started = now
        self._period_deadline = now + float(deadline_s)
        self._ready_deadline = now + self.ready_timeout_s
        self._ready_at = None
        self._k_first = self.k + 1
        self._missing = ()
        # per-period iteration limit: the machine counts iterations across periods
        self.settings = dataclasses.replace(self.settings, max_iter=self.k + 1 + self.max_iter_per_period)
        for s in self.areas.values():
            s.final_acked = False
        self.phase = "period_data"
        self._transfers = {}
        out: list[Action] = []
        for a, s in self.areas.items():
            self._transfers[a] = self._transfer(period, self._payloads[a])
            if s.configured:
                out += self._send_period_chunks(now, a)
        return out + self._maybe_iterate(now)

    def request_measurements(self, now: float, period: int, t_start: float, period_s: float, *,
                             timeout_s: float) -> list[Action]:
        """Ask every configured agent for its measurements of ``period`` (the agent-side measurement hook);
        the machine is back ``between`` once all answered or after ``timeout_s``: ``measurements[period]``."""
        if self.phase != "between":
            raise RuntimeError(f"request_measurements in phase {self.phase!r}")
        self.phase = "measuring"
        self._measure = MeasureRequest(period=period, t_start=float(t_start), period_s=float(period_s))
        self._measure_deadline = now + float(timeout_s)
        self.measurements[period] = {}
        return self._ask_measurements(now)

    def _ask_measurements(self, now: float) -> list[Action]:
        assert self._measure is not None
        self._measure_next = now + self.settings.chunk_retransmit_s
        got = self.measurements[self._measure.period]
        return [Send(a, self._measure) for a, s in self.areas.items() if s.configured and a not in got]

    def _on_measurement(self, now: float, area: int, msg: Measurement) -> list[Action]:
        if self.phase != "measuring" or self._measure is None or msg.period != self._measure.period:
            self.counters["stale_measurement"] += 1
            return []
        got = self.measurements[msg.period]
        got[area] = msg.data
        if all(a in got for a, s in self.areas.items() if s.configured):
            self._end_measuring(now)
        return []

    def _end_measuring(self, now: float) -> None:
        self.phase = "between"
        self._measure = None
        self._next_keepalive = now + self.keepalive_s

    def close(self, now: float, reason: str = "done") -> list[Action]:
        """End the session: Shutdown to every agent (between periods, or cutting the current one short)."""
        self._closing = True
        if self.phase == "done":
            return []
        return self._shutdown(reason)

    # -- period data -----------------------------------------------------------------------------
    @staticmethod
    def _transfer(period: int, payload: bytes) -> _PeriodTransfer:
        chunks = [PeriodChunk(period=period, index=c.index, count=c.count, data=c.data)
                  for c in split_payload(payload, config_id=period)]
        return _PeriodTransfer(chunks=chunks)

    def _send_period_chunks(self, now: float, area: int, *, fresh_only: bool = False) -> list[Action]:
        t = self._transfers[area]
        t.last_send = now
        unacked = [c for c in t.chunks if c.index not in t.acked]
        if not unacked:  # all acked, not applied yet: prompt with the last chunk
            return [Send(area, t.chunks[-1])]
        window = self.settings.chunk_window
        if fresh_only:
            in_flight = sum(1 for c in unacked if c.index in t.sent)
            batch = [c for c in unacked if c.index not in t.sent][: max(0, window - in_flight)]
        else:
            batch = unacked[:window]
        t.sent.update(c.index for c in batch)
        return [Send(area, c) for c in batch]

    def _period_gap_s(self, t: _PeriodTransfer) -> float:
        return self.settings.chunk_retransmit_s if len(t.acked) < len(t.chunks) else self.settings.ready_prompt_s

    def _on_period_ack(self, now: float, area: int, msg: PeriodAck) -> list[Action]:
        t = self._transfers.get(area)
        if t is None or msg.period != self.period:
            self.counters["stale_period_ack"] += 1
            return []
        t.acked.update(i for i in msg.received if 0 <= i < len(t.chunks))
        if msg.ready and len(t.acked) == len(t.chunks):
            if not t.ready:
                t.ready = True
                return self._maybe_iterate(now)
            return []
        if len(t.acked) < len(t.chunks):
            return self._send_period_chunks(now, area, fresh_only=True)
        return []

    def _maybe_iterate(self, now: float) -> list[Action]:
        """Begin the period's iterations once every area applied its data (or at the ready timeout)."""
        if self.phase != "period_data":
            return []
        ready = {a for a, t in self._transfers.items() if t.ready}
        if len(ready) < len(self.areas) and now < self._ready_deadline:
            return []
        self._missing = tuple(sorted(set(self.areas) - ready))
        if self._missing:
            self.counters["period_missing_areas"] += len(self._missing)
        self._ready_at = now
        self.phase = "iterating"
        return self._begin_iteration(now)

    # -- overrides of the single-run machine ------------------------------------------------------
    def _maybe_begin(self, now: float) -> list[Action]:
        """Registration complete: wait for the driver's first period instead of iterating."""
        if self.phase != "registering":
            return []
        probes = self.settings.probes
        if not all(s.configured and s.probes_sent >= probes and s.probes_answered >= 1 for s in self.areas.values()):
            return []
        self.phase = "between"
        self.started_iterating_at = now
        self.ready_for_periods_at = now
        self._next_keepalive = now + self.keepalive_s
        return []

    def _on_config_ack(self, now: float, area: int, msg: ConfigAck) -> list[Action]:
        s = self.areas[area]
        was = s.configured
        out = super()._on_config_ack(now, area, msg)
        if not was and s.configured and self.phase in ("period_data", "iterating", "finishing"):
            # a re-registered agent: it holds the configuration, not the period's data
            self._transfers[area] = self._transfer(self.period, self._payloads[area])
            out += self._send_period_chunks(now, area)
        return out

    def _on_session_open(self, now: float, s: AreaSession, msg) -> list[Action]:  # type: ignore[override]
        t = self._transfers.get(s.area)
        if t is not None:
            t.ready = False  # a new session: whatever the old one applied is gone
            t.acked, t.sent = set(), set()
        return super()._on_session_open(now, s, msg)

    def _on_update(self, now: float, area: int, msg: LocalUpdate) -> list[Action]:
        t = self._transfers.get(area)
        if t is None or not t.ready:  # solved with another period's data: not for this period
            self.counters["update_without_period_data"] += 1
            return []
        return super()._on_update(now, area, msg)

    def setpoints_of(self, area: int) -> tuple[tuple[str, str, float, float], ...]:
        """The period's setpoints of ``area``: the DOPF's if it converged, else the fallback's."""
        if self.outcome is not None and self.outcome.status == "converged":
            return super().setpoints_of(area)
        if self.fallback == "hold":
            return self.held.get(area, ())
        return ()

    def _finish(self, now: float, reason: str, message: str = "") -> list[Action]:
        out = super()._finish(now, reason, message)
        if self.outcome is not None and self.outcome.status == "converged":
            for a in self.areas:
                self.held[a] = super().setpoints_of(a)
        return out

    def _end_period(self, now: float) -> list[Action]:
        for s in self.areas.values():  # every (area, k) of the period gets its one outcome now
            for i in sorted(set(s.t1) - s.answered - s.lost_iterations):
                if i > s.newest_answered:
                    self._record_lost(s, i)
        outcome = self.outcome or RunOutcome("deadline", 0)
        converged = outcome.status == "converged"
        fallback = "" if converged else (self.fallback if self.fallback == "volt-var" or self.held else "volt-var")
        self.outcomes.append(PeriodOutcome(
            period=self.period, status=outcome.status, converged=converged,
            iterations=max(0, self.k + 1 - self._k_first) if self._ready_at is not None else 0,
            k_first=self._k_first if self._ready_at is not None else -1,
            started_at=self._period_started, ready_at=self._ready_at, ended_at=now, fallback_used=fallback,
            missing=self._missing, setpoints={a: self.setpoints_of(a) for a in self.areas},
            message=outcome.message,
        ))
        self.phase = "between"
        self._period_deadline = np.inf
        self._next_keepalive = now + self.keepalive_s
        return []

    def _period_timeout(self, now: float) -> list[Action]:
        """The period's deadline passed before it converged: stop it; the fallback goes out."""
        self.counters["period_deadline"] += 1
        if self.phase == "period_data":
            self._missing = tuple(sorted(a for a, t in self._transfers.items() if not t.ready))
        return self._finish(now, "deadline", f"not converged {self._period_deadline - self._period_started:g} s "
                                              f"after the period began")

    # -- inputs ----------------------------------------------------------------------------------
    def on_message(self, now: float, sender: int, message: Message) -> list[Action]:
        if isinstance(message, PeriodAck) and sender in self.areas:
            return self._on_period_ack(now, sender, message)
        if isinstance(message, Measurement) and sender in self.areas:
            return self._on_measurement(now, sender, message)
        if isinstance(message, SetpointsAck) and sender in self.areas and self.phase == "finishing" \
                and not self._closing:
            self.areas[sender].final_acked = True
            if all(s.final_acked or not s.configured for s in self.areas.values()):
                return self._end_period(now)
            return []
        return super().on_message(now, sender, message)

    def next_deadline(self) -> float | None:
        if self.phase == "between":
            return min([self._next_keepalive, *self._reconfigure_times()])
        if self.phase == "measuring":
            return min(self._measure_deadline, self._measure_next)
        base = super().next_deadline()
        if self.phase == "period_data":
            times = [self._ready_deadline, self._period_deadline]
            for a, t in self._transfers.items():
                if self.areas[a].configured and not t.ready:
                    times.append(t.last_send + self._period_gap_s(t))
            times += [s.last_chunk_send + self._chunk_gap_s(s) for s in self.areas.values()
                      if s.registered and not s.configured and s.chunks]
            return min(times)
        if self.phase == "iterating":
            return min([base if base is not None else np.inf, self._period_deadline, *self._reconfigure_times()])
        return base

    def _reconfigure_times(self) -> list[float]:
        out = [s.last_chunk_send + self._chunk_gap_s(s) for s in self.areas.values()
               if s.registered and not s.configured and s.chunks]
        if self.phase != "between":
            out += [t.last_send + self._period_gap_s(t) for a, t in self._transfers.items()
                    if self.areas[a].configured and not t.ready]
        return out

    def _retransmit(self, now: float) -> list[Action]:
        """Configuration chunks of a re-registering area and period chunks not yet applied, when due."""
        out: list[Action] = []
        for s in self.areas.values():
            if s.registered and not s.configured and s.chunks and now >= s.last_chunk_send + self._chunk_gap_s(s):
                out += self._resend_chunks(now, s)
        if self.phase == "between":
            return out
        for a, t in self._transfers.items():
            if self.areas[a].configured and not t.ready and now >= t.last_send + self._period_gap_s(t):
                out += self._send_period_chunks(now, a)
        return out

    def on_timer(self, now: float) -> list[Action]:
        if self.phase == "measuring":
            if now >= self._measure_deadline:
                self.counters["measurements_missing"] += sum(
                    1 for a in self.areas if a not in self.measurements.get(self._measure.period, {}))  # type: ignore[union-attr]
                self._end_measuring(now)
                return []
            return self._ask_measurements(now) if now >= self._measure_next else []
        if self.phase == "between":
            out = self._retransmit(now)
            if now < self._next_keepalive:
                return out
            self._next_keepalive = now + self.keepalive_s  # a probe keeps the agents' silence timers quiet
            return out + [Send(a, ClockProbe(t1=self._wall(now))) for a, s in self.areas.items() if s.configured]
        if self.phase in ("period_data", "iterating") and now >= self._period_deadline:
            return self._period_timeout(now)
        if self.phase == "period_data":
            return self._retransmit(now) + self._maybe_iterate(now)
        if self.phase == "iterating":
            return self._retransmit(now) + super().on_timer(now)
        if self.phase == "finishing" and not self._closing and now >= self._final_deadline:
            return self._end_period(now)  # an agent that never acked its setpoints: the day goes on
        return super().on_timer(now)
