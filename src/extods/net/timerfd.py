"""A precise one-shot timer on the event loop: Linux's ``timerfd`` (through ctypes; ``os.timerfd_create``
is Python 3.13's), which the loop watches like a socket; and a short scheduler slice for the loop's thread.

asyncio wakes its timers from ``epoll_wait``, whose timeout counts whole milliseconds (rounded up), so a
``loop.call_at`` callback runs up to a millisecond after its time. A timerfd is armed to the nanosecond
on CLOCK_MONOTONIC (``time.monotonic()``'s clock) and becomes readable when it expires: the loop wakes
then, within the kernel's timer slack (50 us by default). ``PreciseTimer.create`` returns None where
there is no timerfd (not Linux, no libc), and the caller falls back to the loop's timers.

A timer that fires on time is of little use if the thread it wakes waits for a CPU: on a host with more
runnable processes than cores, the agent a released datagram wakes runs first and the sender waits up to
a scheduler slice (about 3 ms) before it releases the next. ``request_short_slice`` asks Linux's EEVDF
scheduler (6.6 and later) for a short slice for the calling thread (``sched_setattr`` with
``sched_runtime``, SCHED_OTHER, its nice value unchanged: no privilege, no larger share of the CPU): a thread
with a short slice runs soon after it wakes and gives the CPU back as soon. The adapters ask for it for
their event loop's thread only (never the solver's), since that thread sleeps most of the time and must
answer at once when it wakes. Elsewhere it is a no-op.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import math
import os
import platform
import struct
import sys
from collections.abc import Callable

CLOCK_MONOTONIC = 1
TFD_TIMER_ABSTIME = 1
TFD_NONBLOCK = 0o4000
TFD_CLOEXEC = 0o2000000


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        libc.timerfd_create.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.timerfd_settime.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Itimerspec),
                                         ctypes.POINTER(_Itimerspec)]
        return libc
    except (OSError, AttributeError):
        return None


class PreciseTimer:
    """Calls ``fire()`` on the loop when ``time.monotonic()`` reaches the armed time (one pending time)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, libc: ctypes.CDLL, fd: int, fire: Callable[[], None]) -> None:
        self._loop = loop
        self._libc = libc
        self._fd = fd
        self._fire = fire
        self._spec = _Itimerspec()
        loop.add_reader(fd, self._expired)

    @classmethod
    def create(cls, loop: asyncio.AbstractEventLoop, fire: Callable[[], None]) -> PreciseTimer | None:
        """A timer on ``loop``, or None where the host has no timerfd."""
        libc = _libc()
        if libc is None:
            return None
        fd = libc.timerfd_create(CLOCK_MONOTONIC, TFD_NONBLOCK | TFD_CLOEXEC)
        if fd < 0:
            return None
        try:
            return cls(loop, libc, fd, fire)
        except (OSError, RuntimeError, NotImplementedError):  # a loop that cannot watch it
            os.close(fd)
            return None

    def arm(self, at_s: float) -> None:
        """Fire at ``at_s`` (``time.monotonic()`` seconds; a time past fires at once)."""
        at_s = max(at_s, 1e-9)  # an all-zero time would disarm
        sec = math.floor(at_s)
        self._spec.it_value.tv_sec = sec
        self._spec.it_value.tv_nsec = min(999_999_999, int((at_s - sec) * 1e9))
        if self._libc.timerfd_settime(self._fd, TFD_TIMER_ABSTIME, ctypes.byref(self._spec), None) != 0:
            err = ctypes.get_errno()
            raise OSError(err, os.strerror(err))

    def disarm(self) -> None:
        self._spec.it_value.tv_sec = 0
        self._spec.it_value.tv_nsec = 0
        self._libc.timerfd_settime(self._fd, 0, ctypes.byref(self._spec), None)

    def _expired(self) -> None:
        try:
            os.read(self._fd, 8)
        except (BlockingIOError, InterruptedError):  # re-armed after it expired: not due yet
            return
        self._fire()

    def close(self) -> None:
        if self._fd >= 0:
            self._loop.remove_reader(self._fd)
            os.close(self._fd)
            self._fd = -1


_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274, "arm64": 274, "riscv64": 274, "armv7l": 380, "armv6l": 380}
_SCHED_ATTR = struct.Struct("=IIQiIQQQII")  # size, policy, flags, nice, priority, runtime, deadline, period, util
SHORT_SLICE_S = 0.0001  # the shortest slice EEVDF accepts (0.1 ms)


def default_slice() -> None:
    """The kernel's default slice for the calling thread (a worker thread started from a loop thread that
    asked for a short one: a solver has no use for it)."""
    request_short_slice(0.0)


def request_short_slice(slice_s: float = SHORT_SLICE_S) -> bool:
    """Ask for a ``slice_s`` scheduler slice for the calling thread (Linux EEVDF; threads it starts later
    inherit it); 0: the kernel's default slice again. False where not granted. ``EXTODS_SHORT_SLICE=0``
    turns the request off (to measure without it)."""
    number = _SCHED_SETATTR.get(platform.machine())
    if (slice_s and os.environ.get("EXTODS_SHORT_SLICE", "1") == "0") or number is None:
        return False
    libc = _libc()
    if libc is None:
        return False
    try:
        nice = os.getpriority(os.PRIO_PROCESS, 0)
        attr = ctypes.create_string_buffer(
            _SCHED_ATTR.pack(_SCHED_ATTR.size, 0, 0, nice, 0, int(slice_s * 1e9), 0, 0, 0, 0), _SCHED_ATTR.size)
        return int(libc.syscall(number, 0, attr, 0)) == 0
    except (OSError, AttributeError, struct.error):
        return False
