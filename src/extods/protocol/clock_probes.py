"""Clock probes, the coordinator's second component: the per-agent clock offset before iteration 0.

Once an area is configured it gets ``probes`` ClockProbes, ``probe_interval_s`` apart; each ClockReply
feeds the area's NTP-style ``OffsetEstimator`` (the iteration window keeps feeding it with the
updates' stamps and splits each RTT into dD and dU with it). Iterations may begin once every area is
configured, has had all its probes and answered at least one; an area none of whose probes was
answered within ``probe_timeout_s`` of the last one sent is probed again.

``split`` turns one exchange's stamps into (dD, dU) as the settings' ``clock_source`` says: with the
area's offset estimate (``"estimated"``: right only up to the path asymmetry, see ``extods.clock``), or
one way (``"system"``: the clocks are trusted). The estimate is kept either way: its bound is reported.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from extods.clock.offset import CLOCK_SOURCES, OffsetEstimator, one_way_split
from extods.protocol.events import Action, Send
from extods.protocol.settings import CoordinatorSettings
from extods.wire.messages import ClockProbe, ClockReply


@dataclass
class AreaProbes:
    """One area's probes and its clock offset estimate."""

    area: int
    sent: int = 0
    answered: int = 0
    next_probe: float = np.inf
    offset: OffsetEstimator = field(default_factory=lambda: OffsetEstimator(window=16))


class ClockProbes:
    """Probes configured areas; ``configured`` says which areas are (the configuration transfer's answer)."""

    def __init__(self, areas: Iterable[int], settings: CoordinatorSettings, *,
                 configured: Callable[[int], bool], wall: Callable[[float], float]) -> None:
        if settings.clock_source not in CLOCK_SOURCES:
            raise ValueError(f"clock source {settings.clock_source!r}: expected one of {', '.join(CLOCK_SOURCES)}")
        self.settings = settings
        self._configured = configured
        self._wall = wall  # the driver's monotonic now -> wall stamp
        self.areas: dict[int, AreaProbes] = {a: AreaProbes(area=a) for a in areas}

    def offset(self, area: int) -> OffsetEstimator:
        return self.areas[area].offset

    def offset_bound_s(self, area: int) -> float | None:
        """How far the area's true clock offset may be from its estimate (and dD, dU split with it), seconds."""
        return self.areas[area].offset.bound_s

    def split(self, area: int, t1: float, t2: float, t3: float, t4: float) -> tuple[float | None, float | None]:
        """(dD, dU) of one exchange of ``area`` by the clock source; (None, None) while nothing can split it."""
        if self.settings.clock_source == "system":
            return one_way_split(t1, t2, t3, t4)
        return self.areas[area].offset.split(t1, t2, t3, t4)

    def reset(self, area: int) -> None:
        """A new session of the area: its probes start over (the estimate is kept)."""
        p = self.areas[area]
        p.sent = p.answered = 0

    def arm(self, now: float, area: int) -> None:
        """The area became configured: its first probe is due now."""
        self.areas[area].next_probe = now

    def probe(self, now: float) -> list[Action]:
        """The probes due at ``now``."""
        out: list[Action] = []
        for p in self.areas.values():
            if self._configured(p.area) and p.sent < self.settings.probes and now >= p.next_probe:
                p.sent += 1
                p.next_probe = now + self.settings.probe_interval_s
                out.append(Send(p.area, ClockProbe(t1=self._wall(now)), stamp=self._stamp_probe))
        return out

    def _stamp_probe(self, now: float) -> ClockProbe:
        """A probe's t1 is its send (the reply echoes it, so nothing is kept here)."""
        return ClockProbe(t1=self._wall(now))

    def on_reply(self, now: float, area: int, msg: ClockReply) -> None:
        p = self.areas[area]
        p.offset.add(msg.t1, msg.t2, msg.t3, self._wall(now))
        p.answered += 1

    def all_sent(self) -> bool:
        return all(self._configured(p.area) and p.sent >= self.settings.probes for p in self.areas.values())

    def all_answered(self) -> bool:
        return all(p.answered >= 1 for p in self.areas.values())

    def complete(self) -> bool:
        """Every area configured, probed ``probes`` times and answered at least once: iterations may begin."""
        probes = self.settings.probes
        return all(self._configured(p.area) and p.sent >= probes and p.answered >= 1 for p in self.areas.values())

    def retry_at(self) -> float:
        return max(p.next_probe for p in self.areas.values()) + self.settings.probe_timeout_s

    def retry_unanswered(self, now: float) -> list[Action]:
        """Every probe of some area was lost: probe those areas again."""
        for p in self.areas.values():
            if p.answered == 0:
                p.sent = 0
        return self.probe(now)

    def due_times(self) -> list[float]:
        """When the next probe (or the retry of an unanswered area) is due."""
        times = [p.next_probe for p in self.areas.values()
                 if self._configured(p.area) and p.sent < self.settings.probes]
        if self.all_sent() and not all(p.answered for p in self.areas.values()):
            times.append(self.retry_at())  # every probe of some area was lost: probe it again then
        return times
