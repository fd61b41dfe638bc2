"""Virtual-time simulation: the real coordinator and agent state machines, real solves, modelled network.

A discrete-event loop (a heap of timed events) stands in for the event loop and the network.
Datagrams are really encoded and decoded (HMAC, replay window: the same codec as live), then
delayed, lost, duplicated or reordered by the impairment model. A local solve runs for real when
an agent starts it; its result is delivered after Tlo: the measured solve time, or the area's
modelled compute time when the impairment file gives one. With modelled compute times the iterates,
delays and windows are deterministic for a seed; T(k) also holds the consensus time Tcc, measured on
this machine unless ``tcc_s`` fixes it (then the whole run repeats exactly).
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from extods.area.worker import AreaWorker
from extods.case.builder import build_coordinator, sim_preset
from extods.case.config import stopping_rule_of
from extods.case.feasibility import case_infeasibility, infeasible_summary
from extods.case.prepared import PreparedCase
from extods.impairment import Impairment
from extods.policy.base import ThresholdPolicy
from extods.protocol.agent import AgentMachine
from extods.protocol.coordinator import CoordinatorMachine, CoordinatorSettings
from extods.protocol.events import (
    Action,
    ApplySetpoints,
    BuildArea,
    CancelPending,
    Measure,
    OpenSession,
    Reply,
    Send,
    StartSolve,
    Stop,
    UpdateArea,
    outgoing,
)
from extods.results.outputs import SizeRange, area_sizes, centralized_objective, setpoint_gaps, setpoint_rows
from extods.results.records import ProgressFn, RecordSink
from extods.results.summary import build_summary
from extods.results.writer import TraceWriter, write_json, write_setpoints_csv
from extods.wire.body import HANDSHAKE
from extods.wire.codec import Codec, Received
from extods.wire.keys import make_key
from extods.wire.messages import Broadcast, Hello, Hello2, LocalUpdate

COORDINATOR = 0


@dataclass
class _Endpoint:
    ident: int
    codec: Codec
    timer_at: float | None = None
    stopped: bool = False
    sizes: SizeRange = field(default_factory=SizeRange)


class Simulation:
    """One simulated run of a prepared case, driving ``machine`` (or, without one, the machine
    ``build_coordinator`` makes of ``policy`` with the simulator's preset, ``settings`` and ``tcc_s``)."""

    def __init__(
        self,
        case: PreparedCase,
        policy: ThresholdPolicy | None = None,
        impairment: Impairment | None = None,
        *,
        machine: CoordinatorMachine | None = None,
        seed: int = 0,
        compute: str = "auto",
        settings: CoordinatorSettings | None = None,
        max_virtual_s: float = 1e6,
        tcc_s: float | None = None,
    ) -> None:
        if machine is None:
            if policy is None:
                raise ValueError("Simulation needs a machine or a policy to build one")
            machine = build_coordinator(case, policy, sim_preset(tcc_s), settings=settings)
        elif settings is not None or tcc_s is not None:
            raise ValueError("settings and tcc_s are the machine's: pass them to build_coordinator")
        self.case = case
        self.policy = machine.policy
        self.impairment = impairment or Impairment.none()
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.compute = compute
        self.max_virtual_s = max_virtual_s
        areas = sorted(case.payloads)
        keys = {a: make_key() for a in areas}
        self.coordinator = machine
        send_limit = case.config.network.max_datagram_bytes  # larger messages travel in fragments, both ways
        self.endpoints: dict[int, _Endpoint] = {
            COORDINATOR: _Endpoint(COORDINATOR, Codec(sender_id=0, keys=keys, max_send_bytes=send_limit))
        }
        self.agents: dict[int, AgentMachine] = {}
        self.workers: dict[int, AreaWorker] = {}
        for a in areas:
            self.endpoints[a] = _Endpoint(a, Codec(sender_id=a, keys={a: keys[a]}, max_send_bytes=send_limit))
            self.agents[a] = AgentMachine(a, nonce=self.rng.bytes(16), nonce_fn=lambda: self.rng.bytes(16),
                                          wall_minus_mono_s=self.impairment.clock_offset_s(a))
            self.workers[a] = AreaWorker()
        self.links = {(a, d): self.impairment.link(a, d) for a in areas for d in ("downlink", "uplink")}
        self.now = 0.0
        self._queue: list[tuple[float, int, str, Any]] = []
        self._seq = itertools.count()
        self.dropped_by_network = 0
        self.applied: dict[int, ApplySetpoints] = {}
        # the agents' measurement hooks (continuous operation): (area feeder, period, t_start, period_s) -> bytes
        self.measure_hooks: dict[int, Callable[[Any, int, float, float], bytes]] = {}

    # -- event plumbing --------------------------------------------------------------------------
    def _push(self, at: float, kind: str, data: Any) -> None:
        heapq.heappush(self._queue, (at, next(self._seq), kind, data))

    def _arm(self, ident: int) -> None:
        ep = self.endpoints[ident]
        machine = self.coordinator if ident == COORDINATOR else self.agents[ident]
        at = None if ep.stopped else machine.next_deadline()
        if at is not None and not np.isfinite(at):
            at = None
        if at != ep.timer_at:
            ep.timer_at = at
            if at is not None:
                self._push(max(at, self.now), "timer", (ident, at))

    def _run_actions(self, ident: int, actions: list[Action]) -> None:
        for action in actions:
            if isinstance(action, Send):
                self._transmit(ident, action)
            elif isinstance(action, Reply):  # in virtual time an area's address is its endpoint
                self._transmit(ident, Send(action.to, action.message))
            elif isinstance(action, OpenSession):
                self.endpoints[ident].codec.open_session(action.peer, action.nonce_a, action.nonce_c,
                                                         pending=action.pending)
            elif isinstance(action, CancelPending):
                self.endpoints[ident].codec.cancel_pending(action.peer)
            elif isinstance(action, StartSolve):
                worker = self.workers[ident]
                # (rho only when the broadcast set one: a solve hook written for (tau, lam) keeps working)
                if action.curvature:  # ALADIN's answer
                    out = worker.solve(action.tau, action.lam, action.rho, curvature=True)
                else:
                    out = (worker.solve(action.tau, action.lam) if action.rho is None
                           else worker.solve(action.tau, action.lam, action.rho))
                t_lo = self._t_lo(ident, out.solution.solve_time_s, action.iteration)
                self._push(self.now + t_lo, "solved", (ident, out, t_lo))
            elif isinstance(action, BuildArea):
                error = self.workers[ident].build(action.payload)
                self._run_actions(ident, self.agents[ident].area_built(
                    self.now, ok=error is None, error=error or "", infeasible=self.workers[ident].build_infeasible))
            elif isinstance(action, UpdateArea):
                error = self.workers[ident].update(action.payload)
                self._run_actions(ident, self.agents[ident].area_updated(self.now, action.period, ok=error is None,
                                                                         error=error or ""))
            elif isinstance(action, Measure):
                hook, config = self.measure_hooks.get(ident), self.workers[ident].config
                data = hook(config.feeder, action.period, action.t_start, action.period_s) if hook and config else b""
                self._run_actions(ident, self.agents[ident].measured(self.now, action.period, data))
            elif isinstance(action, ApplySetpoints):
                self.applied[ident] = action
            elif isinstance(action, Stop):
                self.endpoints[ident].stopped = True
        self._arm(ident)

    def _t_lo(self, area: int, measured_s: float, iteration: int) -> float:
        modelled = (self.impairment.compute_sample_s(area, iteration, self.rng)
                    if self.compute in ("auto", "modelled") else None)
        return measured_s if modelled is None else modelled

    def _transmit(self, src: int, send: Send) -> None:
        ep = self.endpoints[src]
        if type(send.message) not in HANDSHAKE and not ep.codec.session_id(send.to):
            return  # no session with that endpoint (an area that never registered): nothing to send in
        # stamped at its send; a message over the datagram limit is several fragments, each its own fate on the link
        datagrams = ep.codec.encode_datagrams(outgoing(send, self.now), to=send.to, iteration=send.iteration)
        area = send.to if src == COORDINATOR else src
        direction = "downlink" if src == COORDINATOR else "uplink"
        iteration = send.iteration if isinstance(send.message, Broadcast | LocalUpdate) else None
        for data in datagrams:
            ep.sizes.add(len(data))
            delays = self.links[(area, direction)].transmit(self.now, self.rng, iteration)
            if not delays:
                self.dropped_by_network += 1
            for d in delays:
                self._push(self.now + max(0.0, d), "deliver", (send.to, src, data))

    def _deliver(self, dst: int, data: bytes) -> None:
        ep = self.endpoints[dst]
        if ep.stopped:
            return
        got: Received | None = ep.codec.decode(data, now=self.now)  # now: incomplete fragmented messages expire
        if got is None:
            return
        if dst == COORDINATOR:
            if isinstance(got.message, Hello | Hello2):
                actions = self.coordinator.on_handshake(self.now, got.sender_id, got.message,
                                                        addr=("sim", got.sender_id), size=len(data))
            else:
                actions = self.coordinator.on_message(self.now, got.sender_id, got.message)
        else:
            actions = self.agents[dst].on_message(self.now, got.message, new_session=got.new_session)
        self._run_actions(dst, actions)

    # -- the run -------------------------------------------------------------------------------
    def run(self, out_dir: str | Path | None = None, progress: ProgressFn | None = None) -> dict[str, Any]:
        """Run to the end; write the result files when ``out_dir`` is given; return the summary.

        A case without a feasible point (``case_infeasibility``) ends before the first event: status
        ``infeasible``, summary.json only."""
        wall_start = time.perf_counter()
        why = case_infeasibility(self.case)
        if why is not None:
            summary = infeasible_summary("sim", self.case, self.policy.describe(), why, seed=self.seed,
                                         extra={"wall_time_s": time.perf_counter() - wall_start})
            if out_dir is not None:
                write_json(Path(out_dir) / "summary.json", summary)
            return summary
        writer = TraceWriter(out_dir) if out_dir is not None else None
        sink = RecordSink(self.coordinator.recorder, writer=writer, progress=progress)
        try:
            self.start_machines()
            self.run_until(lambda: False, sink)
            # deliver what the coordinator said last (final records, lost updates at the end)
            sink.drain()
        finally:
            if writer is not None:
                writer.close()
        summary = self._summary(sink.total_time_s, sink.t_cc_s, time.perf_counter() - wall_start)
        if out_dir is not None:
            write_json(Path(out_dir) / "summary.json", summary)
            write_setpoints_csv(Path(out_dir) / "setpoints.csv", self.setpoint_rows())
        return summary

    def start_machines(self) -> None:
        """The coordinator's and every agent's ``start`` (the run's first events)."""
        self._run_actions(COORDINATOR, self.coordinator.start(self.now))
        for a, agent in self.agents.items():
            self._run_actions(a, agent.start(self.now))

    def run_until(self, done: Callable[[], bool], sink: RecordSink | None = None) -> bool:
        """Process events in time order until ``done()`` holds after one (True), the coordinator stopped, the
        queue ran dry or the virtual time limit passed (False). ``sink`` drains the records after each event."""
        while self._queue and not self.endpoints[COORDINATOR].stopped:
            at, _, kind, data = heapq.heappop(self._queue)
            if at > self.max_virtual_s:
                return False
            self.now = max(self.now, at)
            if kind == "deliver":
                dst, _src, payload = data
                self._deliver(dst, payload)
            elif kind == "timer":
                ident, armed_at = data
                ep = self.endpoints[ident]
                if ep.stopped or ep.timer_at != armed_at:
                    continue  # superseded
                ep.timer_at = None
                machine = self.coordinator if ident == COORDINATOR else self.agents[ident]
                self._run_actions(ident, machine.on_timer(self.now))
            elif kind == "solved":
                ident, out, t_lo = data
                sol = out.solution
                self._run_actions(ident, self.agents[ident].solve_finished(
                    self.now, gamma=sol.gamma, objective=sol.objective, status=sol.status, t_lo_s=t_lo, pv=out.pv,
                    **({} if out.gradient is None else {"gradient": out.gradient, "curvature": out.curvature,
                                                        "active_set": out.active_set})))
            if sink is not None:
                sink.drain()
            if done():
                return True
        return False

    def act(self, ident: int, actions: list[Action]) -> None:
        """Run actions a driver got from a machine outside an event (e.g. ``begin_period``)."""
        self._run_actions(ident, actions)

    def setpoint_rows(self) -> list[tuple[str, str, str, float, float]]:
        return setpoint_rows(self.case, self.coordinator.statistics())

    def _summary(self, total_time: float, t_cc: list[float], wall_s: float) -> dict[str, Any]:
        case = self.case
        drops: dict[str, int] = {}
        for ep in self.endpoints.values():
            for reason, n in ep.codec.drops.items():
                drops[reason] = drops.get(reason, 0) + n
        packet = {
            str(ident): ep.sizes.as_dict()
            for ident, ep in self.endpoints.items()
            if ep.sizes.count
        }
        stats = self.coordinator.statistics()
        return build_summary(
            mode="sim",
            stats=stats,
            total_time_s=total_time,
            t_cc_s=t_cc,
            area_sizes=area_sizes(case),
            centralized_objective=centralized_objective(case),
            setpoint_gaps=setpoint_gaps(case, stats),
            iterations_start_s=stats.started_iterating_at,  # virtual time starts at 0
            extra={
                "case": case.config.name,
                **stopping_rule_of(case.config).summary_keys(),
                "opf_objective": case.objective.as_wire(),
                "seed": self.seed,
                "compute": self.compute,
                "impairment": self.impairment.describe(),
                "virtual_time_s": self.now,
                "wall_time_s": wall_s,
                "datagrams_lost_in_network": self.dropped_by_network,
                "drops": drops,
                "packet_bytes": packet,
                "agent_counters": {str(a): dict(m.counters) for a, m in self.agents.items()},
            },
        )
