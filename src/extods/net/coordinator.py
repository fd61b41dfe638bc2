"""The coordinator machine on a real UDP socket: the live twin of the simulator's coordinator endpoint.

Every datagram goes through ``Codec.decode`` (a ``None`` is dropped; the codec counts why) and then to
``CoordinatorMachine.on_message`` with ``now = loop.time()``; the actions it returns are executed at
once (``Send``: encode, then the area's downlink model in the shim; ``Stop``: the run is over) and the
one timer is re-armed from ``next_deadline()``. Wall stamps are ``now + wall_minus_mono_s`` with
``wall_minus_mono_s = time.time() - loop.time()`` taken when the socket is bound. The loop never
blocks: consensus is the only computation and it takes well under a millisecond. Hello and Hello2 go
to ``CoordinatorMachine.on_handshake`` with their source address; a Challenge (``Reply``) goes back to
that address and nowhere else. The address of an area is set when a Hello2 opens its session
(``OpenSession``, the address proven by the cookie) and moves only with a datagram of that session,
so a restarted agent on a new port is found again, and junk or replays from anywhere change nothing.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import secrets
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from extods.case.builder import build_coordinator
from extods.case.builder import coordinator_settings as machine_settings
from extods.case.prepared import PreparedCase
from extods.errors import ExtodsError
from extods.impairment import Impairment, LinkModel
from extods.net.loop import loop_name, note_receive_error, os_reason
from extods.net.shim import Address, ImpairedSender
from extods.net.timer import DeadlineTimer
from extods.policy.base import ThresholdPolicy
from extods.protocol.coordinator import CoordinatorMachine, CoordinatorSettings
from extods.protocol.events import Action, OpenSession, Reply, Send, Stop
from extods.protocol.status import RunStatus
from extods.results.outputs import (
    SizeRange,
    area_sizes,
    centralized_objective,
    counter_dict,
    merged_range,
    setpoint_gaps,
    setpoint_rows,
)
from extods.results.records import ProgressFn, RecordSink
from extods.results.summary import build_summary
from extods.results.writer import TraceWriter, write_json, write_setpoints_csv
from extods.wire.body import HANDSHAKE
from extods.wire.codec import Codec
from extods.wire.messages import Hello, Hello2, SetpointsAck, Shutdown

log = logging.getLogger("extods.net.coordinator")

HEARTBEAT_S = 1.0
HANDSHAKE_RATE_PER_S = 50.0  # Hello/Hello2 tag checks per area and second (an agent sends about 1-3)
INTERRUPT_FLUSH_S = 0.2  # an interrupted run gives its last Shutdowns this long to leave


class LiveRunError(ExtodsError):
    """An operating-system error that ends a live run, with what failed (binding, writing a result file)."""




@dataclass
class AreaLink:
    """What the coordinator knows about reaching one area's agent."""

    area: int
    model: LinkModel | None
    addr: Address | None = None
    downlink: SizeRange = field(default_factory=SizeRange)
    uplink: SizeRange = field(default_factory=SizeRange)


class _Endpoint(asyncio.DatagramProtocol):
    def __init__(self, node: LiveCoordinator) -> None:
        self._node = node

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self._node.datagram_received(data, addr)

    def error_received(self, exc: Exception) -> None:  # ICMP errors of earlier sends: the datagram is lost
        self._node.counters["socket_error"] += 1


def coordinator_settings(case: PreparedCase) -> CoordinatorSettings:
    """The machine settings a case's config asks for (ADMM stopping rule, registration timeout)."""
    return machine_settings(case, register_timeout_s=case.config.network.register_timeout_s)


def make_machine(case: PreparedCase, policy: ThresholdPolicy, settings: CoordinatorSettings | None = None
                 ) -> CoordinatorMachine:
    """The coordinator machine of a prepared case for a live run (``extods.case.builder.build_coordinator``).

    The configuration ids start at a random base so that agents still holding a configuration from a
    previous coordinator process never mistake the new one for it; registration waits as long as the
    case's ``network.register_timeout_s``.
    """
    return build_coordinator(case, policy, settings=settings, config_id_base=secrets.randbits(48) + 1,
                             register_timeout_s=case.config.network.register_timeout_s,
                             perf_counter=time.perf_counter)


