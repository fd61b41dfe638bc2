"""The coordinator as a sans-IO state machine: registration, configuration, clock probes, ADMM.

Phases (``extods.protocol.phases``: the ``Phase`` enum, who enters each, the checked transitions):
``registering`` (a version 2 handshake per area, Hello -> Challenge -> Hello2, see
``extods.protocol.handshake``; then each area's configuration in acked, retransmitted chunks; an area
is ready once its agent reports its problem built and solved once; then a few clock probes) -> what
the *session* says (``SnapshotSession``: iteration 0 at once; ``PeriodSession``, continuous operation
in ``protocol/operation.py``: ``between``, waiting for the driver's first period) -> ``iterating``
(broadcast tau and lambda, wait for the local updates as long as the threshold policy allows,
consensus, repeat) -> ``finishing`` (the setpoints the session chooses to every agent, acked) -> what
the session says (snapshot: ``done``; period: ``between`` again).

The machine asks its session (``CoordinatorSession``) what to do after registration, after a solve and
after the setpoints were delivered, and which setpoints to send; a session with phases of its own
(``between``, ``measuring``, ``period_data``) also gets their timers and its own messages. The machine
queues driver events (``Registered``, ``SolveEnded``, and the period session's ``PeriodEnded`` and
``MeasurementsDone``) that its driver takes with ``next_event`` instead of polling the phase.

Timing per area and iteration (DESIGN.md section 3): the coordinator stamps t1 at the broadcast and
t4 at the update's arrival; the update carries t2, t3 and Tlo. RTT = (t4 - t1) - (t3 - t2) needs no
clock sync; dD and dU come from the per-agent NTP-style offset estimate. An update counts (is an
LU) only if it arrives for the open iteration before the window closes; a late one is measured and
reported but not used, so the area's previous gamma stands in. Convergence is declared only in an
iteration where every area's update was on time and solved. An iteration that never got an
update from an area is counted lost once a newer update from it arrives, or at the end; every
(area, k) gets exactly one outcome. Every update is checked first (``protocol/verify.py``, with
bounds built outside this package): an implausible one is dropped and treated as late, and an area
that keeps sending them ends the run. At the end the coordinator's own solves audit the result
before it may be called converged.

Components (each owns its per-area state; this class is their thin composition and keeps the public
API the drivers use):

- ``ConfigTransfer`` (``protocol/config_transfer.py``): sessions, configuration chunks, resends and
  nudges, the ready ack;
- ``ClockProbes`` (``protocol/clock_probes.py``): the probes before iteration 0 and each area's clock
  offset estimate;
- ``IterationWindow`` (``protocol/iteration_window.py``): one solve's iterations (broadcast, updates,
  lost/late, re-broadcast, thresholds from the policy, consensus step, stopping rule); ``start`` can
  begin another solve in the same session;
- a ``CoordinatorSession`` (``SnapshotSession`` here, ``PeriodSession`` in ``protocol/operation.py``):
  what follows registration and each solve, and which setpoints go out;
- ``RunRecorder`` (``protocol/recorder.py``): the records and per-area tallies; ``results/`` reads a
  run only through ``drain_records()`` and the frozen ``statistics()`` snapshot.

The ADMM arithmetic (method, stopping rule, per-entry rho carried by the broadcast when the method sets
it) is ``extods.admm``'s; the machine tells it whether every update of the iteration was fresh.

``now`` is the driver's monotonic clock; wall stamps are ``now + wall_minus_mono_s``. The consensus
step Tcc is timed with the driver's ``perf_counter`` (``extods.case.builder``'s ``sim_preset`` or
``live_preset`` names it); datagram sequence numbers are the codec's (``extods.wire``). The
machine reads no clock of its own.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Mapping

import numpy as np

from extods.admm.consensus import ConsensusState, Residuals
from extods.policy.base import ThresholdPolicy
from extods.protocol.clock_probes import ClockProbes
from extods.protocol.config_transfer import ConfigTransfer
from extods.protocol.events import (
    Action,
    AreaIterationRecord,
    DriverEvent,
    IterationRecord,
    OpenSession,
    Registered,
    Send,
    SolveEnded,
    Stop,
)
from extods.protocol.handshake import CoordinatorHandshake
from extods.protocol.iteration_window import IterationWindow
from extods.protocol.phases import Phase, check_transition
from extods.protocol.recorder import INFEASIBLE, RunOutcome, RunRecorder, RunStatistics
from extods.protocol.settings import CoordinatorSettings
from extods.protocol.status import RunStatus
from extods.protocol.verify import FinalReport, Verifier, final_check
from extods.wire.messages import (
    SHUTDOWN_INFEASIBLE,
    ClockReply,
    ConfigAck,
    FinalSetpoints,
    Hello,
    Hello2,
    LocalUpdate,
    Message,
    SetpointsAck,
    Shutdown,
)

__all__ = ["CoordinatorMachine", "CoordinatorSession", "CoordinatorSettings", "Phase", "RunOutcome",
           "RunStatistics", "SnapshotSession"]

Setpoints = tuple[tuple[str, str, float, float], ...]

SESSION_PHASES = (Phase.BETWEEN, Phase.MEASURING, Phase.PERIOD_DATA)  # phases a session runs itself


class CoordinatorSession:
    """What a coordinator machine asks its session; this base is the single-solve answer of every hook.

    ``CoordinatorMachine`` calls ``bind`` once, then: ``registered`` when every area is configured and
    probed; ``solve_ended`` when a solve ended (before the setpoints go out); ``setpoints_of`` for each
    area's setpoints; ``setpoints_delivered`` once every configured area acknowledged them (or the final
    timeout passed). A session with phases of its own (``SESSION_PHASES``) answers their timers
    (``next_deadline``, ``on_timer``) and its own messages (``on_message``); ``deadline`` and
    ``deadline_passed`` bound a solve in time; ``iterating_due_times`` and ``resend_due`` are what it
    still transfers while a solve runs. Sessions change the machine only through its public methods.
    """

    deadline: float = np.inf  # when the running solve must end, on the driver's clock (inf: never)
    machine: CoordinatorMachine  # set by ``bind``

    def bind(self, machine: CoordinatorMachine) -> None:
        self.machine = machine

    def registered(self, now: float) -> list[Action]:
        """Every area is configured and probed: what now (the base: the first solve begins)."""
        return self.machine.begin_solve(now)

    def solve_ended(self, now: float, outcome: RunOutcome) -> None:
        """A solve ended with ``outcome`` (checked by the final audit); its setpoints go out next."""

    def setpoints_of(self, area: int) -> Setpoints:
        """The setpoints ``area`` is told to apply: the solve's (the coordinator's own solve of the area)."""
        return self.machine.solved_setpoints(area)

    def setpoints_delivered(self, now: float) -> list[Action]:
        """Every configured area acknowledged its setpoints (or the final timeout passed): what now."""
        outcome = self.machine.outcome
        return self.machine.shutdown(outcome.status if outcome else "done")

    def on_message(self, now: float, sender: int, message: Message) -> list[Action] | None:
        """A message the machine itself does not handle (None: not the session's either: unexpected)."""
        return None

    def accepts_update(self, area: int) -> bool:
        """Whether ``area``'s local updates may count now (the period session: only with the period's data)."""
        return True

    def area_reopened(self, area: int) -> None:
        """``area`` opened a new session (a restarted agent)."""

    def area_configured(self, now: float, area: int) -> list[Action]:
        """``area`` became configured after registration (a re-registered agent during the run)."""
        return []  # it joins at the next broadcast

    def deadline_passed(self, now: float) -> list[Action]:
        """``deadline`` passed while a solve ran."""
        return []

    def iterating_due_times(self) -> list[float]:
        """What the session still wants a timer for while a solve runs (besides the window's own)."""
        return []

    def resend_due(self, now: float) -> list[Action]:
        """The session's transfers due while a solve runs."""
        return []

    def next_deadline(self) -> float | None:
        """The next timer in one of the session's own phases."""
        return None

    def on_timer(self, now: float) -> list[Action]:
        """A timer in one of the session's own phases."""
        return []


class SnapshotSession(CoordinatorSession):
    """One solve per session (``extods run`` / ``extods sim``): iterate once registered, final setpoints, done."""


class CoordinatorMachine:
    """Drives consensus ADMM over agents it only reaches through returned ``Send`` actions."""

    def __init__(
        self,
        *,
        payloads: Mapping[int, bytes],
        pv_phases: Mapping[int, tuple[tuple[str, str], ...]],
        consensus: ConsensusState,
        policy: ThresholdPolicy,
        perf_counter: Callable[[], float],
        settings: CoordinatorSettings | None = None,
        wall_minus_mono_s: float = 0.0,
        config_id_base: int = 1,
        verifier: Verifier | None = None,
        session: CoordinatorSession | None = None,
    ) -> None:
        self.settings = settings or CoordinatorSettings()
        self.consensus = consensus
        self.policy = policy
        verifier = verifier or Verifier()  # default: only finiteness and lengths are checked
        self.final_report: FinalReport | None = None
        mode = self.settings.rebroadcast
        if mode not in ("wait-all", "always", "never"):
            raise ValueError(f"rebroadcast {mode!r}: expected wait-all, always or never")
        self.rebroadcasting = mode == "always" or (mode == "wait-all" and getattr(policy, "waits_for_all", False))
        self.wall_minus_mono_s = wall_minus_mono_s
        self.area_ids: tuple[int, ...] = tuple(payloads)
        self.counters: collections.Counter[str] = collections.Counter()
        self.handshake = CoordinatorHandshake(self.area_ids, self.settings.handshake, counters=self.counters)
        self.config = ConfigTransfer(payloads, self.settings, counters=self.counters, config_id_base=config_id_base)
        self.clock = ClockProbes(self.area_ids, self.settings, configured=self.config.configured, wall=self.wall)
        self.recorder = RunRecorder(self.area_ids)
        self.window = IterationWindow(
            {a: tuple(pv_phases.get(a, ())) for a in self.area_ids},
            consensus=consensus, policy=policy, verifier=verifier, settings=self.settings,
            rebroadcasting=self.rebroadcasting, clock=self.clock, recorder=self.recorder, counters=self.counters,
            wall=self.wall, perf_counter=perf_counter, on_end=self._solve_ended,
        )
        self.phase = Phase.IDLE
        self.outcome: RunOutcome | None = None
        self._register_deadline = np.inf
        self._final_acked: set[int] = set()
        self._final_next = np.inf
        self._final_deadline = np.inf
        self.started_iterating_at: float | None = None
        self._events: collections.deque[DriverEvent] = collections.deque()
        self.session = session or SnapshotSession()
        self.session.bind(self)

    # -- helpers ---------------------------------------------------------------------------------
    def wall(self, now: float) -> float:
        """The wall time of the driver's monotonic ``now``."""
        return now + self.wall_minus_mono_s

    def enter(self, phase: Phase) -> None:
        """Change the phase (``extods.protocol.phases.TRANSITIONS`` says which changes are allowed)."""
        self.phase = check_transition(self.phase, phase)

    def configured(self, area: int) -> bool:
        """``area``'s agent holds its configuration in the current session."""
        return self.config.configured(area)

    def emit(self, event: DriverEvent) -> None:
        """Queue an event for the driver (``next_event``)."""
        self._events.append(event)

    def next_event(self) -> DriverEvent | None:
        """The oldest driver event not taken yet (None: none queued)."""
        return self._events.popleft() if self._events else None

    @property
    def verifier(self) -> Verifier:
        """The update checks and the final audit (the iteration window's; replaceable before the run)."""
        return self.window.verifier

    @verifier.setter
    def verifier(self, verifier: Verifier) -> None:
        self.window.verifier = verifier

    @property
    def k(self) -> int:
        """The open (or last) iteration; -1 before iteration 0."""
        return self.window.k

    @property
    def residuals(self) -> Residuals:
        return self.window.residuals

    def drain_records(self) -> tuple[list[IterationRecord], list[AreaIterationRecord]]:
        """Hand the records appended since the last call to the results writer."""
        return self.recorder.drain()

    def radio_kpis(self) -> dict[int, dict[str, float | str]]:
        """Per area, the latest radio KPIs its agent sent (``extods-agent --kpi-cmd``; names as area_iterations.csv's
        columns: rsrp_dbm, rsrq_db, sinr_db, rssi_dbm, rat, cell_id); an area without any is absent."""
        return self.recorder.radio_kpis()

    def statistics(self) -> RunStatistics:
        """A frozen snapshot of the run for ``results/`` (summary.json, setpoints)."""
        outcome = self.outcome
        iterations = outcome.iterations if outcome else self.window.iterations
        win = self.window
        areas = tuple(
            self.recorder.area_statistics(
                a, clock_offset_s=self.clock.offset(a).offset_s, objective=win.areas[a].objective,
                pv_count=len(win.areas[a].pv_phases), setpoints=self.solved_setpoints(a),
                clock_offset_bound_s=self.clock.offset_bound_s(a))
            for a in self.area_ids
        )
        return RunStatistics(
            outcome=outcome,
            iterations=iterations,
            agents_objective=win.objective() if iterations else float("nan"),
            final_report=self.final_report,
            max_primal_residual=win.residuals.primal,
            max_dual_residual=win.residuals.dual,
            epsilon=self.settings.epsilon,
            rebroadcast=self.settings.rebroadcast,
            rebroadcasting=self.rebroadcasting,
            policy=self.policy.describe(),
            admm=self.consensus.describe(),
            counters=dict(self.counters),
            started_iterating_at=self.started_iterating_at,
            areas=areas,
            clock_source=self.settings.clock_source,
        )

    def missing_areas(self) -> list[int]:
        return self.config.missing()

    @property
    def done(self) -> bool:
        return self.phase == Phase.DONE

    def next_deadline(self) -> float | None:
        phase = self.phase
        if phase == Phase.REGISTERING:
            return min([self._register_deadline, *self.config.due_times(), *self.clock.due_times()])
        if phase == Phase.ITERATING:
            return min([self.window.next_deadline(), *self.session.iterating_due_times()])
        if phase == Phase.FINISHING:
            return min(self._final_next, self._final_deadline)
        if phase in SESSION_PHASES:
            return self.session.next_deadline()
        return None

    # -- registration and configuration --------------------------------------------------------
    def start(self, now: float) -> list[Action]:
        self.enter(Phase.REGISTERING)
        self._register_deadline = now + self.settings.register_timeout_s
        return []

    def on_handshake(self, now: float, area: int, msg: Hello | Hello2, *, addr: object, size: int) -> list[Action]:
        """A Hello or Hello2 (link-key tagged) of ``size`` bytes from source address ``addr``.

        A Hello gets at most a Challenge back (``CoordinatorHandshake``); a Hello of the open session's
        nonce is a keepalive (or, while configuring, a nudge). A valid new Hello2 opens a session:
        ``OpenSession`` (the driver installs its keys and takes ``addr`` as the area's address), then
        the configuration of the (re-)registered area.
        """
        if area not in self.config.areas or self.phase == Phase.DONE:
            self.counters["unknown_area" if area not in self.config.areas else "late_handshake"] += 1
            return []
        if isinstance(msg, Hello):
            if msg.area != area:
                self.counters["unknown_area"] += 1
                return []
            if self.config.is_open_hello(area, msg.nonce):
                return self.config.nudge(now, area)
            return self.handshake.challenge(now, area, msg, addr=addr, size=size)
        verdict = self.handshake.accept(now, area, msg, addr=addr, current_nonce_c=self.config.open_nonce_c(area))
        if verdict == "current":
            return self.config.nudge(now, area)
        if verdict != "new":
            return []
        self.clock.reset(area)
        out: list[Action] = [OpenSession(area, msg.nonce_a, msg.nonce_c, addr),
                             *self.config.open_session(now, area, msg)]
        self.session.area_reopened(area)
        return out

    def _on_config_ack(self, now: float, area: int, msg: ConfigAck) -> list[Action]:
        out, ready = self.config.on_ack(now, area, msg)
        if not ready:
            return out
        if self.phase == Phase.REGISTERING:
            self.clock.arm(now, area)
            return self.clock.probe(now)
        return self.session.area_configured(now, area)

    def _on_clock_reply(self, now: float, area: int, msg: ClockReply) -> list[Action]:
        self.clock.on_reply(now, area, msg)
        return self._maybe_registered(now)

    def _maybe_registered(self, now: float) -> list[Action]:
        if self.phase != Phase.REGISTERING or not self.clock.complete():
            return []
        self.started_iterating_at = now
        self.emit(Registered(now))
        return self.session.registered(now)

    # -- solves (called by sessions) ------------------------------------------------------------
    def begin_solve(self, now: float, *, k0: int = 0) -> list[Action]:
        """Begin a solve from the consensus state as it stands, iteration numbers from ``k0``."""
        self.enter(Phase.ITERATING)
        return self.window.start(now, k0=k0)

    def forget_solve(self) -> None:
        """Before another solve of the session: the previous solve's outcome, audit and acks are history."""
        self.outcome = None
        self.final_report = None
        self._final_acked = set()

    def solved_setpoints(self, area: int) -> Setpoints:
        """(pv, phase, p_kw, q_kvar) of ``area`` from the solve (whatever its outcome): the coordinator's own
        solve of the area's problem at the broadcast its last used update answered (the final check's), or
        that update's own setpoints where there is no own solve (no recompute, or it failed)."""
        report = self.final_report
        own = report.setpoints.get(area) if report is not None else None
        return self.window.areas[area].setpoints(own)

    def setpoints_of(self, area: int) -> Setpoints:
        """What ``area`` is (or was) told to apply: the session's choice."""
        return self.session.setpoints_of(area)

    def _solve_ended(self, now: float, reason: RunStatus, message: str) -> list[Action]:
        """The iteration window's solve ended (converged, max_iter, implausible, policy_error)."""
        return self.finish(now, reason, message)

    def finish(self, now: float, reason: RunStatus, message: str = "") -> list[Action]:
        """End the solve with ``reason`` (after the final audit), tell the session, send the setpoints."""
        self.final_report = self._final_check()
        if reason == RunStatus.CONVERGED and self.verifier.recompute is not None:
            if self.final_report is None:
                reason = RunStatus.INCONSISTENT
                message = "the power flow at the final setpoints could not be recomputed"
            elif not self.final_report.agrees:
                reason, message = RunStatus.INCONSISTENT, self.final_report.message
        self.outcome = RunOutcome(reason, self.window.iterations, message)
        self.enter(Phase.FINISHING)
        self._final_deadline = now + self.settings.final_timeout_s
        self.session.solve_ended(now, self.outcome)
        self.emit(SolveEnded(now, self.outcome))
        return self._send_finals(now)

    def _final_check(self) -> FinalReport | None:
        """The power flow at the final setpoints against the agents' reports (None: not possible)."""
        recompute = self.verifier.recompute
        areas = self.window.areas
        if recompute is None or any(w.used_input is None for w in areas.values()):
            return None
        try:
            return final_check(recompute, {a: w.pv for a, w in areas.items()},
                               {a: w.used_input for a, w in areas.items() if w.used_input is not None},
                               {a: w.objective for a, w in areas.items()},
                               {a: w.used_gamma for a, w in areas.items()},
                               self.consensus.index, self.verifier.settings, self.verifier.limits)
        except Exception:  # the coordinator's own model failed: no check, and no "converged" either
            self.counters["final_check_failed"] += 1
            return None

    def _send_finals(self, now: float) -> list[Action]:
        self._final_next = now + self.settings.final_retransmit_s
        converged = self.outcome is not None and self.outcome.status == RunStatus.CONVERGED
        return [
            Send(a, FinalSetpoints(converged=converged, setpoints=self.setpoints_of(a)))
            for a in self.area_ids
            if self.config.configured(a) and a not in self._final_acked
        ]

    def unacknowledged(self) -> tuple[int, ...]:
        """The areas that have not acknowledged the solve's setpoints (yet)."""
        return tuple(a for a in self.area_ids if a not in self._final_acked)

    def setpoints_ack_ok(self, area: int, msg: SetpointsAck) -> bool:
        """Whether a SetpointsAck acknowledges what was sent: its ``count`` must be the number of setpoint
        rows of the area's FinalSetpoints; another count is counted (``bad_setpoints_ack``) and not taken
        as the ack (the setpoints are resent until the final timeout)."""
        if msg.count == len(self.setpoints_of(area)):
            return True
        self.counters["bad_setpoints_ack"] += 1
        return False

    # -- the end -------------------------------------------------------------------------------
    def shutdown(self, reason: str) -> list[Action]:
        """End the session: every iteration gets its outcome, Shutdown to every agent, ``Stop``."""
        self.window.flush_lost()
        self.enter(Phase.DONE)
        out: list[Action] = [Send(a, Shutdown(reason=reason)) for a in self.area_ids]
        return out + out + [Stop(reason)]  # twice: a lost Shutdown only costs the agent a silence timeout

    def close(self, now: float, reason: str = "done") -> list[Action]:
        """End the session at the driver's request (between periods, or cutting a solve short)."""
        if self.phase == Phase.DONE:
            return []
        self.window.stop()
        return self.shutdown(reason)

    # -- inputs ----------------------------------------------------------------------------------
    def on_message(self, now: float, sender: int, message: Message) -> list[Action]:
        """A decoded, authenticated datagram from agent ``sender``."""
        if sender not in self.config.areas:
            self.counters["unknown_area"] += 1
            return []
        if isinstance(message, Hello | Hello2):  # a driver should have called on_handshake (no address here)
            self.counters["unexpected"] += 1
            return []
        if isinstance(message, ConfigAck):
            return self._on_config_ack(now, sender, message)
        if isinstance(message, ClockReply):
            return self._on_clock_reply(now, sender, message)
        if isinstance(message, LocalUpdate):
            if not self.session.accepts_update(sender):
                return []
            return self.window.on_update(now, sender, message)
        if isinstance(message, SetpointsAck):
            if self.phase == Phase.FINISHING and self.setpoints_ack_ok(sender, message):
                self._final_acked.add(sender)
                if all(a in self._final_acked or not self.config.configured(a) for a in self.area_ids):
                    return self.session.setpoints_delivered(now)
            return []
        if isinstance(message, Shutdown):
            return self._on_agent_shutdown(sender, message)
        out = self.session.on_message(now, sender, message)
        if out is None:
            self.counters["unexpected"] += 1
            return []
        return out

    def on_timer(self, now: float) -> list[Action]:
        phase = self.phase
        if phase == Phase.REGISTERING:
            return self._registering_timer(now)
        if phase == Phase.ITERATING:
            if now >= self.session.deadline:
                return self.session.deadline_passed(now)
            return self.session.resend_due(now) + self.window.on_timer(now)
        if phase == Phase.FINISHING:
            if now >= self._final_deadline:
                return self.session.setpoints_delivered(now)
            if now >= self._final_next:
                return self._send_finals(now)
            return []
        if phase in SESSION_PHASES:
            return self.session.on_timer(now)
        return []

    def _on_agent_shutdown(self, area: int, msg: Shutdown) -> list[Action]:
        """An agent says its area problem has no feasible point (its first solve, before it reports ready):
        no retry can help, so the run ends with status ``infeasible`` naming the area. Any other Shutdown
        from an agent is counted and ignored."""
        if self.phase != Phase.REGISTERING or not msg.reason.startswith(SHUTDOWN_INFEASIBLE):
            self.counters["agent_shutdown"] += 1
            return []
        why = msg.reason[len(SHUTDOWN_INFEASIBLE):].strip() or "its area problem has no feasible point"
        self.outcome = RunOutcome(INFEASIBLE, 0, f"area {area}: {why}")
        return self.shutdown(INFEASIBLE)

    def _registering_timer(self, now: float) -> list[Action]:
        if now >= self._register_deadline:
            missing = self.missing_areas()
            areas = ", ".join(map(str, missing))
            self.outcome = RunOutcome(RunStatus.REGISTRATION_TIMEOUT, 0, f"no ready agent for area(s) {areas}")
            return self.shutdown(RunStatus.REGISTRATION_TIMEOUT)
        out = self.config.resend_due(now)
        out += self.clock.probe(now)
        if self.clock.all_sent():
            if self.clock.all_answered():
                out += self._maybe_registered(now)
            elif now >= self.clock.retry_at():
                out += self.clock.retry_unanswered(now)
        return out
