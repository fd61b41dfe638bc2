"""The iteration window, the coordinator's third component: one ADMM solve, iteration by iteration.

``start(now)`` begins a solve at iteration ``k0`` (0 for a run's only solve): broadcast tau and lambda
(``ConsensusState.local_view``) to every area, open a window of the threshold the policy returns, take
the updates (``on_update``), re-broadcast to overdue areas under wait-all (ARQ with doubling back-off),
close the window when every area answered or at the deadline (``on_timer``), run the consensus step,
and begin the next iteration until the stopping rule or a failure ends the solve; then the window calls
``on_end(now, reason, message)`` (the composition decides what follows: final setpoints, or, for a
later continuous operation, the next period). ``start`` may be called again for a new solve in the
same session: the per-solve bookkeeping (t1 stamps, answers, lost iterations) starts over, while the
consensus state, the policy state, the delay samples and each area's last used update carry over;
``solve`` counts the solves started.

Every (area, k) gets exactly one ``AreaIterationRecord`` (on_time, late, implausible or lost), every
closed window one ``IterationRecord``; both go to the ``RunRecorder`` with the per-area tallies.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import heapq
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from extods.admm.consensus import ConsensusState, Residuals
from extods.clock.offset import rtt_s
from extods.policy.base import DelaySample, ThresholdPolicy, check_threshold
from extods.protocol.clock_probes import ClockProbes
from extods.protocol.events import Action, AreaIterationRecord, IterationRecord, Send, UpdateOutcome
from extods.protocol.recorder import RunRecorder
from extods.protocol.settings import CoordinatorSettings
from extods.protocol.status import RunStatus
from extods.protocol.verify import Verifier, check_update, timing_ok
from extods.solver import SOLVED_STATUSES
from extods.wire.messages import Broadcast, LocalUpdate

NAN = float("nan")

EndFn = Callable[[float, RunStatus, str], list[Action]]


@dataclass
class AreaWindow:
    """One area's iteration bookkeeping: per solve (stamps, answers) and its last used update."""

    area: int
    pv_phases: tuple[tuple[str, str], ...]  # (pv, phase) in the order the agent reports them
    t1: dict[int, float] = field(default_factory=dict)  # broadcast stamp per iteration of this solve
    answered: set[int] = field(default_factory=set)
    newest_answered: int = -1
    lost_iterations: set[int] = field(default_factory=set)  # recorded lost: a straggler gets no second row
    rebroadcast_iterations: set[int] = field(default_factory=set)
    send_lag_s: dict[int, float] = field(default_factory=dict)  # iteration -> its broadcast's send after the open
    implausible_run: int = 0  # implausible updates in a row (a plausible update resets it)
    objective: float = NAN  # of the last used update
    pv: np.ndarray = field(default_factory=lambda: np.zeros(0))
    used_input: Broadcast | None = None  # the broadcast the last used update answered (for the final audit)
    used_gamma: np.ndarray = field(default_factory=lambda: np.zeros(0))  # ... and the gamma it reported

    def new_solve(self, k0: int) -> None:
        self.t1, self.answered, self.newest_answered = {}, set(), k0 - 1
        self.send_lag_s = {}
        self.lost_iterations, self.rebroadcast_iterations = set(), set()

    def setpoints(self, pv: np.ndarray | None = None) -> tuple[tuple[str, str, float, float], ...]:
        """(pv, phase, p_kw, q_kvar) of ``pv`` (p's then q's; default: the last used update's); () before one."""
        values = self.pv if pv is None else pv
        n = len(self.pv_phases)
        if len(values) != 2 * n:
            return ()
        return tuple((name, ph, float(values[i]), float(values[n + i]))
                     for i, (name, ph) in enumerate(self.pv_phases))


