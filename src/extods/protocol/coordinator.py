"""The coordinator as a sans-IO state machine: registration, configuration, clock probes, ADMM.

Phases: ``registering`` (a version 2 handshake per area, Hello -> Challenge -> Hello2, see
``extods.protocol.handshake``; then each area's configuration in acked, retransmitted chunks; an area
is ready once its agent reports its problem built and solved once; then a few clock probes; iteration
0 begins when every area is ready and probed) -> ``iterating`` (broadcast tau and lambda, wait for
the local updates as long as the threshold policy allows, consensus, repeat) -> ``finishing``
(final setpoints to every agent, acked) -> ``done``.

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
- ``RunRecorder`` (``protocol/recorder.py``): the records and per-area tallies; ``results/`` reads a
  run only through ``drain_records()`` and the frozen ``statistics()`` snapshot.

The ADMM arithmetic (method, stopping rule, per-entry rho carried by the broadcast when the method sets
it) is ``extods.admm``'s; the machine tells it whether every update of the iteration was fresh.

``now`` is the driver's monotonic clock; wall stamps are ``now + wall_minus_mono_s``. The consensus
step Tcc is timed with the driver's ``perf_counter`` (``extods.case.builder.build_coordinator`` passes the
live clock or the simulator's); datagram sequence numbers are the codec's (``extods.wire``). The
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
from extods.protocol.events import Action, AreaIterationRecord, IterationRecord, OpenSession, Send, Stop
from extods.protocol.handshake import CoordinatorHandshake
from extods.protocol.iteration_window import IterationWindow
from extods.protocol.recorder import RunOutcome, RunRecorder, RunStatistics
from extods.protocol.settings import CoordinatorSettings
from extods.protocol.status import RunStatus
from extods.protocol.verify import FinalReport, Verifier, final_check
from extods.wire.messages import (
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

__all__ = ["CoordinatorMachine", "CoordinatorSettings", "RunOutcome", "RunStatistics"]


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
        self.clock = ClockProbes(self.area_ids, self.settings, configured=self.config.configured, wall=self._wall)
        self.recorder = RunRecorder(self.area_ids)
        self.window = IterationWindow(
            {a: tuple(pv_phases.get(a, ())) for a in self.area_ids},
            consensus=consensus, policy=policy, verifier=verifier, settings=self.settings,
            rebroadcasting=self.rebroadcasting, clock=self.clock, recorder=self.recorder, counters=self.counters,
            wall=self._wall, perf_counter=perf_counter, on_end=self._solve_ended,
        )
        self.phase = "idle"
        self.outcome: RunOutcome | None = None
        self._register_deadline = np.inf
        self._final_acked: set[int] = set()
        self._final_next = np.inf
        self._final_deadline = np.inf
        self.started_iterating_at: float | None = None

    # -- helpers ---------------------------------------------------------------------------------
    def _wall(self, now: float) -> float:
        return now + self.wall_minus_mono_s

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

    def statistics(self) -> RunStatistics:
        """A frozen snapshot of the run for ``results/`` (summary.json, setpoints)."""
        outcome = self.outcome
        iterations = outcome.iterations if outcome else self.window.iterations
        win = self.window
        areas = tuple(
            self.recorder.area_statistics(
                a, clock_offset_s=self.clock.offset(a).offset_s, objective=win.areas[a].objective,
                pv_count=len(win.areas[a].pv_phases), setpoints=win.areas[a].setpoints())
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
        )

    def missing_areas(self) -> list[int]:
        return self.config.missing()

    @property
    def done(self) -> bool:
        return self.phase == "done"

    def next_deadline(self) -> float | None:
        if self.phase == "registering":
            return min([self._register_deadline, *self.config.due_times(), *self.clock.due_times()])
        if self.phase == "iterating":
            return self.window.next_deadline()
        if self.phase == "finishing":
            return min(self._final_next, self._final_deadline)
        return None

    # -- registration and configuration --------------------------------------------------------
    def start(self, now: float) -> list[Action]:
        self.phase = "registering"
        self._register_deadline = now + self.settings.register_timeout_s
        return []

    def on_handshake(self, now: float, area: int, msg: Hello | Hello2, *, addr: object, size: int) -> list[Action]:
        """A Hello or Hello2 (link-key tagged) of ``size`` bytes from source address ``addr``.

        A Hello gets at most a Challenge back (``CoordinatorHandshake``); a Hello of the open session's
        nonce is a keepalive (or, while configuring, a nudge). A valid new Hello2 opens a session:
        ``OpenSession`` (the driver installs its keys and takes ``addr`` as the area's address), then
        the configuration of the (re-)registered area.
        """
        if area not in self.config.areas or self.phase == "done":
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
        return [OpenSession(area, msg.nonce_a, msg.nonce_c, addr), *self.config.open_session(now, area, msg)]

    def _on_config_ack(self, now: float, area: int, msg: ConfigAck) -> list[Action]:
        out, ready = self.config.on_ack(now, area, msg)
        if not ready:
            return out
        if self.phase == "registering":
            self.clock.arm(now, area)
            return self.clock.probe(now)
        return []  # a re-registered agent during the run: it joins at the next broadcast

    def _on_clock_reply(self, now: float, area: int, msg: ClockReply) -> list[Action]:
        self.clock.on_reply(now, area, msg)
        return self._maybe_begin(now)

    def _maybe_begin(self, now: float) -> list[Action]:
        if self.phase != "registering" or not self.clock.complete():
            return []
        self.phase = "iterating"
        self.started_iterating_at = now
        return self.window.start(now)

    # -- the end -------------------------------------------------------------------------------
    def setpoints_of(self, area: int) -> tuple[tuple[str, str, float, float], ...]:
        return self.window.areas[area].setpoints()

    def _solve_ended(self, now: float, reason: RunStatus, message: str) -> list[Action]:
        """The iteration window's solve ended (converged, max_iter, implausible, policy_error): finish the run.

        The one place that decides what follows a solve (a session running one solve per period would
        start the window again here instead).
        """
        return self._finish(now, reason, message)

    def _finish(self, now: float, reason: RunStatus, message: str = "") -> list[Action]:
        self.final_report = self._final_check()
        if reason == RunStatus.CONVERGED and self.verifier.recompute is not None:
            if self.final_report is None:
                reason = RunStatus.INCONSISTENT
                message = "the power flow at the final setpoints could not be recomputed"
            elif not self.final_report.agrees:
                reason, message = RunStatus.INCONSISTENT, self.final_report.message
        self.outcome = RunOutcome(reason, self.window.iterations, message)
        self.phase = "finishing"
        self._final_deadline = now + self.settings.final_timeout_s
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

    def _shutdown(self, reason: str) -> list[Action]:
        self.window.flush_lost()
        self.phase = "done"
        out: list[Action] = [Send(a, Shutdown(reason=reason)) for a in self.area_ids]
        return out + out + [Stop(reason)]  # twice: a lost Shutdown only costs the agent a silence timeout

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
            return self.window.on_update(now, sender, message)
        if isinstance(message, SetpointsAck):
            if self.phase == "finishing":
                self._final_acked.add(sender)
                if all(a in self._final_acked or not self.config.configured(a) for a in self.area_ids):
                    return self._shutdown(self.outcome.status if self.outcome else "done")
            return []
        self.counters["unexpected"] += 1
        return []

    def on_timer(self, now: float) -> list[Action]:
        if self.phase == "registering":
            if now >= self._register_deadline:
                missing = self.missing_areas()
                areas = ", ".join(map(str, missing))
                self.outcome = RunOutcome(RunStatus.REGISTRATION_TIMEOUT, 0, f"no ready agent for area(s) {areas}")
                return self._shutdown(RunStatus.REGISTRATION_TIMEOUT)
            out = self.config.resend_due(now)
            out += self.clock.probe(now)
            if self.clock.all_sent():
                if self.clock.all_answered():
                    out += self._maybe_begin(now)
                elif now >= self.clock.retry_at():
                    out += self.clock.retry_unanswered(now)
            return out
        if self.phase == "iterating":
            return self.window.on_timer(now)
        if self.phase == "finishing":
            if now >= self._final_deadline:
                return self._shutdown(self.outcome.status if self.outcome else "done")
            if now >= self._final_next:
                return self._send_finals(now)
        return []
