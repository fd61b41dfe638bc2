"""The coordinator's sockets: one listening socket, and one connected socket per agent address.

A coordinator serves every agent on one port. Read from one socket, a flood of junk from anywhere (a
keyless sender copying a live session's header, say) is read, stamped and checked one datagram at a time
before the agents' own datagrams queued behind it, and costs the coordinator as much as the sender wants.
So once an agent's address is proven (its session opened, or a datagram of its session came from a new
address), the coordinator opens a second socket on the same address and port (``SO_REUSEPORT``) and
``connect()``s it to that agent's address. Linux delivers a datagram to the connected socket whose peer
matches its source before any unconnected one (its lookup scores an exact four-tuple highest, IPv4 and
IPv6 alike, and a reuseport group's connected members are only chosen by that score), so each agent's
datagrams arrive on a socket of their own, read at once, and everything else lands on the listener.

The listener is read at a bounded rate (``LISTENER_RATE_PER_S``; it only needs to carry handshakes):
under a flood the rest waits in its buffer (kept small) and the kernel drops what does not fit (counted,
``kernel_drops``), so a flood costs the coordinator at most that many reads a second, and a Hello of a new
agent still gets through in proportion. What the core sees is unchanged: the same datagrams with their
source addresses, whichever socket they came by. Where ``SO_REUSEPORT`` or a connected socket is not
available, everything is read from the listener, unbounded, as before (``sorting`` says which).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import socket
from collections.abc import Callable

from extods.net.datagram import Address, DatagramHandler, DatagramSocket, bind_udp, udp_socket

LISTENER_RATE_PER_S = 2000.0  # datagrams a second read from the listener while agents have their own sockets
LISTENER_BURST = 256
LISTENER_BUFFER_BYTES = 256 * 1024  # the listener's receive buffer then (the kernel doubles it for overhead)
CONNECTED_BUFFER_BYTES = 4 * 1024 * 1024  # an agent's own socket (the kernel caps it: net.core.rmem_max)
MAX_CONNECTED = 4096  # agent addresses with a socket of their own; more are served by the listener
SORTING_CONNECTED = "connected"
SORTING_LISTENER = "listener"


def _set_receive_buffer(sock: socket.socket, size: int) -> None:
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)


class PeerSockets:
    """The listener and the agents' connected sockets of one coordinator; ``open``, then ``connect`` each
    agent's proven address; every datagram goes to ``on_datagram(data, addr, receipt)``."""

    def __init__(self, loop: asyncio.AbstractEventLoop, on_datagram: DatagramHandler,
                 on_error: Callable[[OSError], None]) -> None:
        self._loop = loop
        self._on_datagram = on_datagram
        self._on_error = on_error
        self.listener: DatagramSocket | None = None
        self.sorting = SORTING_LISTENER
        self._by_addr: dict[Address, DatagramSocket] = {}
        self._addr_of: dict[int, Address] = {}  # area -> the address its socket is connected to
        self.counters: collections.Counter[str] = collections.Counter()

    async def open(self, host: str, port: int) -> tuple[str, int]:
        """Bind the listener to ``host:port`` (SO_REUSEPORT when available); returns the bound address."""
        try:
            sock = await bind_udp(host, port, reuse_port=True)
            self.sorting = SORTING_CONNECTED
        except OSError:  # no SO_REUSEPORT here, or the port is held: one socket (whose bind says why it fails)
            sock = await bind_udp(host, port)
        if self.sorting == SORTING_CONNECTED:
            _set_receive_buffer(sock, LISTENER_BUFFER_BYTES)
            rate: float | None = LISTENER_RATE_PER_S
        else:
            _set_receive_buffer(sock, CONNECTED_BUFFER_BYTES)
            rate = None
        self.listener = DatagramSocket(self._loop, sock, self._on_datagram, self._on_error, rate_per_s=rate,
                                       burst=LISTENER_BURST)
        name = sock.getsockname()
        return str(name[0]), int(name[1])

    @property
    def stamping(self) -> str:
        return self.listener.stamping if self.listener is not None else "read"

    def connect(self, area: int, addr: Address) -> None:
        """Give ``area``'s agent at ``addr`` a socket of its own (shared by areas at one address)."""
        if self.listener is None or self.sorting != SORTING_CONNECTED or self._addr_of.get(area) == addr:
            return
        self.disconnect(area)
        if addr not in self._by_addr:
            if len(self._by_addr) >= MAX_CONNECTED:
                self.counters["connected_full"] += 1
                return
            sock = self._connected_socket(addr)
            if sock is None:
                return
            self._by_addr[addr] = DatagramSocket(self._loop, sock, self._on_datagram, self._on_error)
            self.counters["connected_opened"] += 1
        self._addr_of[area] = addr

    def _connected_socket(self, addr: Address) -> socket.socket | None:
        assert self.listener is not None
        local = self.listener.sock.getsockname()
        try:
            sock = udp_socket(self.listener.sock.family, reuse_port=True)
        except OSError:
            self.counters["connect_failed"] += 1
            return None
        try:
            sock.bind(local)
            sock.connect(addr)
        except OSError:  # e.g. an address of the other family: this agent is served by the listener
            sock.close()
            self.counters["connect_failed"] += 1
            return None
        _set_receive_buffer(sock, CONNECTED_BUFFER_BYTES)
        return sock

    def disconnect(self, area: int) -> None:
        """``area`` no longer uses its socket; closed when no other area does."""
        addr = self._addr_of.pop(area, None)
        if addr is None or addr in self._addr_of.values():
            return
        own = self._by_addr.pop(addr, None)
        if own is not None:
            own.read_queued()  # hand on what is still queued (its agent may have moved)
            self.counters["closed_datagrams"] += own.datagrams
            own.close()
            self.counters["connected_closed"] += 1

    def connected_area_count(self) -> int:
        return len(self._addr_of)

    def stats(self) -> dict[str, int | str]:
        """Datagrams read by the listener and by the agents' sockets, and what the kernel dropped on each."""
        own = list(self._by_addr.values())
        listener = self.listener
        return {
            "sorting": self.sorting,
            "listener_datagrams": listener.datagrams if listener is not None else 0,
            "listener_kernel_drops": listener.kernel_drops if listener is not None else 0,
            "listener_read_pauses": listener.read_pauses if listener is not None else 0,
            "connected_sockets": len(own),
            "connected_datagrams": sum(s.datagrams for s in own) + self.counters["closed_datagrams"],
            "connected_kernel_drops": sum(s.kernel_drops for s in own),
            **{k: int(v) for k, v in sorted(self.counters.items()) if k != "closed_datagrams"},
        }

    def sendto(self, data: bytes, addr: Address) -> None:
        """Every datagram leaves by the listener (the same source address and port as before)."""
        assert self.listener is not None
        self.listener.sendto(data, addr)

    def is_closing(self) -> bool:
        return self.listener is None or self.listener.is_closing()

    def get_extra_info(self, name: str, default: object = None) -> object:
        return self.listener.get_extra_info(name, default) if self.listener is not None else default

    def close(self) -> None:
        for own in self._by_addr.values():
            own.close()
        self._by_addr.clear()
        self._addr_of.clear()
        if self.listener is not None:
            self.listener.close()
