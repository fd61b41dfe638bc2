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

The ADMM arithmetic (method, stopping rule, per-entry rho carried by the broadcast when the method sets
it) is ``extods.admm``'s; the machine tells it whether every update of the iteration was fresh.

``now`` is the driver's monotonic clock; wall stamps are ``now + wall_minus_mono_s``.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from extods.admm.consensus import ConsensusState, Residuals, stop_reason
from extods.clock.offset import OffsetEstimator, rtt_s
from extods.policy.base import DelaySample, ThresholdPolicy, check_threshold
from extods.protocol.events import Action, AreaIterationRecord, IterationRecord, OpenSession, Send, Stop
from extods.protocol.handshake import CoordinatorHandshake, HandshakeSettings
from extods.protocol.verify import FinalReport, Verifier, check_update, final_check, timing_ok
from extods.wire.chunks import split_payload
from extods.wire.messages import (
    Broadcast,
    ClockProbe,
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

NAN = float("nan")


@dataclass(frozen=True)
class CoordinatorSettings:
    epsilon: float = 1e-4
    max_iter: int = 1000
    register_timeout_s: float = 30.0
    chunk_retransmit_s: float = 0.3
    chunk_window: int = 32
    ready_prompt_s: float = 1.0  # every chunk acked, agent not ready yet: resend one chunk this often
    handshake: HandshakeSettings = field(default_factory=HandshakeSettings)
    probes: int = 4
    probe_interval_s: float = 0.01
    probe_timeout_s: float = 2.0
    final_retransmit_s: float = 0.3
    final_timeout_s: float = 3.0
    # while a window is open, an overdue area gets the broadcast again (ARQ; a lost datagram then costs
    # about one retransmission timeout instead of the rest of a long window such as wait-all's ceiling)
    rebroadcast_factor: float = 3.0  # timeout = factor x the area's recent median D ...
    rebroadcast_min_s: float = 0.25  # ... but at least this
    rebroadcast_initial_s: float = 1.0  # before any D was measured
    rebroadcast: str = "wait-all"  # re-broadcast under: "wait-all" (that policy only), "always", "never"


@dataclass
class AreaSession:
    """The coordinator's view of one agent."""

    area: int
    payload: bytes
    pv_phases: tuple[tuple[str, str], ...]  # (pv, phase) in the order the agent reports them
    config_id: int = 0
    chunks: list = field(default_factory=list)
    acked: set[int] = field(default_factory=set)
    sent: set[int] = field(default_factory=set)
    registered: bool = False
    configured: bool = False  # every chunk acked and the agent ready (built and solved once)
    nonce: bytes | None = None  # the open session's handshake nonces
    nonce_c: bytes | None = None
    last_chunk_send: float = -np.inf
    probes_sent: int = 0
    probes_answered: int = 0
    next_probe: float = np.inf
    offset: OffsetEstimator = field(default_factory=lambda: OffsetEstimator(window=16))
    # per-iteration bookkeeping
    t1: dict[int, float] = field(default_factory=dict)
    answered: set[int] = field(default_factory=set)
    newest_answered: int = -1
    objective: float = NAN
    pv: np.ndarray = field(default_factory=lambda: np.zeros(0))
    on_time: int = 0
    late: int = 0
    lost: int = 0
    failed: int = 0
    rtt: list[float] = field(default_factory=list)
    t_lo: list[float] = field(default_factory=list)
    d: list[float] = field(default_factory=list)
    hold: list[float] = field(default_factory=list)  # (t3 - t2) - Tlo: the agent's time beyond its solve
    final_acked: bool = False
    rebroadcasts: int = 0
    rebroadcast_iterations: set[int] = field(default_factory=set)
    ambiguous: int = 0  # updates of re-broadcast iterations: not used as delay samples (Karn's rule)
    lost_iterations: set[int] = field(default_factory=set)  # recorded lost: a straggler gets no second row
    implausible: int = 0  # updates dropped by the verifier
    implausible_run: int = 0  # ... in a row (a plausible update resets it)
    used_input: Broadcast | None = None  # the broadcast the last used update answered (for the final audit)
    used_gamma: np.ndarray = field(default_factory=lambda: np.zeros(0))  # ... and the gamma it reported


@dataclass(frozen=True)
class RunOutcome:
    status: str  # converged | max_iter | registration_timeout
    iterations: int
    message: str = ""


class CoordinatorMachine:
    """Drives consensus ADMM over agents it only reaches through returned ``Send`` actions."""

    def __init__(
        self,
        *,
        payloads: Mapping[int, bytes],
        pv_phases: Mapping[int, tuple[tuple[str, str], ...]],
        consensus: ConsensusState,
        policy: ThresholdPolicy,
        settings: CoordinatorSettings | None = None,
        wall_minus_mono_s: float = 0.0,
        perf_counter: Callable[[], float] = time.perf_counter,
        config_id_base: int = 1,
        verifier: Verifier | None = None,
    ) -> None:
        self.settings = settings or CoordinatorSettings()
        self.consensus = consensus
        self.policy = policy
        self.verifier = verifier or Verifier()  # default: only finiteness and lengths are checked
        self.final_report: FinalReport | None = None
        mode = self.settings.rebroadcast
        if mode not in ("wait-all", "always", "never"):
            raise ValueError(f"rebroadcast {mode!r}: expected wait-all, always or never")
        self.rebroadcasting = mode == "always" or (mode == "wait-all" and getattr(policy, "name", "") == "wait-all")
        self.wall_minus_mono_s = wall_minus_mono_s
        self._perf = perf_counter
        self.areas: dict[int, AreaSession] = {
            a: AreaSession(area=a, payload=p, pv_phases=tuple(pv_phases.get(a, ()))) for a, p in payloads.items()
        }
        self.counters: collections.Counter[str] = collections.Counter()
        self.handshake = CoordinatorHandshake(self.areas, self.settings.handshake, counters=self.counters)
        self._config_id_next = config_id_base
        self.phase = "idle"
        self.iteration_records: list[IterationRecord] = []
        self.area_records: list[AreaIterationRecord] = []
        self.outcome: RunOutcome | None = None
        self.k = -1
        self.residuals = Residuals(np.inf, np.inf)
        self._register_deadline = np.inf
        self._window_start = 0.0
        self._deadline = np.inf
        self._threshold = 0.0
        self._waiting: set[int] = set()
        self._fresh: set[int] = set()  # areas whose on-time, solved update this iteration holds
        self._broadcasts: dict[int, Broadcast] = {}
        self._rebroadcast_at: dict[int, float] = {}
        self._rebroadcast_gap: dict[int, float] = {}
        self._final_next = np.inf
        self._final_deadline = np.inf
        self.started_iterating_at: float | None = None

    # -- helpers ---------------------------------------------------------------------------------
    def _wall(self, now: float) -> float:
        return now + self.wall_minus_mono_s

    def drain_records(self) -> tuple[list[IterationRecord], list[AreaIterationRecord]]:
        """Hand the records appended since the last call to the results writer."""
        its, self.iteration_records = self.iteration_records, []
        ars, self.area_records = self.area_records, []
        return its, ars

    def missing_areas(self) -> list[int]:
        return sorted(a for a, s in self.areas.items() if not s.configured)

    @property
    def done(self) -> bool:
        return self.phase == "done"

    def next_deadline(self) -> float | None:
        if self.phase == "registering":
            times = [self._register_deadline]
            for s in self.areas.values():
                if s.registered and not s.configured and s.chunks:
                    times.append(s.last_chunk_send + self._chunk_gap_s(s))
                if s.configured and s.probes_sent < self.settings.probes:
                    times.append(s.next_probe)
            if self._probes_all_sent() and not all(s.probes_answered for s in self.areas.values()):
                times.append(self._probe_retry_at())  # every probe of some area was lost: probe it again then
            return min(times)
        if self.phase == "iterating":
            pending = [self._rebroadcast_at[a] for a in self._waiting if a in self._rebroadcast_at]
            return min([self._deadline, *pending])
        if self.phase == "finishing":
            return min(self._final_next, self._final_deadline)
        return None

    # -- registration and configuration --------------------------------------------------------
    def start(self, now: float) -> list[Action]:
        self.phase = "registering"
        self._register_deadline = now + self.settings.register_timeout_s
        return []

    def _send_chunks(self, now: float, s: AreaSession, *, fresh_only: bool = False) -> list[Action]:
        """Unacked chunks, at most ``chunk_window`` in flight (``fresh_only``: none sent before)."""
        s.last_chunk_send = now
        unacked = [c for c in s.chunks if c.index not in s.acked]
        if fresh_only:
            in_flight = sum(1 for c in unacked if c.index in s.sent)
            batch = [c for c in unacked if c.index not in s.sent][: max(0, self.settings.chunk_window - in_flight)]
        else:
            batch = unacked[: self.settings.chunk_window]
        s.sent.update(c.index for c in batch)
        return [Send(s.area, c) for c in batch]

    def _chunk_gap_s(self, s: AreaSession) -> float:
        """How long after the last chunk send the next one is due (unacked chunks, or a ready prompt)."""
        if len(s.acked) < len(s.chunks):
            return self.settings.chunk_retransmit_s
        return self.settings.ready_prompt_s

    def _resend_chunks(self, now: float, s: AreaSession) -> list[Action]:
        """Unacked chunks again, or (all acked, agent not ready) the last one as a prompt for its ready ack."""
        if len(s.acked) < len(s.chunks):
            return self._send_chunks(now, s)
        s.last_chunk_send = now
        return [Send(s.area, s.chunks[-1])]

    def _nudge(self, now: float, s: AreaSession) -> list[Action]:
        """A repeated Hello/Hello2 of the open session while configuring: resend, at most once per gap."""
        if s.configured or not s.chunks or now < s.last_chunk_send + self._chunk_gap_s(s):
            self.counters["keepalive_hello" if s.configured else "nudge_rate_limited"] += 1
            return []
        return self._resend_chunks(now, s)

    def on_handshake(self, now: float, area: int, msg: Hello | Hello2, *, addr: object, size: int) -> list[Action]:
        """A Hello or Hello2 (link-key tagged) of ``size`` bytes from source address ``addr``.

        A Hello gets at most a Challenge back (``CoordinatorHandshake``); a Hello of the open session's
        nonce is a keepalive (or, while configuring, a nudge). A valid new Hello2 opens a session:
        ``OpenSession`` (the driver installs its keys and takes ``addr`` as the area's address), then
        the configuration of the (re-)registered area.
        """
        s = self.areas.get(area)
        if s is None or self.phase == "done":
            self.counters["unknown_area" if s is None else "late_handshake"] += 1
            return []
        if isinstance(msg, Hello):
            if msg.area != area:
                self.counters["unknown_area"] += 1
                return []
            if s.registered and s.nonce == msg.nonce:
                return self._nudge(now, s)
            return self.handshake.challenge(now, area, msg, addr=addr, size=size)
        verdict = self.handshake.accept(now, area, msg, addr=addr, current_nonce_c=s.nonce_c if s.registered else None)
        if verdict == "current":
            return self._nudge(now, s)
        if verdict != "new":
            return []
        return [OpenSession(area, msg.nonce_a, msg.nonce_c, addr), *self._on_session_open(now, s, msg)]

    def _on_session_open(self, now: float, s: AreaSession, msg: Hello2) -> list[Action]:
        if s.registered:
            self.counters["reregistered"] += 1
        s.registered, s.configured, s.nonce, s.nonce_c = True, False, msg.nonce_a, msg.nonce_c
        s.config_id = self._config_id_next
        self._config_id_next += 1
        s.chunks = split_payload(s.payload, config_id=s.config_id)
        s.acked = set()
        s.sent = set()
        s.probes_sent = s.probes_answered = 0
        return self._send_chunks(now, s)

    def _on_config_ack(self, now: float, area: int, msg: ConfigAck) -> list[Action]:
        s = self.areas[area]
        if msg.config_id != s.config_id or s.configured:
            return []
        s.acked.update(i for i in msg.received if 0 <= i < len(s.chunks))
        if len(s.acked) < len(s.chunks):
            return self._send_chunks(now, s, fresh_only=True)
        if not msg.ready:  # transferred; the agent confirms once its problem is built and solved once
            return []
        s.configured = True
        if self.phase == "registering":
            s.next_probe = now
            return self._probe(now)
        return []  # a re-registered agent during the run: it joins at the next broadcast

    def _probe(self, now: float) -> list[Action]:
        out: list[Action] = []
        for s in self.areas.values():
            if s.configured and s.probes_sent < self.settings.probes and now >= s.next_probe:
                s.probes_sent += 1
                s.next_probe = now + self.settings.probe_interval_s
                out.append(Send(s.area, ClockProbe(t1=self._wall(now))))
        return out

    def _probes_all_sent(self) -> bool:
        return all(s.configured and s.probes_sent >= self.settings.probes for s in self.areas.values())

    def _probe_retry_at(self) -> float:
        return max(s.next_probe for s in self.areas.values()) + self.settings.probe_timeout_s

    def _on_clock_reply(self, now: float, area: int, msg: ClockReply) -> list[Action]:
        s = self.areas[area]
        s.offset.add(msg.t1, msg.t2, msg.t3, self._wall(now))
        s.probes_answered += 1
        return self._maybe_begin(now)

    def _maybe_begin(self, now: float) -> list[Action]:
        if self.phase != "registering":
            return []
        probes = self.settings.probes
        ready = all(s.configured and s.probes_sent >= probes and s.probes_answered >= 1 for s in self.areas.values())
        if not ready:
            return []
        self.phase = "iterating"
        self.started_iterating_at = now
        return self._begin_iteration(now)

    # -- iterations ----------------------------------------------------------------------------
    def _begin_iteration(self, now: float) -> list[Action]:
        self.k += 1
        k = self.k
        try:
            self._threshold = check_threshold(self.policy, k, self.policy.threshold_s(k))
        except ValueError as exc:
            self.k -= 1  # iteration k never started
            return self._finish(now, "policy_error", str(exc))
        self._window_start = now
        self._deadline = now + self._threshold
        self._waiting = set(self.areas)
        self._fresh = set()
        t1 = self._wall(now)
        out: list[Action] = []
        self._rebroadcast_at, self._rebroadcast_gap = {}, {}
        for a, s in self.areas.items():
            tau, lam = self.consensus.local_view(a)
            rho = self.consensus.broadcast_rho(a)  # per-entry rho when the method sets it, else not sent
            s.t1[k] = t1
            self._broadcasts[a] = Broadcast(iteration=k, tau=tau, lam=lam, t1=t1,
                                            rho=np.zeros(0) if rho is None else rho)
            out.append(Send(a, self._broadcasts[a], iteration=k))
            timeout = self._rebroadcast_timeout(s)
            if self.rebroadcasting and timeout < self._threshold:
                self._rebroadcast_at[a] = now + timeout
                self._rebroadcast_gap[a] = timeout
        return out

    def _rebroadcast_timeout(self, s: AreaSession) -> float:
        cfg = self.settings
        if not s.d:
            return cfg.rebroadcast_initial_s
        return max(cfg.rebroadcast_min_s, cfg.rebroadcast_factor * float(np.median(s.d[-10:])))

    def _rebroadcast(self, now: float) -> list[Action]:
        """Send the open iteration's broadcast again to every area whose update is overdue (doubling back-off)."""
        out: list[Action] = []
        for a in sorted(self._waiting):
            at = self._rebroadcast_at.get(a)
            if at is None or now < at:
                continue
            self.areas[a].rebroadcasts += 1
            self.areas[a].rebroadcast_iterations.add(self.k)
            self._rebroadcast_gap[a] *= 2.0
            self._rebroadcast_at[a] = now + self._rebroadcast_gap[a]
            out.append(Send(a, self._broadcasts[a], iteration=self.k))
        return out

    def _on_update(self, now: float, area: int, msg: LocalUpdate) -> list[Action]:
        s = self.areas[area]
        j = msg.iteration
        if j > self.k or j not in s.t1:
            self.counters["unknown_iteration"] += 1
            return []
        if j in s.answered:
            self.counters["duplicate_update"] += 1
            return []
        s.answered.add(j)
        if j in s.lost_iterations:  # overtaken by a newer update and recorded lost: one outcome per (area, k)
            self.counters["arrived_after_lost"] += 1
            return []
        solved = msg.status in ("Solved", "AlmostSolved")
        n_shared = len(self.consensus.index[area])
        problem = check_update(msg, n_shared=n_shared, n_pv=len(s.pv_phases),
                               limits=self.verifier.limits.get(area)) if solved else None
        t4 = self._wall(now)
        t1 = s.t1[j]
        timed = timing_ok(msg)  # an implausible update's stamps may be garbage too
        rtt = rtt_s(t1, msg.t2, msg.t3, t4) if timed else NAN
        # Karn's rule (as TCP's RTT estimator): after a re-broadcast the answer may belong to either copy,
        # so the exchange is no delay sample: not for the statistics, the clock filter or the policy
        retransmitted = j in s.rebroadcast_iterations
        sample = timed and not retransmitted
        if sample:
            s.offset.add(t1, msg.t2, msg.t3, t4)
        dd, du = s.offset.split(t1, msg.t2, msg.t3, t4) if timed else (None, None)
        d = rtt + msg.t_lo_s if timed else NAN
        on_time = self.phase == "iterating" and j == self.k and area in self._waiting and now <= self._deadline
        self._mark_lost_before(area, j)
        s.newest_answered = max(s.newest_answered, j)
        if retransmitted:
            s.ambiguous += 1
        elif sample:
            s.rtt.append(rtt)
            s.t_lo.append(msg.t_lo_s)
            s.d.append(d)
            s.hold.append((msg.t3 - msg.t2) - msg.t_lo_s)
        outcome = "implausible" if problem is not None else "on_time" if on_time else "late"
        self.area_records.append(
            AreaIterationRecord(
                k=j, area=area, dd_s=NAN if dd is None else dd, du_s=NAN if du is None else du,
                rtt_s=rtt if timed else NAN, t_lo_s=msg.t_lo_s if timed else NAN, d_s=d, outcome=outcome,
                retransmitted=retransmitted,
            )
        )
        try:
            if sample:
                self.policy.observe(DelaySample(area, j, rtt, msg.t_lo_s, d, dd, du, on_time and problem is None))
        except ValueError:
            self.counters["bad_timing"] += 1
        if problem is not None:  # dropped, and treated as late: the area's previous gamma stands in
            s.implausible += 1
            s.implausible_run += 1
            self.counters["implausible_update"] += 1
            limit = self.verifier.settings.implausible_limit
            if s.implausible_run >= limit and self.phase == "iterating":
                return self._finish(now, "implausible",
                                    f"area {area} sent {s.implausible_run} implausible updates in a row "
                                    f"(iteration {j}: {problem})")
        elif solved:
            s.implausible_run = 0
        if not on_time:
            if problem is None:
                s.late += 1
            return []
        self._waiting.discard(area)
        ok = solved and problem is None
        if ok:
            try:
                self.consensus.accept(area, msg.gamma)
            except ValueError:
                ok = False
        if ok:
            self._fresh.add(area)
            s.on_time += 1
            s.objective = msg.objective
            s.pv = np.array(msg.pv)
            s.used_input = self._broadcasts[area]
            s.used_gamma = np.array(msg.gamma, dtype=float)
        elif problem is None:
            s.failed += 1
            self.counters["solve_failed"] += 1
        if not self._waiting:
            return self._close_iteration(now)
        return []

    def _mark_lost_before(self, area: int, j: int) -> None:
        s = self.areas[area]
        for i in range(s.newest_answered + 1, j):
            if i not in s.answered and i in s.t1:
                self._record_lost(s, i)

    def _record_lost(self, s: AreaSession, i: int) -> None:
        s.lost += 1
        s.lost_iterations.add(i)
        self.area_records.append(AreaIterationRecord(i, s.area, NAN, NAN, NAN, NAN, NAN, "lost",
                                                     retransmitted=i in s.rebroadcast_iterations))
        self.policy.observe_lost(s.area, i)

    def _close_iteration(self, now: float) -> list[Action]:
        k = self.k
        d_k = now - self._window_start
        fresh = self._fresh == set(self.areas)
        t0 = self._perf()
        res = self.consensus.step(fresh=fresh)
        t_cc = self._perf() - t0
        self.residuals = res
        objective = float(sum(s.objective for s in self.areas.values()))
        self.iteration_records.append(
            IterationRecord(k, self._threshold, d_k, t_cc, d_k + t_cc, res.primal, res.dual, objective)
        )
        self.policy.iteration_ended(k)
        reason = stop_reason(res, k + 1, self.settings.epsilon, self.settings.max_iter, fresh=fresh)
        if reason is None:
            return self._begin_iteration(now)
        return self._finish(now, reason)

    # -- the end -------------------------------------------------------------------------------
    def setpoints_of(self, area: int) -> tuple[tuple[str, str, float, float], ...]:
        s = self.areas[area]
        n = len(s.pv_phases)
        if len(s.pv) != 2 * n:
            return ()
        return tuple((pv, ph, float(s.pv[i]), float(s.pv[n + i])) for i, (pv, ph) in enumerate(s.pv_phases))

    def _finish(self, now: float, reason: str, message: str = "") -> list[Action]:
        self.final_report = self._final_check()
        if reason == "converged" and self.verifier.recompute is not None:
            if self.final_report is None:
                reason, message = "inconsistent", "the power flow at the final setpoints could not be recomputed"
            elif not self.final_report.agrees:
                reason, message = "inconsistent", self.final_report.message
        self.outcome = RunOutcome(reason, self.k + 1, message)
        self.phase = "finishing"
        self._final_deadline = now + self.settings.final_timeout_s
        return self._send_finals(now)

    def _final_check(self) -> FinalReport | None:
        """The power flow at the final setpoints against the agents' reports (None: not possible)."""
        recompute = self.verifier.recompute
        if recompute is None or any(s.used_input is None for s in self.areas.values()):
            return None
        try:
            return final_check(recompute, {a: s.pv for a, s in self.areas.items()},
                               {a: s.used_input for a, s in self.areas.items() if s.used_input is not None},
                               {a: s.objective for a, s in self.areas.items()},
                               {a: s.used_gamma for a, s in self.areas.items()},
                               self.consensus.index, self.verifier.settings, self.verifier.limits)
        except Exception:  # the coordinator's own model failed: no check, and no "converged" either
            self.counters["final_check_failed"] += 1
            return None

    def _send_finals(self, now: float) -> list[Action]:
        self._final_next = now + self.settings.final_retransmit_s
        converged = self.outcome is not None and self.outcome.status == "converged"
        return [
            Send(a, FinalSetpoints(converged=converged, setpoints=self.setpoints_of(a)))
            for a, s in self.areas.items()
            if s.configured and not s.final_acked
        ]

    def _shutdown(self, reason: str) -> list[Action]:
        for s in self.areas.values():
            for i in sorted(set(s.t1) - s.answered - s.lost_iterations):
                if i > s.newest_answered:
                    self._record_lost(s, i)
        self.phase = "done"
        out: list[Action] = [Send(a, Shutdown(reason=reason)) for a in self.areas]
        return out + out + [Stop(reason)]  # twice: a lost Shutdown only costs the agent a silence timeout

    # -- inputs ----------------------------------------------------------------------------------
    def on_message(self, now: float, sender: int, message: Message) -> list[Action]:
        """A decoded, authenticated datagram from agent ``sender``."""
        if sender not in self.areas:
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
            return self._on_update(now, sender, message)
        if isinstance(message, SetpointsAck):
            if self.phase == "finishing":
                self.areas[sender].final_acked = True
                if all(s.final_acked or not s.configured for s in self.areas.values()):
                    return self._shutdown(self.outcome.status if self.outcome else "done")
            return []
        self.counters["unexpected"] += 1
        return []

    def on_timer(self, now: float) -> list[Action]:
        if self.phase == "registering":
            if now >= self._register_deadline:
                missing = self.missing_areas()
                areas = ", ".join(map(str, missing))
                self.outcome = RunOutcome("registration_timeout", 0, f"no ready agent for area(s) {areas}")
                return self._shutdown("registration_timeout")
            out: list[Action] = []
            for s in self.areas.values():
                if s.registered and not s.configured and s.chunks and now >= s.last_chunk_send + self._chunk_gap_s(s):
                    out += self._resend_chunks(now, s)
            out += self._probe(now)
            if self._probes_all_sent():
                if all(s.probes_answered >= 1 for s in self.areas.values()):
                    out += self._maybe_begin(now)
                elif now >= self._probe_retry_at():
                    for s in self.areas.values():
                        if s.probes_answered == 0:
                            s.probes_sent = 0  # every probe of it was lost: probe it again
                    out += self._probe(now)
            return out
        if self.phase == "iterating":
            if now >= self._deadline:
                return self._close_iteration(now)
            return self._rebroadcast(now)
        if self.phase == "finishing":
            if now >= self._final_deadline:
                return self._shutdown(self.outcome.status if self.outcome else "done")
            if now >= self._final_next:
                return self._send_finals(now)
        return []
