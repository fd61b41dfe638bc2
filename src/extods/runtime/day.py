"""The period loop of continuous operation, written once over a small driver interface (docs/operation.md).

``run_periods`` is the day: per period the agents' measurements (when the day asks for them), the
period's data (``OperationDay.prepare``), the start slot (live, in real time), the period's solve on the
machine, and ``OperationDay.finish`` (the AC check, the centralized OPF, one periods.csv row). What it
needs of a driver is ``DayDriver``: ``SimDayDriver`` (``runtime/sim_day.py``) runs the machines in virtual
time, ``LiveDayDriver`` (``runtime/live_day.py``) on a UDP socket. Both wait for the machine's driver
events (``Registered``, ``MeasurementsDone``, ``PeriodEnded``), never poll its phase.

The interface is ``async`` because the live driver awaits the socket; the simulated driver's methods
never suspend (nothing in them awaits a future), so ``run_sync`` runs the same loop without an event
loop, exceptions and KeyboardInterrupt passing through as from a plain call.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine, Mapping
from typing import Any, Protocol, TypeVar

from extods.operation.loop import OperationDay, PeriodRow
from extods.protocol.events import MeasurementsDone, PeriodEnded

T = TypeVar("T")

RowFn = Callable[[PeriodRow], None]
ErrorFn = Callable[[int, Exception], None]


class DayDriver(Protocol):
    """What the period loop needs of a driver (the simulator or the socket)."""

    @property
    def ended(self) -> bool:
        """The session is over (a signal, an abort, a stopped machine): no further period."""

    @property
    def total_time_s(self) -> float:
        """The run's T(k) so far (the sum over its iterations), for a period's ``total_time_s``."""

    async def registered(self) -> bool:
        """Wait until every agent is registered; False if the session ended first."""

    async def measure(self, period: int, t_start: float, period_s: float, *,
                      timeout_s: float) -> MeasurementsDone | None:
        """Ask the agents' measurement hooks for ``period``; None if the session ended first."""

    async def prepare(self, period: int, measured: Mapping[int, bytes] | None) -> dict[int, bytes]:
        """The period's PeriodData payload per area (``OperationDay.prepare``)."""

    async def until_slot(self, period: int) -> bool:
        """Wait for the period's start slot (real time only); False if the session ended meanwhile."""

    async def run_period(self, period: int, payloads: Mapping[int, bytes], *, deadline_s: float,
                         warm: bool, infeasible: str | None = None) -> PeriodEnded | None:
        """Begin the period on the machine and wait for its end; None if it never ended (stalled, stopped).
        ``infeasible``: the period has no feasible point (why): it ends at once with the fallback."""


async def run_periods(driver: DayDriver, day: OperationDay, *, periods: int | None, on_row: RowFn,
                      on_error: ErrorFn | None = None) -> bool:
    """Run ``periods`` periods (None: until the driver ends the session), each row to ``on_row``.

    True if the loop ran to its end (every period, or the driver ended the session between periods);
    False if a period never ended (the simulator ran dry). An exception of the day's own work (a result
    file, a model) goes to ``on_error`` with the period it happened in when given (the live driver ends the
    session in order), else it propagates.
    """
    if not await driver.registered():
        return True
    settings = day.settings
    p = 0
    while not driver.ended and (periods is None or p < periods):
        try:
            measured = None
            if settings.measure:
                t0, length = day.period_start(p)
                done = await driver.measure(p, t0, length, timeout_s=settings.measure_timeout_s)
                if done is None:
                    return not driver.ended
                measured = done.answers
            payloads = await driver.prepare(p, measured)
            if not await driver.until_slot(p):
                return True
            before = driver.total_time_s
            ended = await driver.run_period(p, payloads, deadline_s=settings.deadline_s, warm=settings.warm_start,
                                            infeasible=day.infeasible)
            if ended is None:
                return driver.ended
            on_row(day.finish(ended.outcome, total_time_s=driver.total_time_s - before))
        except Exception as exc:
            if on_error is None:
                raise
            on_error(p, exc)
            return True
        p += 1
    return True


def run_sync(coroutine: Coroutine[Any, Any, T]) -> T:
    """The result of a coroutine that never suspends (the simulated driver's day), without an event loop."""
    try:
        coroutine.send(None)
    except StopIteration as stop:
        return stop.value
    coroutine.close()
    raise RuntimeError("a simulated day suspended: its driver awaited something")
