"""Clock offset and delay estimation from the four stamps of every coordinator/agent exchange."""

from extods.clock.offset import CLOCK_SOURCES, ClockSample, OffsetEstimator, one_way_split, rtt_s

__all__ = ["CLOCK_SOURCES", "ClockSample", "OffsetEstimator", "one_way_split", "rtt_s"]