class LiveCoordinator:
    """A ``CoordinatorMachine`` bound to a UDP socket; ``start``, then ``wait`` for the end of the run."""

    def __init__(
        self,
        machine: CoordinatorMachine,
        keys: Mapping[int, bytes],
        *,
        impairment: Impairment | None = None,
        seed: int | None = None,
        records: RecordSink | None = None,
    ) -> None:
        self.machine = machine
        self.codec = Codec(sender_id=0, keys=dict(keys), handshake_rate_per_s=HANDSHAKE_RATE_PER_S)
        self.impairment = impairment
        self.rng = np.random.default_rng(seed)
        self.links = {a: AreaLink(a, impairment.link(a, "downlink") if impairment else None) for a in machine.area_ids}
        self.records = records or RecordSink(machine.recorder)  # drained after every batch of actions
        self.counters: collections.Counter[str] = collections.Counter()
        self.abort_reason: str | None = None
        self.interrupted_by: str | None = None  # the signal that ended the run ("SIGINT", ...)
        self.signalled = asyncio.Event()  # a signal came (also after the run had ended)
        self.agent_drops: dict[int, dict[str, int]] = {}  # each agent's own drop counters (its SetpointsAck)
        self.stop_reason: str | None = None
        self.address: tuple[str, int] | None = None
        self.started_loop_s = 0.0
        self.stopped_at: float | None = None  # loop time of the end of the run
        self._loop: asyncio.AbstractEventLoop | None = None
        self._transport: asyncio.DatagramTransport | None = None
        self._timer: DeadlineTimer | None = None
        self._sender: ImpairedSender | None = None
        self._done = asyncio.Event()

    # -- lifecycle -------------------------------------------------------------------------------
    async def start(self, host: str, port: int) -> tuple[str, int]:
        """Bind ``host:port`` (0: any free port), start the machine; returns the bound address."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        self.started_loop_s = loop.time()  # zero of the impairment schedules' clock
        self._sender = ImpairedSender(loop, start_s=self.started_loop_s, rng=self.rng)
        transport, _ = await loop.create_datagram_endpoint(lambda: _Endpoint(self), local_addr=(host, port))
        self._transport = transport
        self._sender.attach(transport)
        self._timer = DeadlineTimer(loop, self._on_timer)
        sock = transport.get_extra_info("sockname")
        self.address = (str(sock[0]), int(sock[1]))
        now = loop.time()
        self.machine.wall_minus_mono_s = time.time() - now
        self._execute(self.machine.start(now))
        return self.address

    @property
    def done(self) -> bool:
        return self._done.is_set()

    @property
    def schedule_origin_wall_s(self) -> float:
        """The wall time the impairment schedules count from (agents started for this run get it too)."""
        return self.started_loop_s + self.machine.wall_minus_mono_s

    async def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for the end of the run (or an abort); False if ``timeout_s`` passed first."""
        try:
            await asyncio.wait_for(self._done.wait(), timeout_s)
        except TimeoutError:
            return False
        return True

    def abort(self, reason: str) -> None:
        """End the run now (e.g. an agent process died): tell every known agent, stop the timer."""
        if self._done.is_set():
            return
        self.abort_reason = reason
        self._send_shutdown_to_all("aborted")
        self._finish()

    def interrupt(self, signame: str) -> None:
        """End the run now because the process got ``signame``: tell every known agent, stop the timer."""
        self.signalled.set()
        if self._done.is_set():
            return
        self.interrupted_by = signame
        self._send_shutdown_to_all("interrupted")
        self._finish()

    async def close(self, flush_s: float = 2.0) -> None:
        """Give delayed datagrams (the last Shutdowns) ``flush_s`` to leave, then close the socket."""
        if not self._done.is_set():
            self._send_shutdown_to_all("interrupted")
            self._finish()
        if self._sender is not None:
            await self._sender.flush(flush_s)
            self._sender.cancel_pending()
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    # -- inputs ----------------------------------------------------------------------------------
    def datagram_received(self, data: bytes, addr: Address) -> None:
        """One datagram from the socket. Nothing raised here ever leaves (counted instead)."""
        if self._done.is_set():
            return
        self.counters["datagrams"] += 1
        try:
            assert self._loop is not None
            got = self.codec.decode(data, now=self._loop.time())
            if got is None:
                if self.codec.drops["old_version"] == 1 and not self.counters["old_version_logged"]:
                    self.counters["old_version_logged"] = 1
                    log.warning("dropped a protocol version 1 datagram from %s:%s: this coordinator speaks version 2 "
                                "(update the agent); further ones are only counted (drops.old_version)", *addr[:2])
                return
            link = self.links.get(got.sender_id)
            if link is None:  # the codec holds keys of our areas only, so this cannot happen
                self.counters["unknown_area"] += 1
                return
            link.uplink.add(len(data))
            now = self._loop.time()
            if isinstance(got.message, Hello | Hello2):  # link-key tagged: proves nothing about the address
                self._execute(self.machine.on_handshake(now, got.sender_id, got.message, addr=addr, size=len(data)))
                return
            self._move(link, addr)  # a datagram of the area's current session (the codec checked)
            if isinstance(got.message, SetpointsAck) and got.message.drops:
                self.agent_drops[got.sender_id] = dict(got.message.drops)
            self._execute(self.machine.on_message(now, got.sender_id, got.message))
        except Exception as exc:  # a bug must not kill the receive path
            note_receive_error(self.counters, log, addr, exc)

    def _on_timer(self, now: float) -> None:
        if self._done.is_set():
            return
        try:
            self._execute(self.machine.on_timer(now))
        except Exception as exc:  # a failing machine cannot continue: end the run with a clear reason
            log.warning("coordinator machine failed on its timer: %s", exc, exc_info=log.isEnabledFor(logging.DEBUG))
            self.abort(f"internal error: {type(exc).__name__}: {exc}")

    # -- actions ---------------------------------------------------------------------------------
    def act(self, actions: list[Action]) -> None:
        """Run actions a driver got from the machine outside a datagram or timer (e.g. a new period)."""
        if not self._done.is_set():
            self._execute(actions)

    def _move(self, link: AreaLink, addr: Address) -> None:
        if link.addr != addr:
            if link.addr is not None:
                self.counters["agent_moved"] += 1
            link.addr = addr

    def _execute(self, actions: list[Action]) -> None:
        for action in actions:
            if isinstance(action, Send):
                self._send(action)
            elif isinstance(action, Reply):
                self._send(Send(action.to, action.message), addr=action.addr)  # type: ignore[arg-type]
            elif isinstance(action, OpenSession):
                self.codec.open_session(action.peer, action.nonce_a, action.nonce_c)
                self._move(self.links[action.peer], action.addr)  # type: ignore[arg-type]
            elif isinstance(action, Stop):
                self.stop_reason = action.reason
                self._finish()
        self._drain()
        if self._timer is not None and not self._done.is_set():
            # wake at least once a second: the machine tolerates an early on_timer, and this covers a
            # deadline it checks in on_timer without reporting it (the probe timeout while registering)
            self._timer.arm(self.machine.next_deadline(), max_sleep_s=HEARTBEAT_S)

    def _send(self, send: Send, addr: Address | None = None) -> None:
        link = self.links.get(send.to)
        target = addr if addr is not None else (link.addr if link is not None else None)
        if link is None or target is None:
            self.counters["no_address"] += 1
            return
        if type(send.message) not in HANDSHAKE and not self.codec.session_id(send.to):
            self.counters["no_session"] += 1  # e.g. the final Shutdown to an area that never registered
            return
        try:
            data = self.codec.encode(send.message, to=send.to, iteration=send.iteration)
        except ValueError:
            self.counters["encode_error"] += 1
            log.warning("cannot encode %s for area %s", type(send.message).__name__, send.to,
                        exc_info=log.isEnabledFor(logging.DEBUG))
            return
        link.downlink.add(len(data))
        assert self._sender is not None
        self._sender.send(data, target, link.model)

    def _send_shutdown_to_all(self, reason: str) -> None:
        for a in sorted(self.links):
            if self.codec.session_id(a):  # only areas with a session can read it
                for _ in range(2):
                    self._send(Send(a, Shutdown(reason=reason)))

    def _drain(self) -> None:
        self.records.drain()

    def _finish(self) -> None:
        if self._loop is not None and self.stopped_at is None:
            self.stopped_at = self._loop.time()
        if self._timer is not None:
            self._timer.cancel()
        self._drain()
        self._done.set()

    # -- reporting -------------------------------------------------------------------------------
    def packet_bytes(self) -> dict[str, Any]:
        """Sizes as the simulator reports them: "0" the coordinator's datagrams, "N" agent N's."""
        out: dict[str, Any] = {}
        down = merged_range(link.downlink for link in self.links.values())
        if down:
            out["0"] = down
        for a, link in sorted(self.links.items()):
            if link.uplink.count:
                out[str(a)] = link.uplink.as_dict()
        return out

    def packet_bytes_by_area(self) -> dict[str, dict[str, Any]]:
        return {str(a): {"downlink": link.downlink.as_dict(), "uplink": link.uplink.as_dict()}
                for a, link in sorted(self.links.items())}

    def agent_addresses(self) -> dict[str, str | None]:
        return {str(a): None if link.addr is None else f"{link.addr[0]}:{link.addr[1]}"
                for a, link in sorted(self.links.items())}

    def timer_spins(self) -> int:
        return self._timer.spins if self._timer is not None else 0

    def shim_stats(self) -> dict[str, int]:
        return self._sender.stats.as_dict() if self._sender is not None else {}


