"""Clock offset and delay estimation from the four stamps of every coordinator/agent exchange."""

from extods.clock.offset import ClockSample, OffsetEstimator, rtt_s

__all__ = ["ClockSample", "OffsetEstimator", "rtt_s"]
