"""The agent (local controller) as a sans-IO state machine.

It registers with the version 3 handshake (Hello with a fresh nonce, repeated until a Challenge
echoing that nonce arrives; then Hello2, repeated until the first datagram of the new session
arrives; the driver's codec holds the session keys, ``OpenSession``; a session that already works is
kept until the new one has proven itself, and a Hello2 left unanswered starts over with a new nonce),
collects the configuration
chunks and acknowledges them, builds its problem and solves it once before it reports ready,
answers clock probes, and turns broadcasts into ``StartSolve`` actions. In continuous operation
(``extods operate``) the session stays open from period to period: the chunks of each period's data
(PeriodChunk) are collected and acknowledged like the configuration's, and once complete (and no solve
is running) handed to the driver as ``UpdateArea``; the agent acks ``ready`` when the driver has
applied them (``area_updated``). The
driver runs the solve (in a thread, or in virtual time) and reports back with ``solve_finished``.
While a solve runs, only the newest broadcast is kept: a broadcast overtaken by a newer one is never
solved. A repeated broadcast (the coordinator's retransmission) is answered from the last update.
The agent keeps no ADMM memory (the coordinator sends tau and lambda every time), so a
restarted agent rejoins at the next broadcast. If the coordinator falls silent for ``silence_s`` the
agent says Hello again (same nonce): the coordinator of the open session ignores it, a restarted
coordinator answers with a Challenge, and the agent then joins the new session.

Stamps t2/t3 are the agent's wall clock, taken as ``now + wall_minus_mono_s``: t2 when the broadcast (or probe)
is handed in, t3 when the driver sends the reply (``Send.stamp``: the driver's clock right before the send).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from extods.protocol.events import (
    Action,
    ApplySetpoints,
    BuildArea,
    CancelPending,
    Measure,
    OpenSession,
    Send,
    StartSolve,
    Stop,
    UpdateArea,
)
from extods.wire.chunks import ChunkAssembler
from extods.wire.codec import padded_hello
from extods.wire.messages import (
    SHUTDOWN_INFEASIBLE,
    Broadcast,
    Challenge,
    ClockProbe,
    ClockReply,
    ConfigAck,
    ConfigChunk,
    FinalSetpoints,
    Hello2,
    LocalUpdate,
    Measurement,
    MeasureRequest,
    Message,
    PeriodAck,
    PeriodChunk,
    SetpointsAck,
    Shutdown,
)
from extods.wire.session import make_nonce

COORDINATOR = 0
FRESH_TRIES = 2  # Hellos echoing a freshness token without an answer before the agent sends an empty echo


class AgentState(StrEnum):
    """Where the agent machine is (``AgentMachine.state``; the strings are the ones logs and tests see)."""

    UNREGISTERED = "unregistered"  # saying Hello, waiting for a Challenge
    JOINING = "joining"  # Hello2 sent, waiting for the session's first datagram
    CONFIGURING = "configuring"  # collecting the configuration chunks
    BUILDING = "building"  # the driver builds the area problem (BuildArea)
    READY = "ready"  # waiting for a broadcast
    BUSY = "busy"  # the driver runs a solve (StartSolve)
    UPDATING = "updating"  # the driver applies a period's data (UpdateArea)
    DONE = "done"  # Shutdown received


@dataclass
class _Pending:
    iteration: int
    tau: np.ndarray
    lam: np.ndarray
    t2: float
    rho: np.ndarray | None = None
    curvature: bool = False


class AgentMachine:
    """State: ``unregistered`` -> ``joining`` -> ``configuring`` -> ``building`` -> ``ready`` <-> ``busy``
    (and ``ready`` <-> ``updating`` for a period's data) -> ``done``. ``nonce`` (16 random bytes) is this
    registration attempt's handshake nonce."""

    def __init__(
        self,
        area: int,
        *,
        nonce: bytes,
        agent_version: str = "extods",
        wall_minus_mono_s: float = 0.0,
        hello_interval_s: float = 1.0,
        silence_s: float = 10.0,
        hello2_tries: int = 3,
        nonce_fn: Callable[[], bytes] = make_nonce,
    ) -> None:
        self.area = area
        self.nonce = bytes(nonce)
        self._nonce_fn = nonce_fn  # a new nonce after a failed Hello2 (docs/protocol.md section 7)
        self.hello2_tries = hello2_tries
        self._challenge: Challenge | None = None  # the open session's Challenge
        self._candidate: Challenge | None = None  # a Challenge answered, its session not proven yet
        self.fresh = b""  # the freshness token of the last Challenge taken, echoed in Hellos
        self._fresh_unanswered = 0
        self._hello2_sent = 0
        self._awaiting_challenge = True
        self.agent_version = agent_version
        self.wall_minus_mono_s = wall_minus_mono_s
        self.hello_interval_s = hello_interval_s
        self.silence_s = silence_s
        self.state: AgentState = AgentState.UNREGISTERED
        self.sessions = 0  # sessions opened (Challenges accepted)
        self.counters: collections.Counter[str] = collections.Counter()
        self._assembler: ChunkAssembler | None = None
        self._config_id: int | None = None
        self._next_hello: float | None = None
        self._last_heard: float | None = None
        self._solving: _Pending | None = None
        self._pending: _Pending | None = None
        self._newest_seen = -1  # newest broadcast iteration received
        self._last_update: LocalUpdate | None = None  # kept to answer a repeated broadcast
        self.last_setpoints: ApplySetpoints | None = None
        self._final_round: tuple[int, int | None, int] | None = None  # (wire period, heard period, newest k)
        self._heard_period: int | None = None  # the newest operating period this session has named to us
        self._period_assembler: ChunkAssembler | None = None
        self._period_waiting: bytes | None = None  # a complete period's data, waiting for the running solve
        self.period: int | None = None  # the operating period whose data is applied
        self.last_period_error = ""
        self._measuring: int | None = None  # the period the measurement hook is working on
        self._measurement: Measurement | None = None  # the last answer (a repeated request gets it again)

    # -- helpers ---------------------------------------------------------------------------------
    def _wall(self, now: float) -> float:
        return now + self.wall_minus_mono_s

    def _hello(self, now: float) -> list[Action]:
        self._next_hello = now + self.hello_interval_s
        self._awaiting_challenge = True
        if self.fresh:  # a coordinator that restarted drops an echo of its predecessor's token: stop echoing it
            self._fresh_unanswered += 1
            if self._fresh_unanswered > FRESH_TRIES:
                self.fresh = b""
        return [Send(COORDINATOR, padded_hello(self.area, self.nonce, self.agent_version, self.fresh))]

    def _hello2(self, now: float) -> list[Action]:
        c = self._candidate if self._candidate is not None else self._challenge
        assert c is not None
        self._next_hello = now + self.hello_interval_s
        self._hello2_sent += 1
        return [Send(COORDINATOR, Hello2(nonce_a=c.nonce_a, nonce_c=c.nonce_c, cookie=c.cookie))]

    def _give_up_candidate(self, now: float) -> list[Action]:
        """The new session's Hello2 went unanswered ``hello2_tries`` times (an expired cookie, a restarted
        coordinator, a lost path): forget it, keep the open session if any, and start over with a new nonce."""
        self.counters["join_timeout"] += 1
        self._candidate = None
        self.nonce = bytes(self._nonce_fn())
        out: list[Action] = [CancelPending(COORDINATOR)]
        if self.state == AgentState.JOINING:
            self.state = AgentState.UNREGISTERED
            return out + self._hello(now)
        silent = self._last_heard is None or now >= self._last_heard + self.silence_s
        return out + (self._hello(now) if silent else [])

    def next_deadline(self) -> float | None:
        """When the driver must call ``on_timer``."""
        if self.state == AgentState.DONE:
            return None
        if (self.state in (AgentState.UNREGISTERED, AgentState.JOINING, AgentState.CONFIGURING)
                or self._candidate is not None):
            return self._next_hello
        if self._last_heard is not None:
            return max(self._last_heard + self.silence_s, self._next_hello or 0.0)
        return self._next_hello

    # -- inputs ----------------------------------------------------------------------------------
    def start(self, now: float) -> list[Action]:
        return self._hello(now)

    def on_timer(self, now: float) -> list[Action]:
        if self.state == AgentState.DONE:
            return []
        if self._candidate is not None and self.state != AgentState.JOINING:  # proving a new session
            if self._next_hello is None or now < self._next_hello:
                return []
            return self._give_up_candidate(now) if self._hello2_sent >= self.hello2_tries else self._hello2(now)
        if self.state in (AgentState.UNREGISTERED, AgentState.JOINING, AgentState.CONFIGURING):
            if self._next_hello is None or now < self._next_hello:
                return []
            if self.state == AgentState.UNREGISTERED:
                return self._hello(now)
            if self.state == AgentState.JOINING and self._hello2_sent >= self.hello2_tries:
                return self._give_up_candidate(now)  # the coordinator may have restarted: start over
            return self._hello2(now)  # joining, or configuring: the coordinator resends what is missing
        silent = self._last_heard is not None and now >= self._last_heard + self.silence_s
        if silent and (self._next_hello is None or now >= self._next_hello):
            self.counters["silence_hello"] += 1
            return self._hello(now)
        return []

    def on_message(self, now: float, message: Message, *, new_session: bool = False) -> list[Action]:
        """A decoded, authenticated datagram from the coordinator: a Challenge (link key) or a datagram of
        the open session or of the one being proven (``new_session``: its first, the codec switched to it;
        while joining the first session, every session datagram is the new session's)."""
        if self.state == AgentState.DONE:
            return []
        if isinstance(message, Challenge):
            return self._on_challenge(now, message)
        if self._candidate is not None and (
                new_session or (self.state == AgentState.JOINING and self._challenge is None)):
            self._promote()  # the coordinator took our Hello2: the new session stands
        self._last_heard = now
        self._awaiting_challenge = False
        if isinstance(message, ConfigChunk):
            return self._on_chunk(now, message)
        if isinstance(message, PeriodChunk):
            self._hear_period(message.period)
            return self._on_period_chunk(now, message)
        if isinstance(message, MeasureRequest):
            self._hear_period(message.period)
            return self._on_measure_request(message)
        if isinstance(message, ClockProbe):
            t2 = self._wall(now)
            reply = ClockReply(t1=message.t1, t2=t2, t3=t2)
            return [Send(COORDINATOR, reply, stamp=lambda at: dataclasses.replace(reply, t3=self._wall(at)))]
        if isinstance(message, Broadcast):
            return self._on_broadcast(now, message)
        if isinstance(message, FinalSetpoints):
            return self._on_final(message)
        if isinstance(message, Shutdown):
            self.state = AgentState.DONE
            return [Stop(message.reason)]
        self.counters["unexpected"] += 1
        return []

    def _on_challenge(self, now: float, challenge: Challenge) -> list[Action]:
        """Join the session a Challenge offers, if it answers our Hello (our nonce) and we asked."""
        if not self._awaiting_challenge or challenge.nonce_a != self.nonce:
            self.counters["unexpected_challenge"] += 1
            return []
        if any(c is not None and challenge.nonce_c == c.nonce_c for c in (self._challenge, self._candidate)):
            self.counters["repeated_challenge"] += 1  # the open session's own (a late copy or a replay):
            return []  # re-opening it would restart our sequence numbers inside the peer's window
        # The new session is only a candidate until its first datagram arrives: the open session (if any)
        # keeps working meanwhile, so a Challenge that answers a stale Hello (held back and injected by a
        # relay, its cookie expired) costs at most a few Hello2s, never the session.
        self._awaiting_challenge = False
        self._candidate = challenge
        self.fresh, self._fresh_unanswered = challenge.fresh, 0
        self._hello2_sent = 0
        if self.state == AgentState.UNREGISTERED:
            self.state = AgentState.JOINING
        return [OpenSession(COORDINATOR, challenge.nonce_a, challenge.nonce_c, pending=True), *self._hello2(now)]

    def _promote(self) -> None:
        """The candidate session proved itself: it is the open session; whatever the old one configured is gone."""
        assert self._candidate is not None
        self._challenge, self._candidate = self._candidate, None
        self.sessions += 1
        self.state = AgentState.CONFIGURING
        self._config_id = None
        self._assembler = None
        self._solving = self._pending = self._last_update = None
        self._newest_seen = -1
        self._reset_period()

    def _ack(self, config_id: int) -> Send:
        assert self._assembler is not None
        ready = self.state in (AgentState.READY, AgentState.BUSY)
        below, selective = self._assembler.ack_state()
        return Send(COORDINATOR, ConfigAck(config_id, below, selective, ready=ready))

    def _on_chunk(self, now: float, chunk: ConfigChunk) -> list[Action]:
        if chunk.config_id != self._config_id:
            # a new configuration of this session: start over with it
            self._config_id = chunk.config_id
            self._assembler = ChunkAssembler(chunk.config_id)
            self.state = AgentState.CONFIGURING
            self._solving = self._pending = self._last_update = None
            self._newest_seen = -1
            self._reset_period()
        assert self._assembler is not None
        try:
            payload = self._assembler.add(chunk)
        except ValueError:
            self.counters["bad_chunk"] += 1
            return []
        actions: list[Action] = [self._ack(chunk.config_id)]
        if payload is not None and self.state == AgentState.CONFIGURING:
            self.state = AgentState.BUILDING
            actions.append(BuildArea(payload))
        return actions

    def area_built(self, now: float, *, ok: bool, error: str = "", infeasible: bool = False) -> list[Action]:
        """The driver built (or failed to build) the problem of the configuration it was handed, and
        solved it once: only now does the agent report ready (a ConfigAck with ``ready``).

        ``infeasible``: the build failed because the solver proved the area problem has no feasible point.
        No retry can change that, so the agent tells the coordinator (``Shutdown`` with a reason starting
        ``infeasible:``, over the open session) and registers again only after the Hello interval."""
        if self.state != AgentState.BUILDING:
            return []
        if not ok:
            self.counters["build_infeasible" if infeasible else "build_failed"] += 1
            self.state = AgentState.UNREGISTERED
            self._config_id = None
            self._assembler = None  # the chunks of a configuration that cannot be built are dropped
            if infeasible:
                self._next_hello = now + self.hello_interval_s
                return [Send(COORDINATOR, Shutdown(reason=f"{SHUTDOWN_INFEASIBLE} {error}"))]
            return self._hello(now)
        self.state = AgentState.READY
        self._last_heard = now
        actions: list[Action] = []
        if self._config_id is not None:
            actions.append(self._ack(self._config_id))
        if self._pending is not None:
            actions += self._start(self._take_pending())
        return actions

    def _on_final(self, message: FinalSetpoints) -> list[Action]:
        """The run's or the period's setpoints: handed on once per round (a period, or a run), acknowledged every
        time. A copy the coordinator resends until it has our ack comes before anything of the next round (no
        new period named, no new iteration), so it is only acknowledged; a new period always hands them on,
        also when they repeat the previous period's."""
        ack = Send(COORDINATOR, SetpointsAck(count=len(message.setpoints)))
        round_ = (message.period, self._heard_period, self._newest_seen)  # the wire's period tells runs apart
        last = self.last_setpoints
        if (last is not None and self._final_round == round_ and last.converged == message.converged
                and last.setpoints == message.setpoints):
            self.counters["repeated_final"] += 1
            return [ack]
        self._final_round = round_
        self.last_setpoints = ApplySetpoints(message.converged, message.setpoints, period=self._heard_period)
        return [self.last_setpoints, ack]

    def _hear_period(self, period: int) -> None:
        if self._heard_period is None or period > self._heard_period:
            self._heard_period = period

    # -- operating periods -------------------------------------------------------------------------
    def _reset_period(self) -> None:
        """A new session or configuration: the old one's period data and measurements are gone (a restarted
        coordinator counts its periods from 0 again; a hook result of the old one is dropped, see ``measured``)."""
        self._period_assembler = None
        self._period_waiting = None
        self.period = None
        self._heard_period = None
        self._final_round = None
        self._measuring = None
        self._measurement = None

    def _period_ack(self) -> Send:
        assert self._period_assembler is not None
        period = int(self._period_assembler.config_id or 0)
        ready = self.period == period and self.state in (AgentState.READY, AgentState.BUSY)
        below, selective = self._period_assembler.ack_state()
        return Send(COORDINATOR, PeriodAck(period, below, selective, ready=ready))

    def _on_period_chunk(self, now: float, chunk: PeriodChunk) -> list[Action]:
        if self.state not in (AgentState.READY, AgentState.BUSY, AgentState.UPDATING):
            self.counters["period_before_ready"] += 1  # the coordinator sends it again once we are ready
            return []
        current = self._period_assembler
        if current is None or chunk.period != current.config_id:
            if current is not None and chunk.period < int(current.config_id or 0):
                self.counters["stale_period"] += 1
                return []
            self._period_assembler = ChunkAssembler(chunk.period)
            self._period_waiting = None
        assert self._period_assembler is not None
        try:
            payload = self._period_assembler.add(ConfigChunk(chunk.period, chunk.index, chunk.count, chunk.data))
        except ValueError:
            self.counters["bad_period_chunk"] += 1
            return []
        actions: list[Action] = [self._period_ack()]
        if payload is not None:
            if self.state == AgentState.READY:
                actions += self._update(payload)
            else:  # a solve (of the previous period) is still running: apply once it is done
                self._period_waiting = payload
        return actions

    def _update(self, payload: bytes) -> list[Action]:
        assert self._period_assembler is not None
        self.state = AgentState.UPDATING
        self._pending = None  # broadcasts of the previous period are not worth solving now
        return [UpdateArea(int(self._period_assembler.config_id or 0), payload)]

    def _on_measure_request(self, msg: MeasureRequest) -> list[Action]:
        if self.state not in (AgentState.READY, AgentState.BUSY, AgentState.UPDATING):
            self.counters["measure_before_ready"] += 1
            return []
        if self._measurement is not None and self._measurement.period == msg.period:
            return [Send(COORDINATOR, self._measurement)]  # our answer was lost: the same again
        if self._measuring == msg.period:
            return []  # the hook is still at work
        self._measuring = msg.period
        return [Measure(msg.period, msg.t_start, msg.period_s)]

    def measured(self, now: float, period: int, data: bytes) -> list[Action]:
        """The measurement hook's answer for ``period`` (encoded; empty: nothing measured)."""
        if self._measuring != period or self.state == AgentState.DONE:
            return []
        self._measuring = None
        if not isinstance(data, bytes | bytearray | memoryview):  # a hook that broke its contract: nothing measured
            self.counters["measure_bad_result"] += 1  # (bytes(None) raised, bytes(5) made 5 zero bytes)
            data = b""
        self._measurement = Measurement(period, bytes(data))
        return [Send(COORDINATOR, self._measurement)]

    def area_updated(self, now: float, period: int, *, ok: bool, error: str = "") -> list[Action]:
        """The driver applied (or failed to apply) the data of ``period``; ready again."""
        if self.state != AgentState.UPDATING:
            return []
        self.state = AgentState.READY
        if not ok:
            self.counters["period_failed"] += 1
            self.last_period_error = error
        else:
            self.period = period
        actions: list[Action] = []
        if self._period_assembler is not None:
            actions.append(self._period_ack())
        if self._period_waiting is not None:  # a newer period's data came in while this one was applied
            payload, self._period_waiting = self._period_waiting, None
            return actions + self._update(payload)
        if self._pending is not None:
            actions += self._start(self._take_pending())
        return actions

    def _on_broadcast(self, now: float, msg: Broadcast) -> list[Action]:
        if msg.iteration == self._newest_seen:  # the coordinator asks again: our answer may have been lost
            if self._last_update is not None and self._last_update.iteration == msg.iteration:
                self.counters["repeat_answered"] += 1
                return [Send(COORDINATOR, self._last_update, iteration=msg.iteration)]
            self.counters["repeat_busy"] += 1  # still solving it (or it was overtaken): the answer will come
            return []
        if msg.iteration < self._newest_seen:
            self.counters["stale_iteration"] += 1
            return []
        self._newest_seen = msg.iteration
        rho = np.array(msg.rho) if len(msg.rho) else None
        pending = _Pending(msg.iteration, np.array(msg.tau), np.array(msg.lam), self._wall(now), rho, msg.curvature)
        if self.state != AgentState.READY:  # busy or still building: keep only the newest
            if self._pending is not None:
                self.counters["overtaken"] += 1
            self._pending = pending
            return []
        return self._start(pending)

    def _take_pending(self) -> _Pending:
        pending, self._pending = self._pending, None
        assert pending is not None
        return pending

    def _start(self, job: _Pending) -> list[Action]:
        self.state = AgentState.BUSY
        self._solving = job
        return [StartSolve(job.iteration, job.tau, job.lam, job.rho, job.curvature)]

    def _stamp_update(self, update: LocalUpdate, now: float) -> LocalUpdate:
        """The driver sends ``update`` at ``now``: that is its t3. A repeated broadcast gets this copy again."""
        stamped = dataclasses.replace(update, t3=self._wall(now))
        if self._last_update is update:
            self._last_update = stamped
        return stamped

    def solve_finished(
        self,
        now: float,
        *,
        gamma: np.ndarray,
        objective: float,
        status: str,
        t_lo_s: float,
        pv: np.ndarray | None = None,
        gradient: np.ndarray | None = None,
        curvature: np.ndarray | None = None,
        active_set: int = 0,
    ) -> list[Action]:
        """The solve started by the last ``StartSolve`` is done; reply, then start the newest pending one.
        ``gradient``, ``curvature``, ``active_set``: ALADIN's answer, when the broadcast asked for it."""
        if self.state != AgentState.BUSY or self._solving is None:
            return []
        job, self._solving = self._solving, None
        self.state = AgentState.READY
        update = LocalUpdate(
            iteration=job.iteration,
            gamma=gamma,
            t2=job.t2,
            t3=self._wall(now),
            t_lo_s=float(t_lo_s),
            status=status,
            objective=float(objective),
            pv=np.zeros(0) if pv is None else pv,
            gradient=np.zeros(0) if gradient is None else gradient,
            curvature=np.zeros(0) if curvature is None else curvature,
            active_set=int(active_set),
        )
        self._last_update = update
        stamp = functools.partial(self._stamp_update, update)
        actions: list[Action] = [Send(COORDINATOR, update, iteration=job.iteration, stamp=stamp)]
        if self._period_waiting is not None:
            payload, self._period_waiting = self._period_waiting, None
            return actions + self._update(payload)
        if self._pending is not None:
            actions += self._start(self._take_pending())
        return actions
