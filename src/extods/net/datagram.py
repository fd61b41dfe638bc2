"""UDP sockets of the live adapters, read with ``recvmsg`` so that every datagram carries its receipt stamp.

asyncio's datagram transport reads with ``recvfrom`` and hands a datagram over when the event loop gets
round to it; a stamp taken then (``loop.time()`` in the callback) holds the receiver's wake-up latency,
which on a loaded host is most of the error of a measured round trip. Here the kernel stamps each datagram
as it is queued on the socket (``SO_TIMESTAMPNS``, CLOCK_REALTIME in the ancillary data) and the stamp is
moved onto the loop's clock by the datagram's age at the read (``loop.time() - (time.time() - stamp)``), so
a clock step between the two readings cannot move it by more than the step. Where the option is not
available (not Linux, or the kernel refuses it), the stamp is the time of the read: ``stamping`` says which
is in force ("kernel" or "read"), summary.json reports it as ``receive_stamps``. (Linux turns its receive
stamping on for the host a moment after the first socket asks, from a deferred work item: a datagram that
arrives before that is stamped when read, as without the option.)

``DatagramSocket`` also offers the part of asyncio's ``DatagramTransport`` the senders use (``sendto``,
``is_closing``, ``get_extra_info``, ``close``; a send the kernel cannot take at once waits in a queue as
asyncio's would). ``rate_per_s`` bounds how many datagrams a second it reads: the rest stays in the
socket's buffer, and once that is full the kernel drops what comes, counted in ``kernel_drops``.
"""

from __future__ import annotations

import asyncio
import collections
import socket
import struct
import sys
import time
from collections.abc import Callable
from typing import Any

Address = tuple  # (host, port) or (host, port, flowinfo, scope_id)
DatagramHandler = Callable[[bytes, Address, float], None]  # (data, source address, receipt stamp on the loop clock)

STAMPING_KERNEL = "kernel"
STAMPING_READ = "read"
MAX_DATAGRAM_BYTES = 65_535
READ_BATCH = 64  # datagrams read per wake-up at most, so that one busy socket cannot starve the others
RESUME_MIN_S = 0.002  # a rate-bounded socket whose budget is spent is looked at again this much later at the soonest

# Linux's option numbers (asm-generic; the same on x86 and arm; Python's socket module does not name them)
_LINUX_GENERIC = sys.platform.startswith("linux")
SO_TIMESTAMPNS = 35  # SO_TIMESTAMPNS_OLD: struct timespec of native longs in SCM_TIMESTAMPNS
SO_RXQ_OVFL = 40  # a uint32 in every datagram's ancillary data: datagrams the socket dropped so far
SO_MEMINFO = 55  # getsockopt: the socket's memory counters, SK_MEMINFO_DROPS (index 8) its drops
_MEMINFO = struct.Struct("@9I")
_TIMESPEC = struct.Struct("@ll")
_OVFL = struct.Struct("@I")
_ANCILLARY_BYTES = socket.CMSG_SPACE(_TIMESPEC.size) + socket.CMSG_SPACE(_OVFL.size)


