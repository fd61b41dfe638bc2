"""The agent (local controller) as a sans-IO state machine.

It registers (Hello, repeated until a configuration arrives), collects the configuration chunks and
acknowledges them, answers clock probes, and turns broadcasts into ``StartSolve`` actions. The
driver runs the solve (in a thread, or in virtual time) and reports back with ``solve_finished``.
While a solve runs, only the newest broadcast is kept: a broadcast overtaken by a newer one is never
solved. A repeated broadcast (the coordinator's retransmission) is answered from the last update.
The agent keeps no ADMM memory (the coordinator sends tau and lambda every time), so a
restarted agent rejoins at the next broadcast. If the coordinator falls silent for ``silence_s`` the
agent says Hello again, which is how it finds a restarted coordinator.

Stamps t2/t3 are the agent's wall clock, taken as ``now + wall_minus_mono_s``.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

from extods.protocol.events import Action, ApplySetpoints, BuildArea, Send, StartSolve, Stop
from extods.wire.chunks import ChunkAssembler
from extods.wire.messages import (
    Broadcast,
    ClockProbe,
    ClockReply,
    ConfigAck,
    ConfigChunk,
    FinalSetpoints,
    Hello,
    LocalUpdate,
    Message,
    SetpointsAck,
    Shutdown,
)

COORDINATOR = 0


@dataclass
class _Pending:
    iteration: int
    tau: np.ndarray
    lam: np.ndarray
    t2: float
    rho: np.ndarray | None = None


class AgentMachine:
    """State: ``unregistered`` -> ``configuring`` -> ``building`` -> ``ready`` <-> ``busy`` -> ``done``."""

    def __init__(
        self,
        area: int,
        *,
        nonce: int,
        agent_version: str = "extods",
        wall_minus_mono_s: float = 0.0,
        hello_interval_s: float = 1.0,
        silence_s: float = 10.0,
    ) -> None:
        self.area = area
        self.nonce = nonce
        self.agent_version = agent_version
        self.wall_minus_mono_s = wall_minus_mono_s
        self.hello_interval_s = hello_interval_s
        self.silence_s = silence_s
        self.state = "unregistered"
        self.session_id = 0  # adopted from the coordinator's configuration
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

    # -- helpers ---------------------------------------------------------------------------------
    def _wall(self, now: float) -> float:
        return now + self.wall_minus_mono_s

    def _hello(self, now: float) -> list[Action]:
        self._next_hello = now + self.hello_interval_s
        return [Send(COORDINATOR, Hello(area=self.area, nonce=self.nonce, agent_version=self.agent_version))]

    def next_deadline(self) -> float | None:
        """When the driver must call ``on_timer``."""
        if self.state == "done":
            return None
        if self.state in ("unregistered", "configuring"):
            return self._next_hello
        if self._last_heard is not None:
            return max(self._last_heard + self.silence_s, self._next_hello or 0.0)
        return self._next_hello

    # -- inputs ----------------------------------------------------------------------------------
    def start(self, now: float) -> list[Action]:
        return self._hello(now)

    def on_timer(self, now: float) -> list[Action]:
        if self.state == "done":
            return []
        if self.state in ("unregistered", "configuring"):
            if self._next_hello is not None and now >= self._next_hello:
                return self._hello(now)
            return []
        silent = self._last_heard is not None and now >= self._last_heard + self.silence_s
        if silent and (self._next_hello is None or now >= self._next_hello):
            self.counters["silence_hello"] += 1
            return self._hello(now)
        return []

    def on_message(self, now: float, message: Message, *, session_id: int) -> list[Action]:
        """A decoded, authenticated datagram from the coordinator."""
        if self.state == "done":
            return []
        if isinstance(message, ConfigChunk):
            return self._on_chunk(now, message, session_id)
        if session_id != self.session_id:
            self.counters["wrong_session"] += 1
            return []
        self._last_heard = now
        if isinstance(message, ClockProbe):
            t = self._wall(now)
            return [Send(COORDINATOR, ClockReply(t1=message.t1, t2=t, t3=t))]
        if isinstance(message, Broadcast):
            return self._on_broadcast(now, message)
        if isinstance(message, FinalSetpoints):
            self.last_setpoints = ApplySetpoints(message.converged, message.setpoints)
            return [self.last_setpoints, Send(COORDINATOR, SetpointsAck(count=len(message.setpoints)))]
        if isinstance(message, Shutdown):
            self.state = "done"
            return [Stop(message.reason)]
        self.counters["unexpected"] += 1
        return []

    def _on_chunk(self, now: float, chunk: ConfigChunk, session_id: int) -> list[Action]:
        if chunk.config_id != self._config_id or session_id != self.session_id:
            # a new configuration, or one from a restarted coordinator (a new session): start over with it
            self._config_id = chunk.config_id
            self._assembler = ChunkAssembler(chunk.config_id)
            self.session_id = session_id
            self.state = "configuring"
            self._solving = self._pending = self._last_update = None
            self._newest_seen = -1
        self._last_heard = now
        assert self._assembler is not None
        try:
            payload = self._assembler.add(chunk)
        except ValueError:
            self.counters["bad_chunk"] += 1
            return []
        actions: list[Action] = [Send(COORDINATOR, ConfigAck(chunk.config_id, self._assembler.received()))]
        if payload is not None and self.state == "configuring":
            self.state = "building"
            actions.append(BuildArea(payload))
        return actions

    def area_built(self, now: float, *, ok: bool, error: str = "") -> list[Action]:
        """The driver built (or failed to build) the problem of the configuration it was handed."""
        if self.state != "building":
            return []
        if not ok:
            self.counters["build_failed"] += 1
            self.state = "unregistered"
            self._config_id = None
            return self._hello(now)
        self.state = "ready"
        self._last_heard = now
        if self._pending is not None:
            return self._start(self._take_pending())
        return []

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
        pending = _Pending(msg.iteration, np.array(msg.tau), np.array(msg.lam), self._wall(now), rho)
        if self.state != "ready":  # busy or still building: keep only the newest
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
        self.state = "busy"
        self._solving = job
        return [StartSolve(job.iteration, job.tau, job.lam, job.rho)]

    def solve_finished(
        self,
        now: float,
        *,
        gamma: np.ndarray,
        objective: float,
        status: str,
        t_lo_s: float,
        pv: np.ndarray | None = None,
    ) -> list[Action]:
        """The solve started by the last ``StartSolve`` is done; reply, then start the newest pending one."""
        if self.state != "busy" or self._solving is None:
            return []
        job, self._solving = self._solving, None
        self.state = "ready"
        update = LocalUpdate(
            iteration=job.iteration,
            gamma=gamma,
            t2=job.t2,
            t3=self._wall(now),
            t_lo_s=float(t_lo_s),
            status=status,
            objective=float(objective),
            pv=np.zeros(0) if pv is None else pv,
        )
        self._last_update = update
        actions: list[Action] = [Send(COORDINATOR, update, iteration=job.iteration)]
        if self._pending is not None:
            actions += self._start(self._take_pending())
        return actions
