"""Continuous operation live: the period loop on a real UDP socket (``extods operate --mode live``,
``extods-coordinator --serve``).

The coordinator machine (``OperationCoordinator``) runs in ``LiveCoordinator`` as in a single run; a
driver task on the same event loop waits until the machine is between periods, prepares the next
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
import secrets
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from extods.operation.loop import (
    OperationDay,
    PeriodFn,
    make_operation_machine,
    operation_summary,
    write_operation_files,
)
from extods.protocol.status import RunStatus

POLL_S = 0.002


async def _until(cond: Callable[[], bool]) -> None:
    while not cond():
        await asyncio.sleep(POLL_S)


async def operate_coordinator(case: Any, policy: Any, day: OperationDay, keys: Mapping[int, bytes], *,
                              host: str = "127.0.0.1", port: int = 0, impairment: Any = None, seed: int | None = None,
                              out_dir: str | Path, periods: int | None = None, realtime: bool = False,
                              on_listening: Callable[[Any], None] | None = None,
                              on_node: Callable[[Any], None] | None = None, on_period: PeriodFn | None = None,
                              plots: bool = True) -> dict[str, Any]:
    """Bind, wait for the agents, run ``periods`` periods (None: until a signal), Shutdown; the summary."""
    from extods.net.coordinator import LiveCoordinator, LiveRunError
    from extods.net.loop import os_reason
    from extods.results.operation import PeriodsWriter
    from extods.results.records import RecordSink
    from extods.results.writer import TraceWriter

    wall_start = time.perf_counter()
    out = Path(out_dir)
    machine = make_operation_machine(case, policy, day, perf_counter=time.perf_counter,
                                     config_id_base=secrets.randbits(48) + 1,
                                     register_timeout_s=case.config.network.register_timeout_s)
    try:
        traces = TraceWriter(out)
        rows = PeriodsWriter(out / "periods.csv")
    except OSError as exc:
        raise LiveRunError(f"cannot write the result files in {out}: {os_reason(exc)}") from None
    sink = RecordSink(machine.recorder, writer=traces)
    node = LiveCoordinator(machine, keys, impairment=impairment, seed=seed, records=sink)
    if on_node is not None:
        on_node(node)
    loop = asyncio.get_running_loop()
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="extods-operate")
    status = RunStatus.DONE
    try:
        try:
            await node.start(host, port)
        except OSError as exc:
            raise LiveRunError(f"cannot listen on udp {host}:{port}: {exc.strerror or exc}") from None
        if on_listening is not None:
            on_listening(node)
        await _until(lambda: machine.waiting_for_period or node.done)
        try:
            slot0 = time.time()
            p = 0
            while not node.done and (periods is None or p < periods):
                measured = None
                if day.settings.measure:
                    t0, length = day.period_start(p)
                    node.act(machine.request_measurements(loop.time(), p, t0, length,
                                                          timeout_s=day.settings.measure_timeout_s))
                    await _until(lambda: machine.waiting_for_period or node.done)
                    measured = machine.measurements.get(p)
                payloads = await loop.run_in_executor(pool, functools.partial(day.prepare, p, measured=measured))
                if realtime:
                    wait = slot0 + p * day.settings.period_s - time.time()
                    if wait > 0:
                        done = asyncio.ensure_future(_until(lambda: node.done))
                        with contextlib.suppress(TimeoutError):
                            await asyncio.wait_for(done, wait)
                        if node.done:
                            break
                before = sink.total_time_s
                node.act(machine.begin_period(loop.time(), p, payloads, deadline_s=day.settings.deadline_s,
                                              warm=day.settings.warm_start))
                await _until(lambda: machine.waiting_for_period or node.done)
                if node.done:
                    break
                # on the loop's own thread: OpenDSS (the AC check) is used only from the thread that made its engine
                # (in a worker thread a full test run crashed it); the agents are idle between periods meanwhile
                row = day.finish(machine.outcomes[-1], total_time_s=sink.total_time_s - before)
                rows.write(row)
                if on_period is not None:
                    on_period(row)
                p += 1
        except Exception as exc:  # the day's own work failed (a result file, a model): end it in order, say why
            what = f"cannot write {out / 'periods.csv'}: {os_reason(exc)}" if isinstance(exc, OSError) else \
                f"{type(exc).__name__}: {exc}".splitlines()[0]
            node.abort(f"period {p}: {what}")
        if not node.done:
            node.act(machine.close(loop.time(), "done"))
        await node.close(flush_s=0.2 if node.interrupted_by else 1.0)
    finally:
        if not node.done:
            await asyncio.shield(node.close(flush_s=0.2))
        pool.shutdown(wait=False, cancel_futures=True)
        with contextlib.suppress(OSError):
            traces.close()
            rows.close()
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
    summary = operation_summary(day, machine, mode="live", status=status,
                                wall_time_s=time.perf_counter() - wall_start, extra=extra)
    try:
        write_operation_files(out, summary, plots=plots and node.interrupted_by is None)
    except OSError as exc:
        raise LiveRunError(f"cannot write {out / 'operation_summary.json'}: {os_reason(exc)}") from None
    return summary


def operate_local(case: Any, policy: Any, settings: Any, *, out: Path, impairment_path: str | None = None,
                  seed: int = 0, on_period: PeriodFn | None = None, plots: bool = True,
                  quiet: bool = True, signals: Any) -> dict[str, Any]:
    """``extods operate --mode live``: keys in out/keys, the coordinator here on 127.0.0.1, one ``extods-agent``
    process per area (as ``extods run``); every agent started is stopped before this returns. ``signals`` is
    the command's signal relay (``extods.cli.signals``: passed in, the CLI sits above this package); a
    problem the user can fix raises LiveRunError (one line)."""
    from extods.impairment import load_impairment
    from extods.net.coordinator import LiveRunError
    from extods.net.keys import key_path, write_area_keys
    from extods.net.launch import LocalAgents, agent_command
    from extods.net.loop import os_reason, run

    areas = sorted(case.payloads)
    key_dir, logs = out / "keys", out / "logs"
    agents = LocalAgents()
    impairment = load_impairment(impairment_path) if impairment_path else None
    day = OperationDay(case, settings)

    def on_listening(node: Any) -> None:
        host, port = node.address
        for a in areas:
            profile = settings.agent_profile
            if profile is not None and not profile.is_absolute():
                profile = case.config.base_dir / profile
            cmd = agent_command(a, f"{host}:{port}", key_path(key_dir, a), impairment=impairment_path, profile=profile,
                                setpoints_out=out / "agents" / f"area-{a}-setpoints.csv", seed=seed * 1000 + a,
                                impairment_origin_wall_s=node.schedule_origin_wall_s if impairment_path else None)
            try:
                agents.start(a, cmd, log_path=logs / f"agent-{a}.log")
            except OSError as exc:
                node.abort(f"cannot start the agent of area {a}: {os_reason(exc)}")
                return
        if not quiet:
            print(f"extods operate: coordinator on udp {host}:{port}; {len(areas)} agents (logs in {logs})",
                  flush=True)

    async def coordinate() -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        with contextlib.ExitStack() as stack:
            def on_node(node: Any) -> None:
                stack.enter_context(signals.forward_to(loop, node.interrupt))

            return await operate_coordinator(case, policy, day, keys, impairment=impairment, seed=seed, out_dir=out,
                                             periods=settings.periods, realtime=case.config.operation.realtime,
                                             on_listening=on_listening, on_node=on_node, on_period=on_period,
                                             plots=plots)

    try:
        try:
            keys = write_area_keys(key_dir, areas, overwrite=True)
        except OSError as exc:
            raise LiveRunError(f"--out {out}: cannot write keys: {os_reason(exc)}") from None
        summary = run(coordinate())
        if signals.received() is None:
            agents.wait_all(5.0)
    finally:
        agents.stop_all(grace_s=1.0 if signals.received() is not None else 3.0)
    return summary
