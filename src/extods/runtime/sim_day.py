"""A day of continuous operation in virtual time (``extods operate --mode sim``): the period loop of
``runtime/day.py`` over ``SimDayDriver``, the same machines as live, real solves, a modelled network."""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from extods.case.builder import build_coordinator, sim_preset
from extods.case.prepared import PreparedCase
from extods.operation.loop import OperationDay, PeriodFn, operation_summary, write_operation_files
from extods.protocol.coordinator import CoordinatorMachine
from extods.protocol.events import MeasurementsDone, PeriodEnded, Registered
from extods.protocol.operation import PeriodSession
from extods.protocol.status import RunStatus
from extods.results.operation import PeriodsWriter
from extods.results.records import RecordSink
from extods.results.writer import TraceWriter
from extods.runtime.day import run_periods, run_sync
from extods.sim.runner import COORDINATOR, Simulation


class SimDayDriver:
    """``DayDriver`` in virtual time: each wait runs the simulation until the machine queues the event."""

    def __init__(self, sim: Simulation, day: OperationDay, sink: RecordSink) -> None:
        self.sim = sim
        self.day = day
        self.sink = sink
        self.machine: CoordinatorMachine = sim.coordinator
        session = self.machine.session
        assert isinstance(session, PeriodSession), "a day needs a machine with a PeriodSession"
        self.session = session
        self.was_registered = False

    @property
    def ended(self) -> bool:
        return self.machine.done

    @property
    def total_time_s(self) -> float:
        return self.sink.total_time_s

    def _until(self, kind: type) -> Any:
        """Run the simulation until the machine queues an event of ``kind`` (None: it never does)."""
        found: list[Any] = []

        def seen() -> bool:
            while not found and (event := self.machine.next_event()) is not None:
                if isinstance(event, kind):
                    found.append(event)
            return bool(found)

        self.sim.run_until(seen, self.sink)
        return found[0] if found else None

    async def registered(self) -> bool:
        self.was_registered = self._until(Registered) is not None and not self.machine.done
        return self.was_registered

    async def measure(self, period: int, t_start: float, period_s: float, *,
                      timeout_s: float) -> MeasurementsDone | None:
        self.sim.act(COORDINATOR, self.session.request_measurements(self.sim.now, period, t_start, period_s,
                                                                    timeout_s=timeout_s))
        return self._until(MeasurementsDone)

    async def prepare(self, period: int, measured: Mapping[int, bytes] | None) -> dict[int, bytes]:
        return self.day.prepare(period, measured=measured)

    async def until_slot(self, period: int) -> bool:
        return True  # virtual time: the next period begins at once

    async def run_period(self, period: int, payloads: Mapping[int, bytes], *, deadline_s: float,
                         warm: bool, infeasible: str | None = None) -> PeriodEnded | None:
        self.sim.act(COORDINATOR, self.session.begin_period(self.sim.now, period, payloads, deadline_s=deadline_s,
                                                            warm=warm, infeasible=infeasible))
        return self._until(PeriodEnded)


def run_sim_day(case: PreparedCase, policy: Any, day: OperationDay, *, impairment: Any = None, seed: int = 0,
                out_dir: str | Path | None = None, on_period: PeriodFn | None = None,
                tcc_s: float | None = None, plots: bool = True,
                cold_iterations: list[int] | None = None) -> dict[str, Any]:
    """One day in virtual time: the same machines as live, real solves, modelled network; returns the summary."""
    wall_start = time.perf_counter()
    machine = build_coordinator(case, policy, sim_preset(tcc_s), session=day.new_session(), verifier=day.verifier)
    sim = Simulation(case, policy, impairment, machine=machine, seed=seed)
    if day.settings.agent_profile is not None:
        from extods.operation.measure import CsvMeasurement

        profile = day.settings.agent_profile
        path = profile if profile.is_absolute() else case.config.base_dir / profile
        sim.measure_hooks = {a: CsvMeasurement(path) for a in case.payloads}
    traces = TraceWriter(out_dir) if out_dir is not None else None
    periods = PeriodsWriter(Path(out_dir) / "periods.csv") if out_dir is not None else None
    sink = RecordSink(machine.recorder, writer=traces, keep_t_cc=False)
    driver = SimDayDriver(sim, day, sink)

    def on_row(row: Any) -> None:
        if periods is not None:
            periods.write(row)
        if on_period is not None:
            on_period(row)

    status = RunStatus.DONE
    try:
        sim.start_machines()
        finished = run_sync(run_periods(driver, day, periods=day.settings.periods, on_row=on_row))
        if not driver.was_registered:
            status = machine.outcome.status if machine.outcome else RunStatus.REGISTRATION_FAILED
        else:
            if not finished:
                status = RunStatus.STALLED
            sim.act(COORDINATOR, machine.close(sim.now, "done"))
            sim.run_until(lambda: False, sink)
        sink.drain()
    except KeyboardInterrupt as exc:  # SIGINT/SIGTERM/SIGHUP (cli.signals.Interrupted): the summary of the periods done
        interrupted: KeyboardInterrupt | None = exc
        status = RunStatus.INTERRUPTED
    else:
        interrupted = None
    finally:
        if traces is not None:
            traces.close()
        if periods is not None:
            periods.close()
    extra: dict[str, Any] = {"seed": seed, "virtual_time_s": sim.now, "impairment": sim.impairment.describe()}
    if interrupted is not None:
        extra["message"] = f"interrupted by {interrupted} after {len(day.rows)} period(s)"
    summary = operation_summary(day, machine, mode="sim", status=status, wall_time_s=time.perf_counter() - wall_start,
                                extra=extra, cold_iterations=cold_iterations)
    if out_dir is not None:
        write_operation_files(Path(out_dir), summary, plots=plots and interrupted is None)
    if interrupted is not None:
        raise interrupted
    return summary
