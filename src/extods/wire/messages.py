"""The messages the coordinator (sender id 0) and the agents (sender id = area number) exchange.

Plain frozen dataclasses, one per message type; the codec (``extods.wire.codec``) turns them into
datagrams and back, and the protocol state machines produce and consume them. Arrays are 1-D
float64 and read-only, so a message stays what it was when it was built or received. Timestamps are
wall-clock seconds (``time.time()``) on the clock of the endpoint that took them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np


def _frozen_array(value: Any, name: str) -> np.ndarray:
    """A private, read-only, 1-D float64 copy of ``value``."""
    arr = np.array(value, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array, got shape {arr.shape}")
    arr.setflags(write=False)
    return arr


def _same(a: Any, b: Any) -> bool:
    """Field equality for messages: arrays element by element, NaN equal to NaN."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.shape == b.shape
            and bool(np.array_equal(a, b, equal_nan=True))
        )
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return bool(a == b)


class _ArrayMessage:
    """Equality for dataclasses with ndarray fields (the generated ``__eq__`` would fail on arrays)."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_same(getattr(self, f.name), getattr(other, f.name)) for f in fields(self))  # type: ignore[arg-type]

    __hash__ = None  # type: ignore[assignment]  # arrays are mutable in general: not hashable


@dataclass(frozen=True)
class Hello:
    """Agent -> coordinator: start a session. ``area`` equals the sender id; ``nonce`` (16 random
    bytes) is fresh for every registration attempt; ``fresh`` echoes the coordinator's freshness token of
    the last Challenge the agent heard (empty before any: docs/protocol.md section 7); ``padding`` makes the
    datagram at least ``HELLO_MIN_BYTES`` long, so the Challenge it earns is never larger than the Hello."""

    area: int
    nonce: bytes
    agent_version: str
    fresh: bytes = b""
    padding: bytes = b""


@dataclass(frozen=True)
class Challenge:
    """Coordinator -> agent: the answer to a Hello (``nonce_a`` echoed), kept no larger than it; ``fresh`` is
    the coordinator's current freshness token (16 bytes), which the agent's later Hellos echo."""

    nonce_a: bytes
    nonce_c: bytes
    cookie: bytes
    fresh: bytes = bytes(16)


@dataclass(frozen=True)
class Hello2:
    """Agent -> coordinator: the Challenge echoed; proves the agent holds the key and saw the Challenge."""

    nonce_a: bytes
    nonce_c: bytes
    cookie: bytes


@dataclass(frozen=True)
class ConfigChunk:
    """Coordinator -> agent: chunk ``index`` of ``count`` of the area configuration ``config_id``."""

    config_id: int
    index: int
    count: int
    data: bytes


@dataclass(frozen=True)
class ConfigAck:
    """Agent -> coordinator: the chunks of ``config_id`` the agent holds so far, cumulatively: every index
    below ``below``, and the indices in ``selective`` (ascending, above ``below``, at most
    ``MAX_SELECTIVE_ACKS``); ``ready`` once the agent has built its problem from the complete configuration
    and solved it once."""

    config_id: int
    below: int
    selective: tuple[int, ...] = ()
    ready: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "selective", tuple(self.selective))


@dataclass(frozen=True)
class PeriodChunk:
    """Coordinator -> agent: chunk ``index`` of ``count`` of the data of operating period ``period``
    (``extods operate``: the area's new loads and PV availability, docs/protocol.md section 9.4)."""

    period: int
    index: int
    count: int
    data: bytes


@dataclass(frozen=True)
class PeriodAck:
    """Agent -> coordinator: the chunks of period ``period`` the agent holds, as ``ConfigAck`` counts them
    (``below``, ``selective``); ``ready`` once it has applied the period's data to its prepared problem."""

    period: int
    below: int
    selective: tuple[int, ...] = ()
    ready: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "selective", tuple(self.selective))


@dataclass(frozen=True)
class MeasureRequest:
    """Coordinator -> agent: measure the area's loads and PV availability for operating period ``period``
    (starting ``t_start`` Unix seconds, ``period_s`` long): the agent-side measurement hook."""

    period: int
    t_start: float
    period_s: float


@dataclass(frozen=True)
class Measurement:
    """Agent -> coordinator: what the measurement hook gave for ``period``: a msgpack map ``data`` with
    ``load_kw`` / ``load_kvar`` (per load name, per leg) and ``pv_kw_available`` (per PV unit); empty: none."""

    period: int
    data: bytes


@dataclass(frozen=True)
class ClockProbe:
    """Coordinator -> agent: clock probe sent at coordinator time ``t1``."""

    t1: float


@dataclass(frozen=True)
class ClockReply:
    """Agent -> coordinator: ``t1`` echoed, ``t2`` agent time at receipt, ``t3`` agent time at reply."""

    t1: float
    t2: float
    t3: float


