"""The one armed timer of a sans-IO machine under asyncio.

After every call into a machine the driver re-arms this timer from ``machine.next_deadline()``; it
keeps a single ``loop.call_at`` handle and only replaces it when the deadline changes, so a machine
that is fed a thousand datagrams a second does not churn the loop's timer heap.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable

# A machine whose deadline does not move after its timer fired (it had nothing to do yet) is woken
# again this much later instead of immediately, so a stuck deadline cannot spin the loop.
MIN_RETRY_S = 0.001


class DeadlineTimer:
    """Calls ``fire(now)`` at the armed deadline (loop time, seconds); at most one pending call."""

    def __init__(self, loop: asyncio.AbstractEventLoop, fire: Callable[[float], None]) -> None:
        self._loop = loop
        self._fire = fire
        self._handle: asyncio.TimerHandle | None = None
        self._at: float | None = None
        self._last_fired_at: float | None = None
        self.spins = 0  # times a deadline stayed in the past after firing (counted, then delayed)

    @property
    def armed_at(self) -> float | None:
        return self._at

    def arm(self, at: float | None, *, max_sleep_s: float | None = None) -> None:
        """Arm for ``at`` (None or infinite: disarm). A no-op when already armed for ``at``.

        With ``max_sleep_s`` the timer fires no later than that from now even for a later (or no)
        deadline: a heartbeat for machines that check more in ``on_timer`` than they report. A pending
        earlier heartbeat is kept rather than replaced on every call.
        """
        if at is not None and not math.isfinite(at):
            at = None
        if max_sleep_s is not None:
            now = self._loop.time()
            if at is None or at > now + max_sleep_s:
                if self._at is not None and now < self._at <= now + max_sleep_s and (at is None or self._at < at):
                    return  # the pending heartbeat is soon enough
                at = now + max_sleep_s
        if at is not None and self._last_fired_at is not None and at <= self._last_fired_at:
            # fired for this deadline already and the machine did not move it: retry a little later
            self.spins += 1
            at = self._loop.time() + MIN_RETRY_S
        if at == self._at:
            return
        self.cancel()
        self._at = at
        if at is not None:
            self._handle = self._loop.call_at(at, self._on_time)

    def cancel(self) -> None:
        if self._handle is not None:
            self._handle.cancel()
        self._handle = None
        self._at = None

    def _on_time(self) -> None:
        at = self._at
        self._handle = None
        self._at = None
        assert at is not None
        # asyncio may run a timer up to its clock resolution early: never tell the machine an earlier now
        now = max(self._loop.time(), at)
        self._last_fired_at = at
        try:
            self._fire(now)
        finally:
            self._last_fired_at = None
