"""NTP-style clock offset and path delay from the four stamps of one request/reply exchange.

Stamps (each in seconds, on the clock of whoever takes it):

- ``t1``: coordinator sends the broadcast (coordinator clock),
- ``t2``: agent receives it (agent clock),
- ``t3``: agent sends its reply (agent clock),
- ``t4``: coordinator receives the reply (coordinator clock).

With ``theta`` the agent clock minus the coordinator clock:

- offset sample ``theta = ((t2 - t1) + (t3 - t4)) / 2``; exact when the downlink and uplink delays are
  equal, wrong by ``(dD - dU) / 2`` otherwise, so the lowest-delay samples (whose asymmetry is
  bounded by their small delay) are the trustworthy ones;
- delay sample ``delta = (t4 - t1) - (t3 - t2)``: the round trip without the agent's own time, which
  needs no clock synchronisation (it is the paper's RTT).

:class:`OffsetEstimator` keeps the last ``window`` accepted samples and reports the offset of the one
with the smallest delay (the core of NTP's clock filter, without its dispersion and jitter terms).
Since every iteration yields a sample, the estimate follows a drifting or stepped agent clock: a
change is fully visible once ``window`` samples have been taken after it.

What two-way stamps can tell: the RTT exactly, the offset only up to the path asymmetry. A path of
``dD`` down and ``dU`` up and a clock offset ``theta`` give the same four stamps as a symmetric path
and the offset ``theta + (dD - dU) / 2``: no estimator can tell the two apart (NTP's own limit). The
true offset lies within :attr:`OffsetEstimator.bound_s` (half the chosen sample's delay) of the
estimate, and so does the error of each of ``dD`` and ``dU`` split with it (in opposite directions:
their sum is the exact RTT). Where the clocks are disciplined by an outside reference (GPS/PPS, PTP,
a cellular network's time), ``CLOCK_SOURCES``' ``"system"`` trusts them instead: the offset is taken
as 0 and ``dD``, ``dU`` are read one way (:func:`one_way_split`), as exact as the clocks agree.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

__all__ = ["CLOCK_SOURCES", "ClockSample", "OffsetEstimator", "one_way_split", "rtt_s"]

CLOCK_SOURCES = ("estimated", "system")  # the ``[clock] source`` values: the NTP-style filter, or trusted clocks


def one_way_split(t1: float, t2: float, t3: float, t4: float) -> tuple[float, float]:
    """(dD, dU) = (t2 - t1, t4 - t3) seconds: the one-way delays read off two clocks trusted to agree."""
    return t2 - t1, t4 - t3


def rtt_s(t1: float, t2: float, t3: float, t4: float) -> float:
    """Round-trip time without the agent's processing time: ``(t4 - t1) - (t3 - t2)``, seconds."""
    return (t4 - t1) - (t3 - t2)


@dataclass(frozen=True, slots=True)
class ClockSample:
    """One accepted exchange: its offset sample, its delay sample and the coordinator's receive stamp."""

    offset_s: float
    delay_s: float
    t4: float


class OffsetEstimator:
    """Minimum-delay clock filter over the last ``window`` accepted exchanges with one agent.

    A sample is rejected (not kept, counted in :attr:`rejected`, :meth:`add` returns ``None``) when a
    stamp is not finite, when the agent replied before it received (``t3 < t2``), or when its delay is
    negative (a clock stepped mid-exchange or stamps were mixed up). Among equal delays the most recent
    sample wins, so a stepped clock is picked up as early as possible.
    """

    def __init__(self, window: int = 8) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"OffsetEstimator: window must be an integer >= 1, got {window!r}")
        self.window: int = window
        self.accepted: int = 0
        self.rejected: int = 0
        self._samples: deque[ClockSample] = deque(maxlen=window)
        self._best: ClockSample | None = None

    def add(self, t1: float, t2: float, t3: float, t4: float) -> ClockSample | None:
        """Take one exchange; return its sample, or ``None`` when it is rejected (see the class doc)."""
        stamps = (t1, t2, t3, t4)
        if not all(math.isfinite(t) for t in stamps) or t3 < t2:
            self.rejected += 1
            return None
        delay_s = rtt_s(*stamps)
        if delay_s < 0.0:
            self.rejected += 1
            return None
        sample = ClockSample(offset_s=((t2 - t1) + (t3 - t4)) / 2.0, delay_s=delay_s, t4=t4)
        self._samples.append(sample)
        self.accepted += 1
        best = self._samples[-1]
        for s in self._samples:  # window is small: a scan is simpler than a monotonic queue
            if s.delay_s < best.delay_s:
                best = s
        self._best = best
        return sample

    @property
    def offset_s(self) -> float | None:
        """Current estimate of agent clock minus coordinator clock, seconds; ``None`` before any sample."""
        return None if self._best is None else self._best.offset_s

    @property
    def delay_s(self) -> float | None:
        """Round-trip delay of the sample the estimate comes from, seconds; ``None`` before any sample."""
        return None if self._best is None else self._best.delay_s

    @property
    def bound_s(self) -> float | None:
        """How far the true offset may be from :attr:`offset_s`: half the chosen sample's delay, seconds.

        Whatever the path asymmetry (as long as no one-way delay is negative); ``None`` before any sample.
        """
        return None if self._best is None else self._best.delay_s / 2.0

    @property
    def samples(self) -> tuple[ClockSample, ...]:
        """The accepted samples currently in the window, oldest first."""
        return tuple(self._samples)

    def split(self, t1: float, t2: float, t3: float, t4: float) -> tuple[float | None, float | None]:
        """Split one exchange's RTT into (downlink dD, uplink dU) seconds with the current offset.

        ``dD = (t2 - theta) - t1`` and ``dU = t4 - (t3 - theta)``, so ``dD + dU`` is the RTT. Returns
        ``(None, None)`` before any estimate exists (that maps directly onto ``DelaySample.dd_s/du_s``).
        The split does not add the exchange to the filter; call :meth:`add` first to include it.
        """
        theta = self.offset_s
        if theta is None:
            return None, None
        # pairwise differences first: stamps may be epoch seconds, and subtracting them before adding
        # theta keeps the rounding at the scale of the delays
        return (t2 - t1) - theta, (t4 - t3) + theta
