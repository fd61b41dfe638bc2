"""One direction of one area's radio link: loss, duplication, reordering, delay, and time-varying schedules.

A :class:`LinkModel` answers one question per datagram: *when do copies of it arrive?*
:meth:`LinkModel.transmit` returns the delays of the delivered copies (``[]`` lost, ``[d]`` normal,
``[d1, d2]`` duplicated). It is pure: time is passed in, randomness comes from the caller's
generator, and each call consumes the same amount of randomness whatever happens to the datagram, so
the k-th datagram on a link meets the same draws under two impairments that differ only in a
probability (common random numbers for policy comparisons).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

from extods.impairment.distributions import Constant, Distribution

__all__ = [
    "DIRECTIONS",
    "AreaSettings",
    "BurstyLoss",
    "Direction",
    "LinkModel",
    "LinkStats",
    "LossModel",
    "NoLoss",
    "RandomLoss",
    "Schedule",
]

Direction = Literal["downlink", "uplink"]
DIRECTIONS: tuple[Direction, Direction] = ("downlink", "uplink")

# Window edges are compared with this slack so that 0.6 s is the start of a 0.3 s period although
# 0.6 % 0.3 == 0.29999999999999993 in binary floating point.
_EDGE_EPS_S = 1e-9


def _check_p(name: str, value: float) -> None:
    if not (0.0 <= value <= 1.0):
        raise ValueError(f"{name} must be in [0, 1] (value {value!r})")


@dataclass(frozen=True, slots=True)
class NoLoss:
    """Every datagram gets through."""

    kind: str = field(default="none", init=False)

    @property
    def loss_rate(self) -> float:
        return 0.0

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "loss_rate": 0.0}


@dataclass(frozen=True, slots=True)
class RandomLoss:
    """Each datagram is lost independently with probability ``p``."""

    p: float
    kind: str = field(default="random", init=False)

    def __post_init__(self) -> None:
        _check_p("loss.p", self.p)

    @property
    def loss_rate(self) -> float:
        return self.p

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "p": self.p, "loss_rate": self.p}


@dataclass(frozen=True, slots=True)
class BurstyLoss:
    """Gilbert-Elliott loss: a two-state Markov chain stepped once per datagram.

    Before each datagram the chain moves good -> bad with ``p_enter`` and bad -> good with ``p_exit``;
    then the datagram is lost with ``p_loss_bad`` in the bad state, ``p_loss_good`` in the good one.
    The chain starts good. Long-run loss rate: pi_bad * p_loss_bad + (1 - pi_bad) * p_loss_good with
    pi_bad = p_enter / (p_enter + p_exit); mean burst (bad-state) length 1 / p_exit datagrams.
    """

    p_enter: float
    p_exit: float
    p_loss_bad: float = 1.0
    p_loss_good: float = 0.0
    kind: str = field(default="bursty", init=False)

    def __post_init__(self) -> None:
        for name in ("p_enter", "p_exit", "p_loss_bad", "p_loss_good"):
            _check_p(f"loss.{name}", getattr(self, name))
        if self.p_exit == 0:
            raise ValueError("loss.p_exit must be > 0 (value 0.0)")

    @property
    def pi_bad(self) -> float:
        """Stationary probability of the bad state."""
        return self.p_enter / (self.p_enter + self.p_exit)

    @property
    def loss_rate(self) -> float:
        """Stationary fraction of datagrams lost."""
        return self.pi_bad * self.p_loss_bad + (1.0 - self.pi_bad) * self.p_loss_good

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "p_enter": self.p_enter, "p_exit": self.p_exit, "p_loss_bad": self.p_loss_bad,
                "p_loss_good": self.p_loss_good, "loss_rate": self.loss_rate}


LossModel = NoLoss | RandomLoss | BurstyLoss


@dataclass(frozen=True, slots=True)
class Schedule:
    """A time window that degrades some links on top of their own model (the paper's cover cycle).

    Active while ``now_s >= start_s`` and ``(now_s - start_s) mod period_s < duration_s``; without a
    period it is one window ``[start_s, start_s + duration_s)``. While active, a delivered copy's delay
    is ``sample * delay_scale + extra_delay_s`` and the datagram is additionally lost with ``loss_p``.
    ``areas`` / ``links`` of ``None`` mean every area / both directions.
    """

    duration_s: float
    period_s: float | None = None
    start_s: float = 0.0
    delay_scale: float = 1.0
    extra_delay_s: float = 0.0
    loss_p: float = 0.0
    areas: frozenset[int] | None = None
    links: frozenset[Direction] | None = None
    name: str | None = None

    def __post_init__(self) -> None:
        if not math.isfinite(self.duration_s) or self.duration_s <= 0:
            raise ValueError(f"schedule.duration_s must be > 0 (value {self.duration_s!r})")
        if self.period_s is not None and not (math.isfinite(self.period_s) and self.period_s >= self.duration_s):
            raise ValueError(f"schedule.period_s must be >= duration_s={self.duration_s} (value {self.period_s!r})")
        if not math.isfinite(self.start_s) or self.start_s < 0:
            raise ValueError(f"schedule.start_s must be >= 0 (value {self.start_s!r})")
        if not math.isfinite(self.delay_scale) or self.delay_scale <= 0:
            raise ValueError(f"schedule.delay_scale must be > 0 (value {self.delay_scale!r})")
        if not math.isfinite(self.extra_delay_s) or self.extra_delay_s < 0:
            raise ValueError(f"schedule.extra_delay_s must be >= 0 (value {self.extra_delay_s!r})")
        _check_p("schedule.loss_p", self.loss_p)

    def applies_to(self, area: int, direction: Direction) -> bool:
        """Whether this schedule covers the link at all (ignoring time)."""
        return (self.areas is None or area in self.areas) and (self.links is None or direction in self.links)

    def is_active(self, now_s: float) -> bool:
        """Whether ``now_s`` (seconds since the run started) falls inside one of the windows."""
        since = now_s - self.start_s
        if since < -_EDGE_EPS_S:
            return False
        if self.period_s is None:
            return since < self.duration_s - _EDGE_EPS_S
        phase = math.fmod(max(since, 0.0), self.period_s)
        if phase > self.period_s - _EDGE_EPS_S:
            phase = 0.0  # on the edge of the next period
        return phase < self.duration_s - _EDGE_EPS_S

    def scaled(self, rtt_scale: float) -> Schedule:
        """The same window with its added delay scaled like the link delays."""
        return replace(self, extra_delay_s=self.extra_delay_s * rtt_scale)

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "start_s": self.start_s,
            "period_s": self.period_s,
            "duration_s": self.duration_s,
            "delay_scale": self.delay_scale,
            "extra_delay_s": self.extra_delay_s,
            "loss_p": self.loss_p,
            "areas": None if self.areas is None else sorted(self.areas),
            "links": None if self.links is None else [d for d in DIRECTIONS if d in self.links],
        }


@dataclass(frozen=True, slots=True)
class AreaSettings:
    """Everything the impairment says about one area (defaults with the area's overrides applied)."""

    downlink: Distribution = field(default_factory=Constant)
    uplink: Distribution = field(default_factory=Constant)
    loss: LossModel = field(default_factory=NoLoss)
    duplicate_p: float = 0.0
    reorder_p: float = 0.0
    reorder_extra_s: float = 0.0
    compute: Distribution | None = None
    clock_offset_s: float = 0.0

    def __post_init__(self) -> None:
        _check_p("duplicate_p", self.duplicate_p)
        _check_p("reorder.p", self.reorder_p)
        if not math.isfinite(self.reorder_extra_s) or self.reorder_extra_s < 0:
            raise ValueError(f"reorder.extra_s must be >= 0 (value {self.reorder_extra_s!r})")
        if not math.isfinite(self.clock_offset_s):
            raise ValueError(f"clock_offset_s must be finite (value {self.clock_offset_s!r})")

    def delay(self, direction: Direction) -> Distribution:
        return self.downlink if direction == "downlink" else self.uplink

    def mean_delay_s(self, direction: Direction) -> float:
        """Mean delay of a delivered copy without schedules, reordering hold-back included."""
        return self.delay(direction).mean_s + self.reorder_p * self.reorder_extra_s


@dataclass(slots=True)
class LinkStats:
    """Counters of what a link did (datagrams offered, lost, duplicated, copies held back)."""

    sent: int = 0
    lost: int = 0
    duplicated: int = 0
    reordered: int = 0
    degraded: int = 0  # datagrams sent while at least one schedule was active

    def as_dict(self) -> dict[str, int]:
        return {"sent": self.sent, "lost": self.lost, "duplicated": self.duplicated, "reordered": self.reordered,
                "degraded": self.degraded}


class LinkModel:
    """One direction of one area's link, with its own Gilbert-Elliott state and counters."""

    __slots__ = ("_bad", "area", "delay", "direction", "duplicate_p", "loss", "reorder_extra_s", "reorder_p",
                 "schedules", "stats")

    def __init__(
        self, area: int, direction: Direction, settings: AreaSettings, schedules: tuple[Schedule, ...]
    ) -> None:
        self.area = area
        self.direction: Direction = direction
        self.delay: Distribution = settings.delay(direction)
        self.loss: LossModel = settings.loss
        self.duplicate_p = settings.duplicate_p
        self.reorder_p = settings.reorder_p
        self.reorder_extra_s = settings.reorder_extra_s
        self.schedules: tuple[Schedule, ...] = tuple(s for s in schedules if s.applies_to(area, direction))
        self.stats = LinkStats()
        self._bad = False

    @property
    def in_bad_state(self) -> bool:
        """Whether the Gilbert-Elliott chain is in its bad (bursty loss) state."""
        return self._bad

    @property
    def mean_delay_s(self) -> float:
        """Mean delay of a delivered copy, schedules ignored."""
        return self.delay.mean_s + self.reorder_p * self.reorder_extra_s

    def active_schedules(self, now_s: float) -> list[Schedule]:
        return [s for s in self.schedules if s.is_active(now_s)]

    def reset(self) -> None:
        """Back to the good state with zeroed counters (a fresh run on the same link)."""
        self._bad = False
        self.stats = LinkStats()

    def transmit(self, now_s: float, rng: np.random.Generator, iteration: int | None = None) -> list[float]:
        """Delays (seconds after ``now_s``) of the copies of a datagram sent at ``now_s`` that arrive.

        ``iteration``: the iteration a broadcast or update belongs to (None for any other datagram); a
        modelled link does not use it, a recorded one (``impairment/trace.py`` ``TraceLink``) replays it.

        Order of events: the loss chain steps, the datagram is lost by the link's loss model or by an
        active schedule's ``loss_p``; a survivor is duplicated with ``duplicate_p``; every delivered copy
        gets its own delay draw, scaled and shifted by active schedules, plus ``reorder.extra_s`` with
        probability ``reorder.p`` (held back, so a later datagram can overtake it).
        """
        u_state, u_loss, u_sched, u_dup, u_re1, u_re2 = rng.random(6)
        raw = (self.delay.sample(rng), self.delay.sample(rng))
        self.stats.sent += 1

        loss = self.loss
        if isinstance(loss, BurstyLoss):
            self._bad = (u_state >= loss.p_exit) if self._bad else (u_state < loss.p_enter)
            p_loss = loss.p_loss_bad if self._bad else loss.p_loss_good
        elif isinstance(loss, RandomLoss):
            p_loss = loss.p
        else:
            p_loss = 0.0

        scale, extra, keep = 1.0, 0.0, 1.0
        if self.schedules:
            active = self.active_schedules(now_s)
            if active:
                self.stats.degraded += 1
            for s in active:
                scale *= s.delay_scale
                extra += s.extra_delay_s
                keep *= 1.0 - s.loss_p

        if u_loss < p_loss or u_sched >= keep:
            self.stats.lost += 1
            return []
        copies = 2 if u_dup < self.duplicate_p else 1
        if copies == 2:
            self.stats.duplicated += 1
        out: list[float] = []
        for i, u_re in enumerate((u_re1, u_re2)[:copies]):
            d = raw[i] * scale + extra
            if u_re < self.reorder_p:
                d += self.reorder_extra_s
                self.stats.reordered += 1
            out.append(float(d))
        return out
