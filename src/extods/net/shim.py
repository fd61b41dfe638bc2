"""User-space impairment at the datagram layer (DESIGN.md section 7): the sender holds the link model.

No kernel network emulator is needed: every datagram an endpoint sends goes through the
``LinkModel`` of its link (coordinator: the downlink of the destination area; agent: its uplink),
which answers with the delays of the copies that arrive (``[]`` lost, two delays duplicated, a held
back copy reordered). Each copy is handed to the socket after its delay; zero delay sends at once.
``now_s`` for schedules is seconds since this sender started.

The event loop's timers wake in whole milliseconds (epoll's timeout is rounded up), so a copy handed
over by ``loop.call_later(delay)`` would leave about 0.5 ms late on average, and every emulated round
trip would come out about 1 ms longer than its two delays. The sender therefore wakes up to one
timer grain (``TIMER_GRAIN_S``) early and waits the rest of the delay out on the CPU (under 1 ms; a
sleep would need a second wake-up): a copy leaves at its delay, never before it, late only by the
host's wake-up latency. Due times are kept on ``time.monotonic()``, not on the loop's clock, which
under uvloop counts whole milliseconds.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass

import numpy as np

from extods.impairment import LinkModel

Address = tuple  # (host, port) or (host, port, flowinfo, scope_id)
TIMER_GRAIN_S = 0.001  # how late the event loop's timers may wake (epoll waits in whole milliseconds)


@dataclass
class SendStats:
    """What the shim did with the datagrams offered to it."""

    offered: int = 0
    lost: int = 0
    copies: int = 0
    delayed: int = 0
    send_errors: int = 0
    late_total_s: float = 0.0  # how much later than their delays the delayed copies left, summed
    late_max_s: float = 0.0

    def as_dict(self) -> dict[str, float]:
        """The counts, and the delayed copies' lateness (mean and largest, s: what the host added to the delays)."""
        return {"offered": self.offered, "lost": self.lost, "copies": self.copies, "delayed": self.delayed,
                "send_errors": self.send_errors,
                "late_mean_s": self.late_total_s / self.delayed if self.delayed else 0.0,
                "late_max_s": self.late_max_s}


class ImpairedSender:
    """Sends datagrams on one transport, each through an optional link model."""

    def __init__(self, loop: asyncio.AbstractEventLoop, *, start_s: float, rng: np.random.Generator) -> None:
        self._loop = loop
        self._start_s = start_s
        self._rng = rng
        self._transport: asyncio.DatagramTransport | None = None
        self._pending: dict[int, asyncio.TimerHandle] = {}
        self._next_id = 0
        self.stats = SendStats()

    def attach(self, transport: asyncio.DatagramTransport) -> None:
        self._transport = transport

    @property
    def pending(self) -> int:
        """Delayed copies not yet handed to the socket."""
        return len(self._pending)

    def send(self, data: bytes, addr: Address, link: LinkModel | None) -> None:
        """Send ``data`` to ``addr`` as the link model says (``None``: ideal, at once)."""
        self.stats.offered += 1
        if link is None:
            self._sendto(data, addr)
            return
        delays = link.transmit(self._loop.time() - self._start_s, self._rng)
        if not delays:
            self.stats.lost += 1
            return
        loop_now, now = self._loop.time(), time.monotonic()  # the loop's clock may be coarser (uvloop: 1 ms)
        for d in delays:
            if d <= 0.0:
                self._sendto(data, addr)
            else:
                self.stats.delayed += 1
                self._next_id += 1
                due = now + d  # time.monotonic(): the copy leaves then; the loop's timer wakes a grain before
                self._pending[self._next_id] = self._loop.call_at(loop_now + d - TIMER_GRAIN_S, self._send_later,
                                                                  self._next_id, due, data, addr)

    def _send_later(self, ident: int, due: float, data: bytes, addr: Address) -> None:
        self._pending.pop(ident, None)
        stop_at = min(due, time.monotonic() + 2 * TIMER_GRAIN_S)  # (a coarse loop clock: up to 2 grains early)
        while time.monotonic() < stop_at:  # the timer woke a little before the copy is due: wait it out
            pass  # on the CPU: a sleep would need a second wake-up, which a loaded host makes late
        self._sendto(data, addr)
        late_s = max(0.0, time.monotonic() - due)
        self.stats.late_total_s += late_s
        self.stats.late_max_s = max(self.stats.late_max_s, late_s)

    def _sendto(self, data: bytes, addr: Address) -> None:
        transport = self._transport
        if transport is None or transport.is_closing():
            self.stats.send_errors += 1
            return
        try:
            transport.sendto(data, addr)
            self.stats.copies += 1
        except OSError:  # e.g. no route: the datagram is lost like any other
            self.stats.send_errors += 1

    async def flush(self, timeout_s: float) -> None:
        """Wait (at most ``timeout_s``) until every delayed copy has been handed to the socket."""
        deadline = self._loop.time() + timeout_s
        while self._pending and self._loop.time() < deadline:
            await asyncio.sleep(0.01)

    def cancel_pending(self) -> None:
        for handle in self._pending.values():
            handle.cancel()
        self._pending.clear()
