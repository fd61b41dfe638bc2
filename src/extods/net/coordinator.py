"""The coordinator machine on a real UDP socket: the live twin of the simulator's coordinator endpoint.

Every datagram goes through ``Codec.decode`` (a ``None`` is dropped; the codec counts why) and then to
``CoordinatorMachine.on_message`` with ``now`` its receipt stamp (the kernel's, ``extods.net.datagram``,
on the loop's clock; the datagrams of one wake-up are handled in the order of their stamps); the
actions it returns are executed at once (``Send``: encode, then the area's downlink model in the shim;
``Stop``: the run is over) and the one timer is re-armed from ``next_deadline()``. Wall stamps are
``now + wall_minus_mono_s`` with ``wall_minus_mono_s = time.time() - loop.time()`` taken when the
socket is bound. The loop never blocks: consensus is the only computation and it takes well under a
millisecond. Hello and Hello2 go to ``CoordinatorMachine.on_handshake`` with their source address; a
Challenge (``Reply``) goes back to that address and nowhere else. The address of an area is set when a
Hello2 opens its session (``OpenSession``, the address proven by the cookie) and moves only with a
datagram of that session, so a restarted agent on a new port is found again, and junk or replays from
anywhere change nothing. Each proven address gets a socket of its own, connected to it, and the
listener is read at a bounded rate (``extods.net.peer_sockets``), so that a flood from elsewhere does
not queue before the agents.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from extods.impairment import Impairment, LinkModel
from extods.net.loop import note_receive_error
from extods.net.peer_sockets import PeerSockets
from extods.net.shim import Address, ImpairedSender
from extods.net.timer import DeadlineTimer
from extods.net.timerfd import request_short_slice
from extods.protocol.coordinator import CoordinatorMachine
from extods.protocol.events import Action, DriverEvent, OpenSession, Reply, Send, Stop, outgoing
from extods.protocol.verify import claimed_drops
from extods.results.outputs import SizeRange, merged_range
from extods.results.records import RecordSink
from extods.wire.body import HANDSHAKE
from extods.wire.codec import VERSION, Codec
from extods.wire.messages import Hello, Hello2, SetpointsAck, Shutdown

log = logging.getLogger("extods.net.coordinator")

HEARTBEAT_S = 1.0
HANDSHAKE_RATE_PER_S = 50.0  # tag checks per source host, area and second of datagrams not from their session's address


@dataclass
class AreaLink:
    """What the coordinator knows about reaching one area's agent."""

    area: int
    model: LinkModel | None
    addr: Address | None = None
    downlink: SizeRange = field(default_factory=SizeRange)
    uplink: SizeRange = field(default_factory=SizeRange)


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
        max_send_bytes: int | None = None,
    ) -> None:
        self.machine = machine
        # max_send_bytes: a larger message goes out in fragments (docs/protocol.md section 18; None: 1200 B)
        self.codec = Codec(sender_id=0, keys=dict(keys), handshake_rate_per_s=HANDSHAKE_RATE_PER_S,
                           max_send_bytes=max_send_bytes)
        self.impairment = impairment
        self.rng = np.random.default_rng(seed)
        self.links = {a: AreaLink(a, impairment.link(a, "downlink") if impairment else None) for a in machine.area_ids}
        self.records = records or RecordSink(machine.recorder)  # drained after every batch of actions
        self.counters: collections.Counter[str] = collections.Counter()
        self.abort_reason: str | None = None
        self.interrupted_by: str | None = None  # the signal that ended the run ("SIGINT", ...)
        self.signalled = asyncio.Event()  # a signal came (also after the run had ended)
        self.agent_drops: dict[int, dict[str, int]] = {}  # each agent's own drop counters (its SetpointsAck)
        self.agent_drops_clamped: set[int] = set()  # areas whose claimed counts were above MAX_CLAIMED_DROPS
        self.stop_reason: str | None = None
        self.address: tuple[str, int] | None = None
        self.started_loop_s = 0.0
        self.short_slice = False  # the event loop's thread runs with a short scheduler slice (extods.net.timerfd)
        self.stopped_at: float | None = None  # loop time of the end of the run
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sockets: PeerSockets | None = None
        self._inbox: list[tuple[float, int, bytes, Address]] = []  # read, not yet handled (in receipt order)
        self._inbox_seq = 0
        self._stamping = "read"
        self._socket_stats: dict[str, int | str] = {}
        self._timer: DeadlineTimer | None = None
        self._sender: ImpairedSender | None = None
        self._done = asyncio.Event()
        self._events: collections.deque[DriverEvent] = collections.deque()  # taken from the machine, not yet awaited
        self._event_waiter: asyncio.Future[None] | None = None

    # -- lifecycle -------------------------------------------------------------------------------
    async def start(self, host: str, port: int) -> tuple[str, int]:
        """Bind ``host:port`` (0: any free port), start the machine; returns the bound address."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        self.short_slice = request_short_slice()  # this thread answers datagrams and releases the delay line
        self.started_loop_s = loop.time()  # zero of the impairment schedules' clock
        self._sender = ImpairedSender(loop, start_s=self.started_loop_s, rng=self.rng)
        self._sockets = PeerSockets(loop, self._received, self._socket_error)
        self.address = await self._sockets.open(host, port)
        self._stamping = self._sockets.stamping
        self._sender.attach(self._sockets)  # type: ignore[arg-type]  (sendto and is_closing, as a transport)
        self._timer = DeadlineTimer(loop, self._on_timer)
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
        if self._sockets is not None:
            self._socket_stats = self._sockets.stats()
            self._sockets.close()
            self._sockets = None

    async def next_event(self, *kinds: type) -> DriverEvent | None:
        """The machine's next driver event of one of ``kinds`` (``extods.protocol.events``; events of other kinds
        queued before it are skipped); None once the run has ended. Awaited, never polled: the event is handed
        over as soon as the datagram or timer that caused it has been handled."""
        while True:
            while self._events:
                event = self._events.popleft()
                if isinstance(event, kinds):
                    return event
            if self._done.is_set():
                return None
            assert self._loop is not None, "next_event before start"
            self._event_waiter = self._loop.create_future()
            await self._event_waiter

    def _take_events(self) -> None:
        """Move the machine's queued driver events here and wake whoever awaits one."""
        while (event := self.machine.next_event()) is not None:
            self._events.append(event)
        self._wake()

    def _wake(self) -> None:
        waiter = self._event_waiter
        if waiter is not None and not waiter.done() and (self._events or self._done.is_set()):
            waiter.set_result(None)

    # -- inputs ----------------------------------------------------------------------------------
    def _received(self, data: bytes, addr: Address, received: float) -> None:
        """A datagram read from one of the sockets: handled once this wake-up's reads are done, in the order
        of their receipt stamps (the sockets are read one after another, the machine's clock moves forward)."""
        if not self._inbox:
            assert self._loop is not None
            self._loop.call_soon(self._handle_inbox)
        self._inbox_seq += 1
        self._inbox.append((received, self._inbox_seq, data, addr))

    def _handle_inbox(self) -> None:
        inbox, self._inbox = self._inbox, []
        inbox.sort()
        for received, _, data, addr in inbox:
            self.datagram_received(data, addr, received)

    def _socket_error(self, exc: OSError) -> None:  # ICMP errors of earlier sends: that datagram is lost
        self.counters["socket_error"] += 1

    def datagram_received(self, data: bytes, addr: Address, received: float | None = None) -> None:
        """One datagram, received at ``received`` (loop clock; None: now). Nothing raised here ever leaves."""
        if self._done.is_set():
            return
        self.counters["datagrams"] += 1
        try:
            assert self._loop is not None
            now = self._loop.time() if received is None else received  # the receipt (t4), before the tag check
            got = self.codec.decode(data, now=now, addr=addr)
            if got is None:
                if self.codec.drops["old_version"] == 1 and not self.counters["old_version_logged"]:
                    self.counters["old_version_logged"] = 1
                    log.warning("dropped a datagram of an older protocol version (%d) from %s:%s: this coordinator "
                                "speaks version %d: upgrade the agent; further ones are only counted "
                                "(drops.old_version)", data[2], *addr[:2], VERSION)
                return
            link = self.links.get(got.sender_id)
            if link is None:  # the codec holds keys of our areas only, so this cannot happen
                self.counters["unknown_area"] += 1
                return
            for size in got.datagram_sizes or (len(data),):  # every piece of a message that came in fragments
                link.uplink.add(size)
            if isinstance(got.message, Hello | Hello2):  # link-key tagged: proves nothing about the address
                self._execute(self.machine.on_handshake(now, got.sender_id, got.message, addr=addr, size=len(data)))
                return
            self._move(link, addr)  # a datagram of the area's current session (the codec checked)
            if isinstance(got.message, SetpointsAck) and got.message.drops:
                drops, clamped = claimed_drops(got.message.drops)  # the agent's claim, bounded
                self.agent_drops[got.sender_id] = drops
                if clamped:
                    self.agent_drops_clamped.add(got.sender_id)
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
            if self._sockets is not None:  # a proven address: its datagrams get a socket of their own
                self._sockets.connect(link.area, addr)

    def _execute(self, actions: list[Action]) -> None:
        for action in actions:
            if isinstance(action, Send):
                self._send(action)
            elif isinstance(action, Reply):
                self._send(Send(action.to, action.message), addr=action.addr)  # type: ignore[arg-type]
            elif isinstance(action, OpenSession):
                self.codec.open_session(action.peer, action.nonce_a, action.nonce_c, addr=action.addr)
                self._move(self.links[action.peer], action.addr)  # type: ignore[arg-type]
            elif isinstance(action, Stop):
                self.stop_reason = action.reason
                self._finish()
        self._drain()
        self._take_events()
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
        assert self._sender is not None and self._loop is not None
        try:  # a stamped message (t1) takes its stamp now, right before it is encoded and sent
            datagrams = self.codec.encode_datagrams(outgoing(send, self._loop.time()), to=send.to,
                                                    iteration=send.iteration)
        except ValueError:
            self.counters["encode_error"] += 1
            log.warning("cannot encode %s for area %s", type(send.message).__name__, send.to,
                        exc_info=log.isEnabledFor(logging.DEBUG))
            return
        for data in datagrams:  # one, or the fragments of a message over the datagram limit
            link.downlink.add(len(data))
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
        self._wake()  # a waiting driver gets None: the run is over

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

    @property
    def receive_stamps(self) -> str:
        """How receipts are stamped: "kernel" (SO_TIMESTAMPNS) or "read" (when the loop reads the datagram)."""
        return self._stamping

    def socket_stats(self) -> dict[str, int | str]:
        """The listener's and the agents' own sockets' counts (``extods.net.peer_sockets``)."""
        return self._socket_stats if self._sockets is None else self._sockets.stats()

    def shim_stats(self) -> dict[str, float | str | bool]:
        """What the downlink delay line did (``SendStats``), its release timer ("timerfd" or "loop") and whether
        the loop's thread runs with a short scheduler slice."""
        if self._sender is None:
            return {}
        return {**self._sender.stats.as_dict(), "release_timer": self._sender.release_timer,
                "short_slice": self.short_slice}
