"""One live run of a prepared case on a UDP socket (``extods run``, ``extods-coordinator``): the whole-run
function around ``extods.net.coordinator.LiveCoordinator``, its summary.json, and the centralized
benchmark solved in a thread while the event loop stays responsive.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from extods.case.builder import build_coordinator, live_preset
from extods.case.config import stopping_rule_of
from extods.case.prepared import PreparedCase
from extods.errors import ExtodsError
from extods.impairment import Impairment
from extods.net.coordinator import LiveCoordinator
from extods.net.loop import loop_name, os_reason
from extods.policy.base import ThresholdPolicy
from extods.protocol.coordinator import CoordinatorSettings
from extods.protocol.status import RunStatus
from extods.results.outputs import area_sizes, centralized_objective, counter_dict, setpoint_gaps, setpoint_rows
from extods.results.records import ProgressFn, RecordSink
from extods.results.summary import build_summary
from extods.results.writer import TraceWriter, write_json, write_setpoints_csv

INTERRUPT_FLUSH_S = 0.2  # an interrupted run gives its last Shutdowns this long to leave


class LiveRunError(ExtodsError):
    """An operating-system error that ends a live run, with what failed (binding, writing a result file)."""


ListeningFn = Callable[[LiveCoordinator], None]


async def run_coordinator(
    case: PreparedCase,
    policy: ThresholdPolicy,
    keys: Mapping[int, bytes],
    *,
    host: str = "127.0.0.1",
    port: int = 0,
    impairment: Impairment | None = None,
    seed: int | None = None,
    out_dir: str | Path | None = None,
    progress: ProgressFn | None = None,
    on_listening: ListeningFn | None = None,
    on_node: ListeningFn | None = None,
    settings: CoordinatorSettings | None = None,
    max_wall_s: float | None = None,
) -> dict[str, Any]:
    """One live run of a prepared case: bind, wait for the agents, iterate, finish; returns the summary.

    With ``out_dir`` the same files as ``extods sim`` are written there (iterations.csv and
    area_iterations.csv as the run goes, summary.json and setpoints.csv at the end). ``on_node`` is
    called with the node before it binds (to route signals to ``node.interrupt``), ``on_listening``
    with the bound node before any agent can have registered (to start local agents). An OSError
    (binding, writing a result file) becomes a ``LiveRunError`` naming what failed; a result file that
    cannot be written during the run aborts it with that message.
    """
    wall_start = time.perf_counter()
    machine = build_coordinator(case, policy, live_preset(case), settings=settings)
    try:
        writer = TraceWriter(out_dir) if out_dir is not None else None
    except OSError as exc:
        raise LiveRunError(f"cannot write the result files in {out_dir}: {os_reason(exc)}") from None

    def write_error(exc: OSError) -> None:
        reason = f"cannot write iterations.csv / area_iterations.csv in {out_dir}: {os_reason(exc)}"
        asyncio.get_running_loop().call_soon(node.abort, reason)

    sink = RecordSink(machine.recorder, writer=writer, progress=progress, on_write_error=write_error)
    node = LiveCoordinator(machine, keys, impairment=impairment, seed=seed, records=sink,
                           max_send_bytes=case.config.network.max_datagram_bytes)
    if on_node is not None:
        on_node(node)
    try:
        if not node.done:
            try:
                await node.start(host, port)
            except OSError as exc:
                raise LiveRunError(f"cannot listen on udp {host}:{port}: {exc.strerror or exc}") from None
        if on_listening is not None and not node.done:
            on_listening(node)
        if not await node.wait(max_wall_s):
            node.abort(f"no result within the {max_wall_s:g} s wall-time limit")
        await node.close(flush_s=INTERRUPT_FLUSH_S if node.interrupted_by else 2.0)
    finally:
        if not node.done:  # cancelled, or an error: tell the agents, keep what was written
            await asyncio.shield(node.close(flush_s=INTERRUPT_FLUSH_S))
        if writer is not None:
            with contextlib.suppress(OSError):  # reported above when a write failed
                writer.close()
    central = await centralized_unless_signalled(case, node)
    summary = live_summary(case, node, total_time_s=sink.total_time_s, t_cc_s=sink.t_cc_s,
                           wall_s=time.perf_counter() - wall_start, seed=seed, centralized=central)
    if out_dir is not None:
        rows = setpoint_rows(case, machine.statistics())
        for name, write in (("summary.json", lambda p: write_json(p, summary)),
                            ("setpoints.csv", lambda p: write_setpoints_csv(p, rows))):
            path = Path(out_dir) / name
            try:
                write(path)
            except OSError as exc:
                raise LiveRunError(f"cannot write {path}: {exc.strerror or exc}") from None
    return summary


def interrupted_summary(case: PreparedCase, policy: ThresholdPolicy, signame: str, *, seed: int | None = None
                        ) -> dict[str, Any]:
    """The summary.json of a run interrupted before its coordinator existed (nothing ran yet)."""
    return {"mode": "live", "case": case.config.name, **stopping_rule_of(case.config).summary_keys(),
            "seed": seed, "policy": policy.describe(),
            "status": RunStatus.INTERRUPTED, "message": f"interrupted by {signame} during start-up", "converged": False,
            "iterations": 0}


async def centralized_unless_signalled(case: PreparedCase, node: LiveCoordinator) -> float | None:
    """The centralized benchmark's objective, solved in a daemon thread while the loop stays responsive.

    Its solve takes seconds; a signal meanwhile (or before) gives None at once, so that an interrupted
    process is not held up by it (the thread is abandoned; it never blocks the exit).
    """
    if "centralized" in vars(case):  # solved already
        return centralized_objective(case)
    if node.signalled.is_set():
        return None
    loop = asyncio.get_running_loop()
    result: asyncio.Future[float | None] = loop.create_future()

    def settle(value: float | None, exc: BaseException | None) -> None:
        if not result.done():
            if exc is not None:
                result.set_exception(exc)
            else:
                result.set_result(value)

    def solve() -> None:
        try:
            value, exc = centralized_objective(case), None
        except Exception as error:  # handed to the loop, raised there
            value, exc = None, error
        with contextlib.suppress(RuntimeError):  # the loop is gone: nobody waits any more
            loop.call_soon_threadsafe(settle, value, exc)

    threading.Thread(target=solve, name="extods-centralized", daemon=True).start()
    signalled = asyncio.ensure_future(node.signalled.wait())
    try:
        await asyncio.wait({result, signalled}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        signalled.cancel()
    return result.result() if result.done() else None


def live_summary(case: PreparedCase, node: LiveCoordinator, *, total_time_s: float, t_cc_s: list[float],
                 wall_s: float, centralized: float | None, seed: int | None = None) -> dict[str, Any]:
    """summary.json of a live run: ``build_summary`` (mode "live") plus what only a live run knows.

    ``centralized``: the benchmark's objective (None: not at hand, e.g. an interrupted run).
    """
    stats = node.machine.statistics()
    run_s = None
    if stats.started_iterating_at is not None and node.stopped_at is not None:
        run_s = node.stopped_at - stats.started_iterating_at
    extra: dict[str, Any] = {
        "case": case.config.name,
        **stopping_rule_of(case.config).summary_keys(),
        "opf_objective": case.objective.as_wire(),
        "seed": seed,
        "impairment": node.impairment.describe() if node.impairment is not None else None,
        "event_loop": loop_name(),
        "listen": None if node.address is None else f"{node.address[0]}:{node.address[1]}",
        "schedule_origin_wall_s": node.schedule_origin_wall_s if node.address is not None else None,
        "agents": node.agent_addresses(),
        "wall_time_s": wall_s,
        "iterating_wall_s": run_s,
        "datagrams_lost_in_network": node.shim_stats().get("lost", 0),
        "drops": counter_dict(node.codec.drops),
        "agent_drops": {str(a): counter_dict(d) for a, d in sorted(node.agent_drops.items())},
        "agent_drops_clamped": sorted(node.agent_drops_clamped),
        "packet_bytes": node.packet_bytes(),
        "packet_bytes_by_area": node.packet_bytes_by_area(),
        "shim": node.shim_stats(),
        "receive_stamps": node.receive_stamps,
        "sockets": node.socket_stats(),
        "runtime_counters": counter_dict(node.counters) | ({"timer_spins": node.timer_spins()}
                                                           if node.timer_spins() else {}),
    }
    summary = build_summary(
        mode="live",
        stats=stats,
        total_time_s=total_time_s,
        t_cc_s=t_cc_s,
        area_sizes=area_sizes(case),
        centralized_objective=centralized,
        setpoint_gaps=setpoint_gaps(case, stats),
        iterations_start_s=None if stats.started_iterating_at is None
        else stats.started_iterating_at - node.started_loop_s,
        extra=extra,
    )
    if node.interrupted_by is not None and stats.outcome is None:
        done = len(t_cc_s)  # iterations completed (the one in progress is not counted)
        summary["status"] = RunStatus.INTERRUPTED
        summary["message"] = f"interrupted by {node.interrupted_by} after {done} iteration(s)"
        summary["iterations"] = done
    elif node.abort_reason is not None and stats.outcome is None:
        summary["status"] = RunStatus.ABORTED
        summary["message"] = node.abort_reason
    return summary