def enable_kernel_stamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp every datagram queued on ``sock``; False where it cannot (then stamp at read)."""
    if not _LINUX_GENERIC:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        return bool(sock.getsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS))
    except OSError:
        return False


def enable_drop_count(sock: socket.socket) -> bool:
    """Ask for the count of datagrams the kernel dropped on ``sock`` (full buffer); False where it cannot."""
    if not _LINUX_GENERIC:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
        return True
    except OSError:
        return False


class DatagramSocket:
    """One UDP socket on the event loop: reads with kernel stamps, sends like asyncio's transport."""

    def __init__(self, loop: asyncio.AbstractEventLoop, sock: socket.socket, on_datagram: DatagramHandler,
                 on_error: Callable[[OSError], None], *, rate_per_s: float | None = None,
                 burst: int = READ_BATCH) -> None:
        sock.setblocking(False)
        self.sock = sock
        self._loop = loop
        self._on_datagram = on_datagram
        self._on_error = on_error
        self.kernel_stamps = enable_kernel_stamps(sock)
        self.counts_drops = enable_drop_count(sock)
        self.rate_per_s = rate_per_s
        self._burst = float(max(1, burst))
        self._tokens = self._burst
        self._tokens_at = loop.time()
        self._resume: asyncio.TimerHandle | None = None
        self._buffer = bytearray(MAX_DATAGRAM_BYTES)
        self._view = memoryview(self._buffer)
        self._out: collections.deque[tuple[bytes, Address]] = collections.deque()
        self._closing = False
        self.datagrams = 0  # read from this socket
        self._drops_seen = 0  # the kernel's count in the last datagram's ancillary data (SO_RXQ_OVFL)
        self.truncated = 0
        self.read_pauses = 0  # times the read budget was spent and reading paused
        loop.add_reader(sock.fileno(), self._readable)

    @property
    def kernel_drops(self) -> int:
        """Datagrams the kernel dropped on this socket (a full buffer): its own count where it gives it
        (SO_MEMINFO), else the count the last datagram read carried (SO_RXQ_OVFL; 0 where neither)."""
        if _LINUX_GENERIC and not self._closing:
            try:
                return int(_MEMINFO.unpack(self.sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, _MEMINFO.size))[8])
            except (OSError, struct.error):
                pass
        return self._drops_seen

    @property
    def stamping(self) -> str:
        """"kernel" (SO_TIMESTAMPNS) or "read" (the time the datagram was read)."""
        return STAMPING_KERNEL if self.kernel_stamps else STAMPING_READ

    # -- the transport's part the senders use ------------------------------------------------------------------
    def sendto(self, data: bytes, addr: Address) -> None:
        """Send now; if the kernel's send buffer is full, queue and send once it has room (in order)."""
        if self._closing:
            return
        if self._out:
            self._out.append((data, addr))
            return
        try:
            self.sock.sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            self._out.append((data, addr))
            self._loop.add_writer(self.sock.fileno(), self._writable)
        except OSError as exc:  # e.g. no route, or the ICMP error of an earlier send: that datagram is lost
            self._on_error(exc)

    def _writable(self) -> None:
        while self._out:
            data, addr = self._out[0]
            try:
                self.sock.sendto(data, addr)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self._on_error(exc)
            self._out.popleft()
        self._loop.remove_writer(self.sock.fileno())

    def is_closing(self) -> bool:
        return self._closing

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        if name == "socket":
            return self.sock
        if name == "sockname":
            return self.sock.getsockname()
        if name == "peername":
            try:
                return self.sock.getpeername()
            except OSError:
                return default
        return default

    def close(self) -> None:
        if self._closing:
            return
        self._closing = True
        if self._resume is not None:
            self._resume.cancel()
        fd = self.sock.fileno()
        if fd >= 0:
            self._loop.remove_reader(fd)
            self._loop.remove_writer(fd)
        self._out.clear()
        self.sock.close()

    # -- reading -------------------------------------------------------------------------------------------
    def read_queued(self) -> int:
        """Read everything queued now, whatever the rate bound (e.g. before closing); returns how many."""
        rate, self.rate_per_s = self.rate_per_s, None
        start = self.datagrams
        try:
            while not self._closing:
                count = self.datagrams
                self._readable()
                if self.datagrams == count:
                    break
        finally:
            self.rate_per_s = rate
        return self.datagrams - start

    def _budget(self) -> int:
        if self.rate_per_s is None:
            return READ_BATCH
        now = self._loop.time()
        self._tokens = min(self._burst, self._tokens + max(0.0, now - self._tokens_at) * self.rate_per_s)
        self._tokens_at = now
        return min(READ_BATCH, int(self._tokens))

    def _readable(self) -> None:
        budget = self._budget()
        if budget <= 0:
            self._pause()
            return
        wall_now, loop_now = time.time(), self._loop.time()
        read = 0
        while read < budget and not self._closing:
            try:
                n, ancillary, flags, addr = self.sock.recvmsg_into([self._view], _ANCILLARY_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # a connected socket's pending ICMP error, say: reported, then read on
                self._on_error(exc)
                read += 1
                continue
            read += 1
            if flags & socket.MSG_TRUNC:
                self.truncated += 1
                continue
            self.datagrams += 1
            self._on_datagram(bytes(self._view[:n]), addr, self._stamp(ancillary, wall_now, loop_now))
        if self.rate_per_s is not None:
            self._tokens -= read
            if self._tokens < 1.0 and not self._closing:
                self._pause()

    def _stamp(self, ancillary: list[tuple[int, int, bytes]], wall_now: float, loop_now: float) -> float:
        """The receipt on the loop's clock: the kernel's stamp moved by the datagram's age, else the read."""
        stamp = loop_now
        for level, kind, payload in ancillary:
            if level != socket.SOL_SOCKET:
                continue
            if kind == SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack_from(payload)
                age_s = wall_now - (sec + 1e-9 * nsec)
                stamp = loop_now - age_s if age_s > 0.0 else loop_now
            elif kind == SO_RXQ_OVFL and len(payload) >= _OVFL.size:
                self._drops_seen = _OVFL.unpack_from(payload)[0]
        return stamp

    def _pause(self) -> None:
        """The read budget is spent: stop watching the socket until a datagram's worth of it is back."""
        if self._resume is not None or self._closing:
            return
        self.read_pauses += 1
        self._loop.remove_reader(self.sock.fileno())
        assert self.rate_per_s is not None
        wait_s = max(RESUME_MIN_S, (1.0 - self._tokens) / self.rate_per_s)
        self._resume = self._loop.call_later(wait_s, self._resumed)

    def _resumed(self) -> None:
        self._resume = None
        if not self._closing:
            self._loop.add_reader(self.sock.fileno(), self._readable)


def udp_socket(family: int, *, reuse_port: bool = False) -> socket.socket:
    """A UDP socket of ``family``; with ``reuse_port`` SO_REUSEPORT is set (OSError where it cannot be)."""
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        if reuse_port:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    except (OSError, AttributeError):
        sock.close()
        raise OSError("SO_REUSEPORT is not available") from None
    return sock


async def bind_udp(host: str, port: int, *, reuse_port: bool = False) -> socket.socket:
    """A UDP socket bound to ``host:port`` (the first address ``host`` resolves to; port 0: any free one)."""
    loop = asyncio.get_running_loop()
    infos = await loop.getaddrinfo(host, port, type=socket.SOCK_DGRAM, flags=socket.AI_PASSIVE)
    if not infos:
        raise OSError(f"cannot resolve {host!r}")
    error: OSError | None = None
    for family, _, _, _, addr in infos:  # as asyncio does: the first address that binds
        try:
            return bind_address(family, addr, reuse_port=reuse_port)
        except OSError as exc:
            error = error or exc
    assert error is not None
    raise error


def bind_address(family: int, addr: Address, *, reuse_port: bool = False) -> socket.socket:
    """A UDP socket of ``family`` bound to ``addr``; with ``reuse_port`` only if no socket holds that port yet
    (a plain bind first: a second coordinator started on the same port by mistake fails, as without
    SO_REUSEPORT, instead of sharing the first one's datagrams)."""
    if reuse_port:
        probe = bind_address(family, addr)
        addr = probe.getsockname()  # the port the kernel chose for port 0
        probe.close()
    sock = udp_socket(family, reuse_port=reuse_port)
    try:
        sock.bind(addr)
    except OSError:
        sock.close()
        raise
    return sock