@dataclass(frozen=True, eq=False)
class Broadcast(_ArrayMessage):
    """Coordinator -> agent: global values ``tau`` and duals ``lam`` of the area's shared entries.

    ``t1`` is the coordinator's wall clock when it sent the broadcast of ``iteration``. ``rho`` is the
    penalty of each entry for this solve when the coordinator sets it (adaptive or per-quantity rho);
    empty: the configuration's rho applies (and the field is not sent). ``curvature``: the coordinator runs
    ALADIN and asks for the answer's gradient, curvature and active-set digest (docs/protocol.md).
    """

    iteration: int
    tau: np.ndarray
    lam: np.ndarray
    t1: float
    rho: np.ndarray = field(default_factory=lambda: np.zeros(0))
    curvature: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "tau", _frozen_array(self.tau, "tau"))
        object.__setattr__(self, "lam", _frozen_array(self.lam, "lam"))
        object.__setattr__(self, "rho", _frozen_array(self.rho, "rho"))
        if len(self.rho) and len(self.rho) != len(self.tau):
            raise ValueError(f"Broadcast.rho has {len(self.rho)} entries, tau {len(self.tau)}")


#: the radio KPIs a LocalUpdate may carry (``kpi``), in the order of area_iterations.csv's columns: name -> kind
RADIO_KPI_FIELDS: dict[str, type] = {"rsrp_dbm": float, "rsrq_db": float, "sinr_db": float, "rssi_dbm": float,
                                     "rat": str, "cell_id": str}


@dataclass(frozen=True, eq=False)
class LocalUpdate(_ArrayMessage):
    """Agent -> coordinator: the area's local copies ``gamma`` after its solve for ``iteration``.

    ``t2``/``t3`` are agent clock stamps at receipt of the broadcast and at this reply, ``t_lo_s``
    the local optimisation time the agent measured, ``status`` the solver status, ``objective`` the
    area's local objective value, ``pv`` the area's PV setpoints of this solve: p_kw of every PV
    phase, then q_kvar, in the PV-phase order of the area configuration (empty if it has none). ``kpi``: the
    radio KPIs of the agent's modem it last read (``extods-agent --kpi-cmd``), (name, value) pairs.

    ALADIN's answer (only when the broadcast asked for ``curvature``): ``gradient`` of the area's condensed
    objective at gamma (one value per shared entry), ``curvature`` the sensitivity d gamma / d(rho tau - lambda)
    as its packed upper triangle (n (n + 1) / 2 values), ``active_set`` a 64-bit digest of the solve's active
    set (equal digests: the same active set). Empty arrays and 0 otherwise.
    """

    iteration: int
    gamma: np.ndarray
    t2: float
    t3: float
    t_lo_s: float
    status: str
    objective: float
    pv: np.ndarray = field(default_factory=lambda: np.zeros(0))
    kpi: tuple[tuple[str, float | str], ...] = ()  # the agent's latest radio KPIs (RADIO_KPI_FIELDS), optional
    gradient: np.ndarray = field(default_factory=lambda: np.zeros(0))
    curvature: np.ndarray = field(default_factory=lambda: np.zeros(0))
    active_set: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "gamma", _frozen_array(self.gamma, "gamma"))
        object.__setattr__(self, "pv", _frozen_array(self.pv, "pv"))
        object.__setattr__(self, "gradient", _frozen_array(self.gradient, "gradient"))
        object.__setattr__(self, "curvature", _frozen_array(self.curvature, "curvature"))

    @property
    def has_curvature(self) -> bool:
        """The update carries ALADIN's answer (a gradient)."""
        return bool(len(self.gradient))


@dataclass(frozen=True)
class FinalSetpoints:
    """Coordinator -> agent: the result of ``period`` (0 for a single run; the operating period in
    ``extods operate``): ``(pv, phase, p_kw, q_kvar)`` per PV phase of the area. A resend of the same
    period in the same session carries the same ``period``; the next period's has another."""

    converged: bool
    setpoints: tuple[tuple[str, str, float, float], ...]
    period: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "setpoints", tuple(tuple(s) for s in self.setpoints))


@dataclass(frozen=True)
class SetpointsAck:
    """Agent -> coordinator: the number of setpoints the agent received and applied, and the agent's own
    drop counters of the run, ``(reason, count)`` pairs (datagrams its codec refused; may be empty)."""

    count: int
    drops: tuple[tuple[str, int], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "drops", tuple((str(r), int(n)) for r, n in self.drops))


@dataclass(frozen=True)
class Shutdown:
    """Either direction: the run is over (or the sender is leaving); ``reason`` is for the logs, except
    that an agent's reason starting ``SHUTDOWN_INFEASIBLE`` says its area problem has no feasible point."""

    reason: str


@dataclass(frozen=True)
class Fragment:
    """Either direction: piece ``index`` of ``count`` of one session message too large for one datagram
    (docs/protocol.md section 18). ``msg_type`` is the whole message's type; the pieces, in index order,
    are its msgpack body. A message's fragments take consecutive sequence numbers from index 0 on, so
    ``seq - index`` names the message; the header's iteration is the whole message's."""

    msg_type: int
    index: int
    count: int
    data: bytes


# the start of an agent's Shutdown reason when its area problem has no feasible point (the rest: why)
SHUTDOWN_INFEASIBLE = "infeasible:"


Message = (
    Hello
    | Challenge
    | Hello2
    | ConfigChunk
    | ConfigAck
    | ClockProbe
    | ClockReply
    | Broadcast
    | LocalUpdate
    | FinalSetpoints
    | SetpointsAck
    | Shutdown
    | PeriodChunk
    | PeriodAck
    | MeasureRequest
    | Measurement
    | Fragment
)
"""Any message of the protocol."""
