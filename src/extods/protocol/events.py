"""What the sans-IO state machines hand back to whoever drives them (asyncio adapter or simulator).

The machines never touch sockets, clocks or solvers. Every call takes ``now`` (seconds on the
driver's monotonic clock) and returns a list of actions; ``next_deadline()`` says when the machine
next wants ``on_timer(now)``. Records are appended as the run goes, for the results writer to drain.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING

import numpy as np

from extods.wire.messages import Message

if TYPE_CHECKING:
    from extods.protocol.operation import PeriodOutcome
    from extods.protocol.recorder import RunOutcome


@dataclass(frozen=True)
class Send:
    """Send ``message`` to peer ``to`` (0 = coordinator, N = agent of area N).

    ``stamp``: the message carries its own send time (a Broadcast's or ClockProbe's t1, a LocalUpdate's or
    ClockReply's t3). The driver calls ``stamp(now)`` with its clock right before it encodes the datagram and
    hands it to the socket (or to the delay line standing in for the network) and sends what it returns; the
    machine keeps that stamp for its delay measurements (``outgoing``). ``message`` is the same message
    stamped with the machine's ``now``: what was sent if the driver never got to the send.
    """

    to: int
    message: Message
    iteration: int = 0
    stamp: Callable[[float], Message] | None = None


def outgoing(send: Send, now: float) -> Message:
    """What a driver sends for ``send`` at ``now`` (its monotonic clock): the message stamped now if it asks."""
    return send.message if send.stamp is None else send.stamp(now)


@dataclass(frozen=True)
class Reply:
    """Coordinator: send ``message`` (a handshake answer) to the source address ``addr`` of a datagram
    from area ``to``, not to the area's session address (a Challenge goes where the Hello came from)."""

    to: int
    addr: object
    message: Message


@dataclass(frozen=True)
class OpenSession:
    """Install the session of these handshake nonces with ``peer`` in the codec, before the next sends.

    On the coordinator ``addr`` (the Hello2's proven source address) becomes the area's address.
    """

    peer: int
    nonce_a: bytes
    nonce_c: bytes
    addr: object = None
    pending: bool = False  # an agent's new session: it replaces the open one with its first datagram


@dataclass(frozen=True)
class CancelPending:
    """Agent: forget the session being proven (its Hello2 went unanswered); the open session stays."""

    peer: int


@dataclass(frozen=True, eq=False)
class StartSolve:
    """Agent: solve the area problem for ``iteration`` with these values, then call ``solve_finished``."""

    iteration: int
    tau: np.ndarray
    lam: np.ndarray
    rho: np.ndarray | None = None  # per-entry penalty of the broadcast; None: the configured rho
    curvature: bool = False  # the broadcast asks for ALADIN's answer (gradient, curvature, active-set digest)


@dataclass(frozen=True)
class BuildArea:
    """Agent: a complete area configuration arrived; build the problem, then call ``area_built``."""

    payload: bytes


@dataclass(frozen=True)
class UpdateArea:
    """Agent: the complete data of operating period ``period`` arrived (a PeriodData payload); apply it to the
    prepared problem (no rebuild), then call ``area_updated``."""

    period: int
    payload: bytes


@dataclass(frozen=True)
class Measure:
    """Agent: the coordinator asks for the area's measurements of ``period`` (the agent-side measurement hook);
    call ``measured`` with the hook's encoded answer (empty bytes: nothing measured)."""

    period: int
    t_start: float
    period_s: float


@dataclass(frozen=True)
class ApplySetpoints:
    """Agent: the run's (or the period's) PV setpoints (pv, phase, p_kw, q_kvar) for this area. In operation, not
    ``converged`` with rows: the fallback "hold" (the last converged setpoints); not converged and no rows: the
    fallback "volt-var" (the inverters follow their own local Volt-VAR curve). ``period``: the operating period
    they are for (the newest the agent has heard of), None in a single run. In operation it comes once per
    period, also when the setpoints repeat the previous period's (or there are none): a field controller's
    refresh; a retransmitted FinalSetpoints of the same period does not give another."""

    converged: bool
    setpoints: tuple[tuple[str, str, float, float], ...]
    period: int | None = None


@dataclass(frozen=True)
class Stop:
    """The machine is finished; the driver may close its endpoint."""

    reason: str


Action = Send | Reply | OpenSession | StartSolve | BuildArea | UpdateArea | Measure | ApplySetpoints | Stop


# -- driver events: what the coordinator machine queues for whoever drives it (``next_event``) ------------
# A driver that waits for something (the end of registration, of a period, of the measurements) takes
# these instead of polling the machine's phase: the live driver resolves an awaited future with each (as
# aioquic's asyncio adapter does with its connection's events), the simulator stops its event loop at one.


@dataclass(frozen=True)
class Registered:
    """Every area is configured and probed: the snapshot session iterates, the period session waits for
    ``begin_period``."""

    at: float


@dataclass(frozen=True)
class SolveEnded:
    """A solve ended (converged, max_iter, deadline, ...): its setpoints (or the fallback) go out now."""

    at: float
    outcome: RunOutcome


@dataclass(frozen=True)
class PeriodEnded:
    """Operation: the period's setpoints were acknowledged (or the final timeout passed); back between periods."""

    at: float
    outcome: PeriodOutcome


@dataclass(frozen=True)
class MeasurementsDone:
    """Operation: every configured agent answered the measurement request of ``period`` (or it timed out);
    ``answers``: area -> the measurement hook's encoded answer."""

    at: float
    period: int
    answers: Mapping[int, bytes]


DriverEvent = Registered | SolveEnded | PeriodEnded | MeasurementsDone


@dataclass(frozen=True)
class IterationRecord:
    """One row of iterations.csv (DESIGN.md section 3: T(k) = D(k) + Tcc(k))."""

    k: int
    threshold_s: float
    d_k_s: float
    t_cc_s: float
    t_k_s: float
    primal_residual: float
    dual_residual: float
    objective: float


class UpdateOutcome(StrEnum):
    """How an area's update for one iteration fared (area_iterations.csv ``outcome``: these strings)."""

    ON_TIME = "on_time"  # arrived for the open iteration before its window closed: used
    LATE = "late"  # arrived after the window closed: measured, not used
    IMPLAUSIBLE = "implausible"  # failed the coordinator's checks: dropped, treated as late
    LOST = "lost"  # never arrived, or overtaken by a newer update


@dataclass(frozen=True)
class AreaIterationRecord:
    """One row of area_iterations.csv: how area ``area``'s update for iteration ``k`` fared.

    ``outcome`` is ``on_time``, ``late`` (arrived after the window closed: measured, not used),
    ``implausible`` (failed the coordinator's checks: dropped, treated as late) or ``lost`` (never
    arrived, or overtaken by a newer update); exactly one record per (area, k). The delays are NaN for
    a lost update (and for an implausible one whose stamps are not finite), dd/du NaN without an offset
    estimate. ``retransmitted``: the broadcast of ``k`` was sent to the area more than once, so the
    delays of this row include the wait before the re-broadcast. ``send_lag_s``: from the iteration's start to
    this area's broadcast being stamped for its send (the broadcasts leave one after another; 0 in virtual
    time; NaN if never stamped): with D it says when the update reached the window.
    """

    k: int
    area: int
    dd_s: float
    du_s: float
    rtt_s: float
    t_lo_s: float
    d_s: float
    outcome: UpdateOutcome
    retransmitted: bool = False
    send_lag_s: float = math.nan
    kpi: tuple[tuple[str, float | str], ...] = ()  # the radio KPIs the update carried (LocalUpdate.kpi)

    @property
    def on_time(self) -> bool:
        return self.outcome == UpdateOutcome.ON_TIME
