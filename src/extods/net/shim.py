"""User-space impairment at the datagram layer (DESIGN.md section 7): the sender holds the link model.

No kernel network emulator is needed: every datagram an endpoint sends goes through the
``LinkModel`` of its link (coordinator: the downlink of the destination area; agent: its uplink),
which answers with the delays of the copies that arrive (``[]`` lost, two delays duplicated, a held
back copy reordered). Each copy is handed to the socket after its delay; zero delay sends at once.
``now_s`` for schedules is seconds since this sender started.

The event loop's timers wake in whole milliseconds (epoll's timeout is rounded up), so a copy handed
over by ``loop.call_later(delay)`` would leave about 0.5 ms late on average, and every emulated round
trip would come out about 1 ms longer than its two delays. The delayed copies therefore wait in a heap
on ``time.monotonic()`` and are released by a precise timer (``extods.net.timerfd``: a timerfd the loop
watches, armed to the nanosecond for the earliest copy): the sender sleeps until a copy is due and
wakes then, as a task that slept (on a loaded host the scheduler lets such a task run before one that
computes; a sender that spun on the CPU to wait the rest out lost its core to the processes it woke).
A copy leaves at its delay, never before it, late only by the host's wake-up latency (``late_mean_s``,
``late_max_s``). Where there is no timerfd the loop's timer wakes up to one grain (``TIMER_GRAIN_S``)
early and the rest is waited out on the CPU (under 1 ms), as before; ``release_timer`` says which
("timerfd" or "loop").
"""

from __future__ import annotations

import asyncio
import heapq
import time
from dataclasses import dataclass

import numpy as np

from extods.impairment import LinkModel
from extods.net.timerfd import PreciseTimer

Address = tuple  # (host, port) or (host, port, flowinfo, scope_id)
TIMER_GRAIN_S = 0.001  # how late the event loop's timers may wake (epoll waits in whole milliseconds)
SPIN_S = 20e-6  # a copy due this soon after the one just sent leaves in the same wake-up (waited out on the CPU)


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
        self._heap: list[tuple[float, int, bytes, Address]] = []  # (due on time.monotonic(), id, data, addr)
        self._next_id = 0
        self._precise = PreciseTimer.create(loop, self._release)
        self._timer_kind = "timerfd" if self._precise is not None else "loop"
        self._fallback: asyncio.TimerHandle | None = None
        self._armed_for: float | None = None
        self.stats = SendStats()

    def attach(self, transport: asyncio.DatagramTransport) -> None:
        self._transport = transport

    @property
    def release_timer(self) -> str:
        """"timerfd" (precise) or "loop" (the loop's timer a grain early, the rest on the CPU)."""
        return self._timer_kind

    @property
    def pending(self) -> int:
        """Delayed copies not yet handed to the socket."""
        return len(self._heap)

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
        now = time.monotonic()  # the loop's clock may be coarser (uvloop: 1 ms)
        for d in delays:
            if d <= 0.0:
                self._sendto(data, addr)
            else:
                self.stats.delayed += 1
                self._next_id += 1
                heapq.heappush(self._heap, (now + d, self._next_id, data, addr))
        self._arm()

    def _arm(self) -> None:
        """Arm the release timer for the earliest copy (a no-op when it is armed for it already)."""
        if not self._heap:
            return
        due = self._heap[0][0]
        if self._armed_for == due:
            return
        self._armed_for = due
        if self._precise is not None:
            self._precise.arm(due)
            return
        if self._fallback is not None:
            self._fallback.cancel()
        wait_s = due - time.monotonic() - TIMER_GRAIN_S
        self._fallback = self._loop.call_at(self._loop.time() + max(0.0, wait_s), self._release)

    def _release(self) -> None:
        """Hand every copy that is due to the socket (the next one too, if it is due within a few us)."""
        self._armed_for = None
        self._fallback = None
        if self._precise is None and self._heap:  # the loop's timer woke early: wait the rest out on the CPU
            stop_at = min(self._heap[0][0], time.monotonic() + 2 * TIMER_GRAIN_S)
            while time.monotonic() < stop_at:
                pass
        while self._heap:
            now = time.monotonic()
            due = self._heap[0][0]
            if due > now + SPIN_S:
                break
            while time.monotonic() < due:  # never early (at most SPIN_S on the CPU)
                pass
            _, _, data, addr = heapq.heappop(self._heap)
            self._sendto(data, addr)
            late_s = max(0.0, time.monotonic() - due)
            self.stats.late_total_s += late_s
            self.stats.late_max_s = max(self.stats.late_max_s, late_s)
        self._arm()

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
        while self._heap and self._loop.time() < deadline:
            await asyncio.sleep(0.01)

    def cancel_pending(self) -> None:
        """Forget the delayed copies not yet sent, and release the timer."""
        self._heap.clear()
        self._armed_for = None
        if self._fallback is not None:
            self._fallback.cancel()
            self._fallback = None
        if self._precise is not None:
            self._precise.close()
            self._precise = None
