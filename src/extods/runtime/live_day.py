"""Continuous operation live: the period loop of ``runtime/day.py`` on a real UDP socket (``extods operate
--mode live``, ``extods-coordinator --serve``) over ``LiveDayDriver``.

The coordinator machine (with a ``PeriodSession``) runs in ``LiveCoordinator`` as in a single run; a
driver task on the same event loop awaits the machine's driver events (``LiveCoordinator.next_event``:
registered, measurements done, period ended), never polls it; prepares the next
period's data and, after the period, its AC check, centralized OPF and baselines (``OperationDay``, in
a worker thread so that the loop keeps answering datagrams meanwhile; the machine is idle then), and
starts the next period. Periods follow each other at once (a replay of the day) or, with
``realtime``, each at its wall-clock slot (a deployment: period p starts ``p x period_s`` after the
agents were ready). SIGINT / SIGTERM end the day in order: the agents are told, periods.csv holds
every finished period and operation_summary.json is written with status ``interrupted``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import functools
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from extods.case.builder import build_coordinator, live_preset
from extods.net.coordinator import LiveCoordinator
from extods.net.loop import os_reason
from extods.operation.loop import OperationDay, PeriodFn, operation_summary, write_operation_files
from extods.protocol.events import MeasurementsDone, PeriodEnded, Registered
from extods.protocol.operation import PeriodSession
from extods.protocol.status import RunStatus
from extods.results.operation import PeriodsWriter
from extods.results.records import RecordSink
from extods.results.writer import TraceWriter
from extods.runtime.day import run_periods
from extods.runtime.live_run import LiveRunError


class LiveDayDriver:
    """``DayDriver`` on a socket: each wait awaits the node's next driver event of the kind wanted."""

    def __init__(self, node: LiveCoordinator, day: OperationDay, sink: RecordSink, *, realtime: bool,
                 pool: concurrent.futures.Executor) -> None:
        self.node = node
        self.day = day
        self.sink = sink
        self.realtime = realtime
        self.pool = pool
        session = node.machine.session
        assert isinstance(session, PeriodSession), "a day needs a machine with a PeriodSession"
        self.session = session
        self.slot0 = 0.0

    @property
    def ended(self) -> bool:
        return self.node.done

    @property
    def total_time_s(self) -> float:
        return self.sink.total_time_s

    def _now(self) -> float:
        return asyncio.get_running_loop().time()

    async def registered(self) -> bool:
        registered = await self.node.next_event(Registered) is not None
        self.slot0 = time.time()  # period p starts p x period_s after the agents were ready (realtime)
        return registered

    async def measure(self, period: int, t_start: float, period_s: float, *,
                      timeout_s: float) -> MeasurementsDone | None:
        self.node.act(self.session.request_measurements(self._now(), period, t_start, period_s, timeout_s=timeout_s))
        return await self.node.next_event(MeasurementsDone)

    async def prepare(self, period: int, measured: Mapping[int, bytes] | None) -> dict[int, bytes]:
        """In a worker thread, so that the loop keeps answering datagrams meanwhile."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self.pool, functools.partial(self.day.prepare, period, measured=measured))

    async def until_slot(self, period: int) -> bool:
        if self.realtime:
            wait = self.slot0 + period * self.day.settings.period_s - time.time()
            if wait > 0:
                await self.node.wait(wait)
        return not self.node.done

    async def run_period(self, period: int, payloads: Mapping[int, bytes], *, deadline_s: float,
                         warm: bool, infeasible: str | None = None) -> PeriodEnded | None:
        # the period's end (day.finish) runs on the loop's own thread: OpenDSS (the AC check) is used only from the
        # thread that made its engine (in a worker thread a full test run crashed it); the agents are idle meanwhile
        self.node.act(self.session.begin_period(self._now(), period, payloads, deadline_s=deadline_s, warm=warm,
                                                  infeasible=infeasible))
        return await self.node.next_event(PeriodEnded)


def _failure(out: Path, exc: Exception) -> str:
    """One line for what failed in the day's own work (a result file, a model)."""
    if isinstance(exc, OSError):
        return f"cannot write {out / 'periods.csv'}: {os_reason(exc)}"
    return f"{type(exc).__name__}: {exc}".splitlines()[0]