ListeningFn = Callable[[LiveCoordinator], None]


async def run_coordinator(
    case: PreparedCase,
    policy: ThresholdPolicy,
    keys: Mapping[int, bytes],
    *,
    host: str = "127.0.0.1",
    port: int = 0,
    impairment: Impairment | None = None,
    seed: int | None = None,
    out_dir: str | Path | None = None,
    progress: ProgressFn | None = None,
    on_listening: ListeningFn | None = None,
    on_node: ListeningFn | None = None,
    settings: CoordinatorSettings | None = None,
    max_wall_s: float | None = None,
) -> dict[str, Any]:
    """One live run of a prepared case: bind, wait for the agents, iterate, finish; returns the summary.

    With ``out_dir`` the same files as ``extods sim`` are written there (iterations.csv and
    area_iterations.csv as the run goes, summary.json and setpoints.csv at the end). ``on_node`` is
    called with the node before it binds (to route signals to ``node.interrupt``), ``on_listening``
    with the bound node before any agent can have registered (to start local agents). An OSError
    (binding, writing a result file) becomes a ``LiveRunError`` naming what failed; a result file that
    cannot be written during the run aborts it with that message.
    """
    wall_start = time.perf_counter()
    machine = make_machine(case, policy, settings)
    try:
        writer = TraceWriter(out_dir) if out_dir is not None else None
    except OSError as exc:
        raise LiveRunError(f"cannot write the result files in {out_dir}: {os_reason(exc)}") from None

    def write_error(exc: OSError) -> None:
        reason = f"cannot write iterations.csv / area_iterations.csv in {out_dir}: {os_reason(exc)}"
        asyncio.get_running_loop().call_soon(node.abort, reason)

    sink = RecordSink(machine.recorder, writer=writer, progress=progress, on_write_error=write_error)
    node = LiveCoordinator(machine, keys, impairment=impairment, seed=seed, records=sink)
    if on_node is not None:
        on_node(node)
    try:
        if not node.done:
            try:
                await node.start(host, port)
            except OSError as exc:
                raise LiveRunError(f"cannot listen on udp {host}:{port}: {exc.strerror or exc}") from None
        if on_listening is not None and not node.done:
            on_listening(node)
        if not await node.wait(max_wall_s):
            node.abort(f"no result within the {max_wall_s:g} s wall-time limit")
        await node.close(flush_s=INTERRUPT_FLUSH_S if node.interrupted_by else 2.0)
    finally:
        if not node.done:  # cancelled, or an error: tell the agents, keep what was written
            await asyncio.shield(node.close(flush_s=INTERRUPT_FLUSH_S))
        if writer is not None:
            with contextlib.suppress(OSError):  # reported above when a write failed
                writer.close()
    central = await centralized_unless_signalled(case, node)
    summary = live_summary(case, node, total_time_s=sink.total_time_s, t_cc_s=sink.t_cc_s,
                           wall_s=time.perf_counter() - wall_start, seed=seed, centralized=central)
    if out_dir is not None:
        rows = setpoint_rows(case, machine.statistics())
        for name, write in (("summary.json", lambda p: write_json(p, summary)),
                            ("setpoints.csv", lambda p: write_setpoints_csv(p, rows))):
            path = Path(out_dir) / name
            try:
                write(path)
            except OSError as exc:
                raise LiveRunError(f"cannot write {path}: {exc.strerror or exc}") from None
    return summary


