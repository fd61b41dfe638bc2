"""Period transfer, the continuous-operation component: each period's data to every area, and measurements.

The twin of ``ConfigTransfer`` for an open session (docs/protocol.md section 9.4): a period's
PeriodData payload per area goes out in PeriodChunks (at most ``chunk_window`` in flight, unacked ones
resent every ``chunk_retransmit_s``, the last one as a prompt every ``ready_prompt_s`` while the agent
has not applied them); a ``PeriodAck`` with ``ready`` makes the area ready for the period. A new
session of an area (a restarted agent) makes it not ready again: it is sent the period once it is
configured again (``restart``). ``MeasurementRequests`` asks the agents for their measurements of a
period (MeasureRequest, resent to the silent ones) and keeps their answers.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from extods.protocol.chunk_sender import ChunkSender
from extods.protocol.events import Action, Send
from extods.protocol.settings import CoordinatorSettings
from extods.wire.chunks import split_payload
from extods.wire.messages import Measurement, MeasureRequest, PeriodAck, PeriodChunk


@dataclass
class AreaPeriod:
    """One area's chunks of the current period."""

    area: int
    sender: ChunkSender[PeriodChunk] = field(default_factory=lambda: ChunkSender([]))
    last_send: float = -np.inf
    ready: bool = False


class PeriodTransfer:
    """The current period's data for every area (``begin``), acked and resent until each area applied it."""

    def __init__(self, areas: Iterable[int], settings: CoordinatorSettings, *,
                 counters: collections.Counter[str], configured: Callable[[int], bool]) -> None:
        self.settings = settings
        self.counters = counters
        self._configured = configured
        self.period = -1
        self.payloads: dict[int, bytes] = {}
        self.areas: dict[int, AreaPeriod] = {a: AreaPeriod(a) for a in areas}

    def begin(self, now: float, period: int, payloads: Mapping[int, bytes]) -> list[Action]:
        """Period ``period``'s data: chunks to every configured area (the others get it once configured)."""
        self.period = period
        self.payloads = dict(payloads)
        out: list[Action] = []
        for a in self.areas:
            self.areas[a] = self._fresh(a)
            if self._configured(a):
                out += self._send(now, self.areas[a])
        return out

    def _fresh(self, area: int) -> AreaPeriod:
        chunks = [PeriodChunk(period=self.period, index=c.index, count=c.count, data=c.data)
                  for c in split_payload(self.payloads[area], config_id=self.period)]
        return AreaPeriod(area, sender=ChunkSender(chunks))

    def restart(self, now: float, area: int) -> list[Action]:
        """The area (re-)configured in a new session: the current period's data from the start."""
        if self.period < 0 or area not in self.payloads:
            return []
        self.areas[area] = self._fresh(area)
        return self._send(now, self.areas[area])

    def forget(self, area: int) -> None:
        """A new session of the area: whatever the old one applied is gone."""
        p = self.areas[area]
        p.ready = False
        p.sender = ChunkSender(p.sender.chunks)

    def ready(self, area: int) -> bool:
        return self.areas[area].ready

    def missing(self) -> tuple[int, ...]:
        return tuple(sorted(a for a, p in self.areas.items() if not p.ready))

    def on_ack(self, now: float, area: int, msg: PeriodAck) -> tuple[list[Action], bool]:
        """The actions, and whether the area became ready for the period with this ack."""
        p = self.areas[area]
        if msg.period != self.period or not p.sender.count:
            self.counters["stale_period_ack"] += 1
            return [], False
        p.sender.on_ack(msg.below, msg.selective)
        if not p.sender.complete:
            return self._send(now, p, fresh_only=True), False
        if msg.ready and not p.ready:
            p.ready = True
            return [], True
        return [], False

    def resend_due(self, now: float) -> list[Action]:
        out: list[Action] = []
        for p in self.areas.values():
            if p.sender.count and not p.ready and self._configured(p.area) and now >= p.last_send + self._gap(p):
                out += self._send(now, p)
        return out

    def due_times(self) -> list[float]:
        return [p.last_send + self._gap(p) for p in self.areas.values()
                if p.sender.count and not p.ready and self._configured(p.area)]

    def _gap(self, p: AreaPeriod) -> float:
        return self.settings.chunk_retransmit_s if not p.sender.complete else self.settings.ready_prompt_s

    def _send(self, now: float, p: AreaPeriod, *, fresh_only: bool = False) -> list[Action]:
        p.last_send = now
        if p.sender.complete:  # all acked, not applied yet: the last chunk as a prompt
            return [Send(p.area, p.sender.chunks[-1])]
        window = self.settings.chunk_window
        batch = p.sender.fresh(window) if fresh_only else p.sender.unacked(window)
        return [Send(p.area, c) for c in batch]


class MeasurementRequests:
    """One period's MeasureRequest to every configured area and their Measurements (``answers``)."""

    def __init__(self, settings: CoordinatorSettings, *, counters: collections.Counter[str],
                 configured: Callable[[int], bool], areas: Iterable[int]) -> None:
        self.settings = settings
        self.counters = counters
        self._configured = configured
        self.area_ids = tuple(areas)
        self.request: MeasureRequest | None = None
        self.deadline = np.inf
        self.next_send = np.inf
        self.answers: dict[int, dict[int, bytes]] = {}  # the latest request's period -> area -> data

    def begin(self, now: float, period: int, t_start: float, period_s: float, timeout_s: float) -> list[Action]:
        self.request = MeasureRequest(period=period, t_start=float(t_start), period_s=float(period_s))
        self.deadline = now + float(timeout_s)
        self.answers = {period: {}}  # only the latest period's: a long --serve must not keep every day's answers
        return self.send(now)

    def send(self, now: float) -> list[Action]:
        assert self.request is not None
        self.next_send = now + self.settings.chunk_retransmit_s
        got = self.answers[self.request.period]
        return [Send(a, self.request) for a in self.area_ids if self._configured(a) and a not in got]

    def on_measurement(self, area: int, msg: Measurement) -> bool:
        """Keep an answer; True when every configured area has answered."""
        if self.request is None or msg.period != self.request.period:
            self.counters["stale_measurement"] += 1
            return False
        got = self.answers[msg.period]
        got[area] = msg.data
        return all(a in got for a in self.area_ids if self._configured(a))

    def end(self) -> None:
        if self.request is not None:
            missing = [a for a in self.area_ids if a not in self.answers.get(self.request.period, {})]
            self.counters["measurements_missing"] += len(missing)
        self.request = None
        self.deadline = self.next_send = np.inf