class IterationWindow:
    """Runs iterations of one solve at a time over every area (``start`` again for the next solve)."""

    def __init__(
        self,
        pv_phases: Mapping[int, tuple[tuple[str, str], ...]],
        *,
        consensus: ConsensusState,
        policy: ThresholdPolicy,
        verifier: Verifier,
        settings: CoordinatorSettings,
        rebroadcasting: bool,
        clock: ClockProbes,
        recorder: RunRecorder,
        counters: collections.Counter[str],
        wall: Callable[[float], float],
        perf_counter: Callable[[], float],
        on_end: EndFn,
    ) -> None:
        self.consensus = consensus
        self.policy = policy
        self.verifier = verifier
        self.settings = settings
        self.rebroadcasting = rebroadcasting
        self.clock = clock
        self.recorder = recorder
        self.counters = counters
        self._wall = wall
        self._perf = perf_counter  # times the consensus step Tcc; the driver's clock (the core reads none)
        self._on_end = on_end
        self.areas: dict[int, AreaWindow] = {a: AreaWindow(area=a, pv_phases=tuple(p)) for a, p in pv_phases.items()}
        self.solve = -1  # solves started (0: the first)
        self.k0 = 0  # the first iteration of the current solve
        self.k = -1  # the open (or last) iteration
        self.open = False  # a solve is running (updates for its open window count)
        self.residuals = Residuals(np.inf, np.inf)
        self._window_start = 0.0
        self._deadline = np.inf
        self._threshold = 0.0
        self._waiting: set[int] = set()
        self._fresh: set[int] = set()  # areas whose on-time, solved update this iteration holds
        self._broadcasts: dict[int, Broadcast] = {}
        self._rebroadcast_at: dict[int, float] = {}
        self._rebroadcast_gap: dict[int, float] = {}
        # (time, area) of every re-broadcast time set in the open iteration; entries of areas that have
        # answered or whose time moved on are dropped lazily, so next_deadline costs O(log areas) amortised
        # per call instead of a pass over the waiting areas after every update (O(areas^2) per iteration)
        self._rebroadcast_heap: list[tuple[float, int]] = []

    # -- the solve ---------------------------------------------------------------------------------
    def start(self, now: float, *, k0: int = 0) -> list[Action]:
        """Begin a solve with iteration ``k0`` from the consensus state as it stands (its tau, lambda).

        A later solve of the same session should pass ``k0 = self.k + 1``, so that iteration numbers
        (and with them the (area, k) records and the policy's view) stay unique within the session.
        """
        if self.open:
            raise RuntimeError(f"solve {self.solve} is still running")
        if self.solve >= 0:
            self.flush_lost()  # the previous solve's unanswered iterations get their outcome first
        self.solve += 1
        self.k0 = k0
        self.k = k0 - 1
        for w in self.areas.values():
            w.new_solve(k0)
        self.open = True
        return self._begin_iteration(now)

    def stop(self) -> None:
        """Stop the running solve without a consensus step (a period's deadline, the end of the session): the
        open iteration's late answers are still measured, never used."""
        self.open = False

    @property
    def iterations(self) -> int:
        """Iterations begun in the current solve."""
        return self.k - self.k0 + 1

    def next_deadline(self) -> float:
        """The window's end or the earliest re-broadcast time of an area still waited for."""
        heap = self._rebroadcast_heap
        while heap and (heap[0][1] not in self._waiting or self._rebroadcast_at.get(heap[0][1]) != heap[0][0]):
            heapq.heappop(heap)
        return min(self._deadline, heap[0][0]) if heap else self._deadline

    def on_timer(self, now: float) -> list[Action]:
        if now >= self._deadline:
            return self._close_iteration(now)
        return self._rebroadcast(now)

    def _end(self, now: float, reason: RunStatus, message: str = "") -> list[Action]:
        self.open = False
        return self._on_end(now, reason, message)

    def _begin_iteration(self, now: float) -> list[Action]:
        self.k += 1
        k = self.k
        try:
            self._threshold = check_threshold(self.policy, k, self.policy.threshold_s(k))
        except ValueError as exc:
            self.k -= 1  # iteration k never started
            return self._end(now, RunStatus.POLICY_ERROR, str(exc))
        self._window_start = now
        self._deadline = now + self._threshold
        self._waiting = set(self.areas)
        self._fresh = set()
        t1 = self._wall(now)  # each area's own send replaces it (``_stamp_broadcast``)
        out: list[Action] = []
        self._rebroadcast_at, self._rebroadcast_gap, self._rebroadcast_heap = {}, {}, []
        for a, w in self.areas.items():
            tau, lam = self.consensus.local_view(a)
            rho = self.consensus.broadcast_rho(a)  # per-entry rho when the method sets it, else not sent
            w.t1[k] = t1
            self._broadcasts[a] = Broadcast(iteration=k, tau=tau, lam=lam, t1=t1,
                                            rho=np.zeros(0) if rho is None else rho,
                                            curvature=self.consensus.wants_curvature)
            out.append(Send(a, self._broadcasts[a], iteration=k, stamp=functools.partial(self._stamp_broadcast, a, k)))
            timeout = self._rebroadcast_timeout(a)
            if self.rebroadcasting and timeout < self._threshold:
                self._rebroadcast_at[a] = now + timeout
                self._rebroadcast_gap[a] = timeout
                heapq.heappush(self._rebroadcast_heap, (now + timeout, a))
        return out

    def _stamp_broadcast(self, area: int, k: int, now: float) -> Broadcast:
        """The driver sends ``area``'s broadcast of iteration ``k`` at ``now``: that is its t1 (DESIGN.md section 3).

        The areas' broadcasts leave one after another (each is encoded and tagged in turn), so each area's RTT
        and dD start at its own send, not at the iteration's start. A re-broadcast sends the stamped copy again
        (its exchange is no delay sample: Karn's rule).
        """
        bc = self._broadcasts[area]
        if bc.iteration != k:  # a stamp called after the next iteration began (drivers stamp as they send): stale
            return bc
        stamped = dataclasses.replace(bc, t1=self._wall(now))
        self._broadcasts[area] = stamped
        self.areas[area].t1[k] = stamped.t1
        self.areas[area].send_lag_s[k] = now - self._window_start
        return stamped

    def _rebroadcast_timeout(self, area: int) -> float:
        cfg = self.settings
        recent = self.recorder.recent_d(area, 10)
        if not recent:
            return cfg.rebroadcast_initial_s
        return max(cfg.rebroadcast_min_s, cfg.rebroadcast_factor * float(np.median(recent)))

    def _rebroadcast(self, now: float) -> list[Action]:
        """Send the open iteration's broadcast again to every area whose update is overdue (doubling back-off)."""
        out: list[Action] = []
        for a in sorted(self._waiting):
            at = self._rebroadcast_at.get(a)
            if at is None or now < at:
                continue
            self.recorder.count(a, "rebroadcasts")
            self.areas[a].rebroadcast_iterations.add(self.k)
            self._rebroadcast_gap[a] *= 2.0
            self._rebroadcast_at[a] = now + self._rebroadcast_gap[a]
            heapq.heappush(self._rebroadcast_heap, (self._rebroadcast_at[a], a))
            out.append(Send(a, self._broadcasts[a], iteration=self.k))
        return out

    # -- updates -----------------------------------------------------------------------------------
    def on_update(self, now: float, area: int, msg: LocalUpdate) -> list[Action]:
        w = self.areas[area]
        rec = self.recorder
        j = msg.iteration
        if j > self.k:
            return self._wrong_iteration(now, w, j)
        if j not in w.t1:
            self.counters["unknown_iteration"] += 1
            return []
        if j in w.answered:
            self.counters["duplicate_update"] += 1
            return []
        w.answered.add(j)
        if j in w.lost_iterations:  # overtaken by a newer update and recorded lost: one outcome per (area, k)
            self.counters["arrived_after_lost"] += 1
            return []
        solved = msg.status in SOLVED_STATUSES  # exact and case-sensitive
        n_shared = len(self.consensus.index[area])
        problem = check_update(msg, n_shared=n_shared, n_pv=len(w.pv_phases),
                               limits=self.verifier.limits.get(area)) if solved else None
        if problem is None and solved and j == self.k and area in self._broadcasts:  # the method's own fields
            bc = self._broadcasts[area]
            problem = self.consensus.check_answer(area, msg, bc.tau, bc.lam)
        t4 = self._wall(now)
        t1 = w.t1[j]
        timed = timing_ok(msg)  # an implausible update's stamps may be garbage too
        rtt = rtt_s(t1, msg.t2, msg.t3, t4) if timed else NAN
        # Karn's rule (as TCP's RTT estimator): after a re-broadcast the answer may belong to either copy,
        # so the exchange is no delay sample: not for the statistics, the clock filter or the policy
        retransmitted = j in w.rebroadcast_iterations
        sample = timed and not retransmitted
        offset = self.clock.offset(area)
        if sample:
            offset.add(t1, msg.t2, msg.t3, t4)
        dd, du = self.clock.split(area, t1, msg.t2, msg.t3, t4) if timed else (None, None)
        d = rtt + msg.t_lo_s if timed else NAN
        on_time = self.open and j == self.k and area in self._waiting and now <= self._deadline
        self._mark_lost_before(w, j)
        w.newest_answered = max(w.newest_answered, j)
        if retransmitted:
            rec.count(area, "ambiguous")
        elif sample:
            rec.delay_sample(area, rtt_s=rtt, t_lo_s=msg.t_lo_s, d_s=d, hold_s=(msg.t3 - msg.t2) - msg.t_lo_s,
                             dd_s=dd, du_s=du)
        outcome = UpdateOutcome.IMPLAUSIBLE if problem is not None else UpdateOutcome.ON_TIME if on_time \
            else UpdateOutcome.LATE
        rec.area_record(
            AreaIterationRecord(
                k=j, area=area, dd_s=NAN if dd is None else dd, du_s=NAN if du is None else du,
                rtt_s=rtt if timed else NAN, t_lo_s=msg.t_lo_s if timed else NAN, d_s=d, outcome=outcome,
                retransmitted=retransmitted, send_lag_s=w.send_lag_s.pop(j, NAN), kpi=msg.kpi,
            )
        )
        try:
            if sample:
                self.policy.observe(DelaySample(area, j, rtt, msg.t_lo_s, d, dd, du, on_time and problem is None))
        except ValueError:
            self.counters["bad_timing"] += 1
        if problem is not None:  # dropped, and treated as late: the area's previous gamma stands in
            rec.count(area, "implausible")
            w.implausible_run += 1
            self.counters["implausible_update"] += 1
            limit = self.verifier.settings.implausible_limit
            if w.implausible_run >= limit and self.open:
                return self._end(now, RunStatus.IMPLAUSIBLE,
                                 f"area {area} sent {w.implausible_run} implausible updates in a row "
                                 f"(iteration {j}: {problem})")
        elif solved:
            w.implausible_run = 0
        if not on_time:
            if problem is None:
                rec.count(area, "late")
            return []
        self._waiting.discard(area)
        ok = solved and problem is None
        if ok:
            try:
                self.consensus.accept_update(area, msg)
            except ValueError:
                ok = False
        if ok:
            self._fresh.add(area)
            rec.count(area, "on_time")
            w.objective = msg.objective
            w.pv = np.array(msg.pv)
            w.used_input = self._broadcasts[area]
            w.used_gamma = np.array(msg.gamma, dtype=float)
        elif problem is None:
            rec.count(area, "failed")
            self.counters["solve_failed"] += 1
        if not self._waiting:
            return self._close_iteration(now)
        return []

    def _wrong_iteration(self, now: float, w: AreaWindow, j: int) -> list[Action]:
        """An update whose header names an iteration never broadcast (after the open one): no honest agent
        sends one. Counted, and while the area is waited for it answers the open iteration as an implausible
        update would: the wait for the area ends at once and its last used update stands in (a wait-all
        window would otherwise stall until its ceiling, every round)."""
        self.counters["wrong_iteration"] += 1
        k = self.k
        if not (self.open and w.area in self._waiting and k not in w.answered):
            return []
        w.answered.add(k)
        self._mark_lost_before(w, k)
        w.newest_answered = max(w.newest_answered, k)
        self.recorder.area_record(AreaIterationRecord(k, w.area, NAN, NAN, NAN, NAN, NAN, UpdateOutcome.IMPLAUSIBLE,
                                                      retransmitted=k in w.rebroadcast_iterations))
        self.recorder.count(w.area, "implausible")
        self.counters["implausible_update"] += 1
        w.implausible_run += 1
        if w.implausible_run >= self.verifier.settings.implausible_limit:
            return self._end(now, "implausible", f"area {w.area} sent {w.implausible_run} implausible updates in "
                             f"a row (iteration {k}: the header claims iteration {j}, not yet broadcast)")
        self._waiting.discard(w.area)
        return self._close_iteration(now) if not self._waiting else []

    def _mark_lost_before(self, w: AreaWindow, j: int) -> None:
        for i in range(w.newest_answered + 1, j):
            if i not in w.answered and i in w.t1:
                self._record_lost(w, i)

    def _record_lost(self, w: AreaWindow, i: int) -> None:
        self.recorder.count(w.area, "lost")
        w.lost_iterations.add(i)
        self.recorder.area_record(AreaIterationRecord(i, w.area, NAN, NAN, NAN, NAN, NAN, UpdateOutcome.LOST,
                                                      retransmitted=i in w.rebroadcast_iterations,
                                                      send_lag_s=w.send_lag_s.pop(i, NAN)))
        self.policy.observe_lost(w.area, i)

    def flush_lost(self) -> None:
        """Record lost every iteration of the solve an area never answered (nor answered a later one of)."""
        for w in self.areas.values():
            for i in sorted(set(w.t1) - w.answered - w.lost_iterations):
                if i > w.newest_answered:
                    self._record_lost(w, i)

    def _close_iteration(self, now: float) -> list[Action]:
        k = self.k
        d_k = now - self._window_start
        fresh = self._fresh == set(self.areas)
        t0 = self._perf()
        res = self.consensus.step(fresh=fresh)
        t_cc = self._perf() - t0
        self.residuals = res
        objective = self.objective()
        self.recorder.iteration(
            IterationRecord(k, self._threshold, d_k, t_cc, d_k + t_cc, res.primal, res.dual, objective)
        )
        self.policy.iteration_ended(k)
        reason = stop_status(res, self.iterations, self.settings.epsilon, self.settings.max_iter, fresh=fresh)
        if reason is None:
            return self._begin_iteration(now)
        return self._end(now, reason)

    # -- results -------------------------------------------------------------------------------------
    def objective(self) -> float:
        """The sum of the areas' last used objectives."""
        return float(sum(w.objective for w in self.areas.values()))


def stop_status(res: Residuals, iteration: int, epsilon: float, max_iter: int, *, fresh: bool = True
                ) -> RunStatus | None:
    """``CONVERGED`` or ``MAX_ITER`` when the run must stop after ``iteration`` (1-based count), else None.

    ``fresh`` says whether every area contributed a new gamma in this iteration. Convergence is only
    declared then: with stale gammas the residuals can vanish while an area is stuck on old values.
    """
    if fresh and res.converged(epsilon):
        return RunStatus.CONVERGED
    if iteration >= max_iter:
        return RunStatus.MAX_ITER
    return None