def interrupted_summary(case: PreparedCase, policy: ThresholdPolicy, signame: str, *, seed: int | None = None
                        ) -> dict[str, Any]:
    """The summary.json of a run interrupted before its coordinator existed (nothing ran yet)."""
    return {"mode": "live", "case": case.config.name, "seed": seed, "policy": policy.describe(),
            "status": RunStatus.INTERRUPTED, "message": f"interrupted by {signame} during start-up", "converged": False,
            "iterations": 0}


async def centralized_unless_signalled(case: PreparedCase, node: LiveCoordinator) -> float | None:
    """The centralized benchmark's objective, solved in a daemon thread while the loop stays responsive.

    Its solve takes seconds; a signal meanwhile (or before) gives None at once, so that an interrupted
    process is not held up by it (the thread is abandoned; it never blocks the exit).
    """
    if "centralized" in vars(case):  # solved already
        return centralized_objective(case)
    if node.signalled.is_set():
        return None
    loop = asyncio.get_running_loop()
    result: asyncio.Future[float | None] = loop.create_future()

    def settle(value: float | None, exc: BaseException | None) -> None:
        if not result.done():
            if exc is not None:
                result.set_exception(exc)
            else:
                result.set_result(value)

    def solve() -> None:
        try:
            value, exc = centralized_objective(case), None
        except Exception as error:  # handed to the loop, raised there
            value, exc = None, error
        with contextlib.suppress(RuntimeError):  # the loop is gone: nobody waits any more
            loop.call_soon_threadsafe(settle, value, exc)

    threading.Thread(target=solve, name="extods-centralized", daemon=True).start()
    signalled = asyncio.ensure_future(node.signalled.wait())
    try:
        await asyncio.wait({result, signalled}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        signalled.cancel()
    return result.result() if result.done() else None


def live_summary(case: PreparedCase, node: LiveCoordinator, *, total_time_s: float, t_cc_s: list[float],
                 wall_s: float, centralized: float | None, seed: int | None = None) -> dict[str, Any]:
    """summary.json of a live run: ``build_summary`` (mode "live") plus what only a live run knows.

    ``centralized``: the benchmark's objective (None: not at hand, e.g. an interrupted run).
    """
    stats = node.machine.statistics()
    run_s = None
    if stats.started_iterating_at is not None and node.stopped_at is not None:
        run_s = node.stopped_at - stats.started_iterating_at
    extra: dict[str, Any] = {
        "case": case.config.name,
        "seed": seed,
        "impairment": node.impairment.describe() if node.impairment is not None else None,
        "event_loop": loop_name(),
        "listen": None if node.address is None else f"{node.address[0]}:{node.address[1]}",
        "schedule_origin_wall_s": node.schedule_origin_wall_s if node.address is not None else None,
        "agents": node.agent_addresses(),
        "wall_time_s": wall_s,
        "iterating_wall_s": run_s,
        "datagrams_lost_in_network": node.shim_stats().get("lost", 0),
        "drops": counter_dict(node.codec.drops),
        "agent_drops": {str(a): counter_dict(d) for a, d in sorted(node.agent_drops.items())},
        "packet_bytes": node.packet_bytes(),
        "packet_bytes_by_area": node.packet_bytes_by_area(),
        "shim": node.shim_stats(),
        "runtime_counters": counter_dict(node.counters) | ({"timer_spins": node.timer_spins()}
                                                           if node.timer_spins() else {}),
    }
    summary = build_summary(
        mode="live",
        stats=stats,
        total_time_s=total_time_s,
        t_cc_s=t_cc_s,
        area_sizes=area_sizes(case),
        centralized_objective=centralized,
        setpoint_gaps=setpoint_gaps(case, stats),
        iterations_start_s=None if stats.started_iterating_at is None
        else stats.started_iterating_at - node.started_loop_s,
        extra=extra,
    )
    if node.interrupted_by is not None and stats.outcome is None:
        done = len(t_cc_s)  # iterations completed (the one in progress is not counted)
        summary["status"] = RunStatus.INTERRUPTED
        summary["message"] = f"interrupted by {node.interrupted_by} after {done} iteration(s)"
        summary["iterations"] = done
    elif node.abort_reason is not None and stats.outcome is None:
        summary["status"] = RunStatus.ABORTED
        summary["message"] = node.abort_reason
    return summary