def _open_day_writers(out: Path) -> tuple[TraceWriter, PeriodsWriter]:
    """The day's TraceWriter and PeriodsWriter; LiveRunError (one line) when the folder cannot take them, with
    no header-only file left behind."""
    traces = None
    try:
        traces = TraceWriter(out)
        return traces, PeriodsWriter(out / "periods.csv")
    except OSError as exc:
        if traces is not None:
            traces.close()
        raise LiveRunError(f"cannot write the result files in {out}: {os_reason(exc)}") from None


async def operate_coordinator(case: Any, policy: Any, day: OperationDay, keys: Mapping[int, bytes], *,
                              host: str = "127.0.0.1", port: int = 0, impairment: Any = None, seed: int | None = None,
                              out_dir: str | Path, periods: int | None = None, realtime: bool = False,
                              on_listening: Callable[[Any], None] | None = None,
                              on_node: Callable[[Any], None] | None = None, on_period: PeriodFn | None = None,
                              plots: bool = True) -> dict[str, Any]:
    """Bind, wait for the agents, run ``periods`` periods (None: until a signal), Shutdown; the summary."""
    wall_start = time.perf_counter()
    out = Path(out_dir)
    machine = build_coordinator(case, policy, live_preset(case), session=day.new_session(), verifier=day.verifier)
    traces, rows = _open_day_writers(out)
    sink = RecordSink(machine.recorder, writer=traces, keep_t_cc=False)  # a --serve day runs for months
    node = LiveCoordinator(machine, keys, impairment=impairment, seed=seed, records=sink,
                           max_send_bytes=case.config.network.max_datagram_bytes)
    if on_node is not None:
        on_node(node)
    loop = asyncio.get_running_loop()
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="extods-operate")
    driver = LiveDayDriver(node, day, sink, realtime=realtime, pool=pool)

    def on_row(row: Any) -> None:
        rows.write(row)
        if on_period is not None:
            on_period(row)

    def on_error(period: int, exc: Exception) -> None:  # the day's own work failed: end it in order, say why
        node.abort(f"period {period}: {_failure(out, exc)}")

    try:
        try:
            await node.start(host, port)
        except OSError as exc:
            raise LiveRunError(f"cannot listen on udp {host}:{port}: {exc.strerror or exc}") from None
        if on_listening is not None:
            on_listening(node)
        await run_periods(driver, day, periods=periods, on_row=on_row, on_error=on_error)
        if not node.done:
            node.act(machine.close(loop.time(), "done"))
        await node.close(flush_s=0.2 if node.interrupted_by else 1.0)
    finally:
        if not node.done:
            await asyncio.shield(node.close(flush_s=0.2))
        pool.shutdown(wait=False, cancel_futures=True)
        with contextlib.suppress(OSError):
            traces.close()
        with contextlib.suppress(OSError):
            rows.close()
    return _live_day_summary(day, node, seed=seed, realtime=realtime, wall_s=time.perf_counter() - wall_start,
                             out=out, plots=plots)


def _live_day_summary(day: OperationDay, node: LiveCoordinator, *, seed: int | None, realtime: bool, wall_s: float,
                      out: Path, plots: bool) -> dict[str, Any]:
    """operation_summary.json of a live day (written, with report.md and the figures) and returned."""
    machine = node.machine
    status = RunStatus.DONE
    if node.interrupted_by is not None:
        status = RunStatus.INTERRUPTED
    elif node.abort_reason is not None:
        status = RunStatus.ABORTED
    elif machine.outcome is not None and machine.outcome.status == RunStatus.REGISTRATION_TIMEOUT:
        status = RunStatus.REGISTRATION_TIMEOUT
    extra: dict[str, Any] = {
        "seed": seed,
        "listen": None if node.address is None else f"{node.address[0]}:{node.address[1]}",
        "realtime": realtime,
        "agents": node.agent_addresses(),
        "drops": {k: int(v) for k, v in node.codec.drops.items() if v},
        "runtime_counters": {k: int(v) for k, v in node.counters.items()},
    }
    if node.interrupted_by:
        extra["message"] = f"interrupted by {node.interrupted_by} after {len(day.rows)} period(s)"
    elif node.abort_reason:
        extra["message"] = node.abort_reason
    elif machine.outcome is not None and machine.outcome.message:
        extra["message"] = machine.outcome.message
    summary = operation_summary(day, machine, mode="live", status=status, wall_time_s=wall_s, extra=extra)
    try:
        write_operation_files(out, summary, plots=plots and node.interrupted_by is None)
    except OSError as exc:
        raise LiveRunError(f"cannot write {out / 'operation_summary.json'}: {os_reason(exc)}") from None
    return summary
