"""The agent machine on a real UDP socket, with its solves in a worker thread.

Datagrams go to ``AgentMachine`` with ``now`` their receipt stamp (the kernel's where available,
``extods.net.datagram``, on the loop's clock), timer expiries with ``now = loop.time()``; wall stamps are
``now + wall_minus_mono_s`` where ``wall_minus_mono_s = time.time() - loop.time()`` at start (plus the
impairment's clock offset of this area, to emulate a clock that is off). ``BuildArea`` and
``StartSolve`` run in one worker thread (``loop.run_in_executor``), so datagrams keep flowing while the
area problem is solved (the machine keeps only the newest broadcast meanwhile); their results come
back to the machine on the loop (``area_built`` / ``solve_finished``). When the impairment gives a
compute model the solve is stretched to the modelled Tlo (the thread sleeps for target - measured,
and Tlo = max(measured, target) is reported). ``OpenSession`` installs the handshake's session in the
codec (then every other session's datagram is dropped), as in the simulator. Final setpoints go to
a pluggable hook.

This module is on the agent's light import path: no opendssdirect, scikit-learn, matplotlib or cvxpy.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import csv
import logging
import math
import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from extods import __version__
from extods.area.worker import AreaWorker, SolveOutput
from extods.impairment import Distribution, Impairment, LinkModel
from extods.net.datagram import DatagramSocket, udp_socket
from extods.net.loop import enlarge_receive_buffer, note_receive_error
from extods.net.shim import Address, ImpairedSender
from extods.net.timer import DeadlineTimer
from extods.net.timerfd import default_slice, request_short_slice
from extods.protocol.agent import COORDINATOR, AgentMachine
from extods.protocol.events import (
    Action,
    ApplySetpoints,
    BuildArea,
    CancelPending,
    Measure,
    OpenSession,
    Send,
    StartSolve,
    Stop,
    UpdateArea,
    outgoing,
)
from extods.wire.body import MAX_DROP_REASONS
from extods.wire.codec import VERSION, Codec
from extods.wire.messages import Hello, LocalUpdate, SetpointsAck
from extods.wire.session import make_nonce

log = logging.getLogger("extods.net.agent")

HOOK_TIMEOUT_S = 60.0  # how long an exiting agent waits for the setpoint hook to finish
NO_ANSWER_LOG_S = 60.0  # an agent that hears nothing says so after this long, then as often again
RESOLVE_EVERY_S = 30.0  # while saying Hello, look the coordinator's name up again at most this often
FOREIGN_RATE_PER_S = 20.0  # tag checks per second and source host other than the coordinator's address

SetpointHook = Callable[[int, ApplySetpoints], None]
LogFn = Callable[[str], None]


def _print(line: str) -> None:
    print(line, flush=True)


class CsvSetpointHook:
    """The default setpoint hook: log every PV setpoint and (optionally) write them to a CSV file.

    A real installation replaces this with whatever drives its inverters (Modbus, SunSpec, ...): any
    callable ``hook(area, ApplySetpoints)``.
    """

    def __init__(self, path: str | os.PathLike[str] | None = None, *, log_fn: LogFn = _print) -> None:
        self.path = Path(path) if path is not None else None
        self.log = log_fn

    def __call__(self, area: int, action: ApplySetpoints) -> None:
        state = "converged" if action.converged else "NOT converged"
        of = "" if action.period is None else f" of period {action.period}"
        self.log(f"area {area}: final setpoints{of} ({state}), {len(action.setpoints)} PV phases")
        for pv, phase, p_kw, q_kvar in action.setpoints:
            self.log(f"  {pv}.{phase}: p = {p_kw:.3f} kW, q = {q_kvar:.3f} kvar")
        if self.path is not None:
            tmp = self.path.with_suffix(self.path.suffix + ".tmp")
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                with open(tmp, "w", newline="", encoding="utf-8") as f:
                    w = csv.writer(f)
                    w.writerow(("pv", "phase", "p_kw", "q_kvar", "converged"))
                    for pv, phase, p_kw, q_kvar in action.setpoints:
                        w.writerow((pv, phase, f"{p_kw:.6f}", f"{q_kvar:.6f}", int(action.converged)))
                os.replace(tmp, self.path)
            except OSError as exc:  # no .tmp left behind; the message names the file
                with contextlib.suppress(OSError):
                    tmp.unlink()
                raise OSError(exc.errno, f"cannot write {self.path}: {exc.strerror or exc}") from None


@dataclass(frozen=True)
class SolveResult:
    """What the worker thread hands back for one ``StartSolve``."""

    output: SolveOutput
    measured_s: float
    t_lo_s: float


def timed_solve(worker: AreaWorker, tau: np.ndarray, lam: np.ndarray, target_s: float | None,
                rho: np.ndarray | None = None, curvature: bool = False) -> SolveResult:
    """Solve (in the worker thread); with a modelled ``target_s``, sleep the rest of it. ``curvature``: with
    ALADIN's answer."""
    t0 = time.perf_counter()
    if curvature:
        out = worker.solve(tau, lam, rho, curvature=True)
    else:
        out = worker.solve(tau, lam) if rho is None else worker.solve(tau, lam, rho)
    measured = time.perf_counter() - t0
    if target_s is not None and target_s > measured:
        time.sleep(target_s - measured)
    return SolveResult(out, measured, measured if target_s is None else max(measured, target_s))


def process_age_s() -> float | None:
    """Seconds since this process started (Linux /proc), None where that is not available."""
    try:
        with open("/proc/self/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        start_ticks = int(fields[19])  # field 22 (starttime), counted after "pid (comm)"
        with open("/proc/uptime", encoding="ascii") as f:
            uptime_s = float(f.read().split()[0])
        return uptime_s - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def peak_rss_kib() -> int | None:
    """This process's peak resident set size in KiB (VmHWM), None where unknown."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        pass
    try:
        import resource

        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    except (ImportError, OSError):
        return None


async def resolve_udp(host: str, port: int) -> Address:
    """The first UDP address of ``host:port`` (IPv4 or IPv6); OSError if it does not resolve."""
    loop = asyncio.get_running_loop()
    infos = await loop.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    if not infos:
        raise OSError(f"cannot resolve {host!r}")
    return infos[0][4]


class LiveAgent:
    """One area's local controller: ``await LiveAgent(...).run()`` returns when the coordinator says so.

    With ``stay`` the agent does not exit after a Shutdown: it starts over (a fresh machine and
    nonce) and waits for the next coordinator run.
    """

    def __init__(
        self,
        area: int,
        key: bytes,
        coordinator: tuple[str, int],
        *,
        impairment: Impairment | None = None,
        seed: int | None = None,
        hook: SetpointHook | None = None,
        stay: bool = False,
        hello_interval_s: float = 1.0,
        silence_s: float = 10.0,
        no_answer_log_s: float = NO_ANSWER_LOG_S,
        log_fn: LogFn = _print,
        schedule_origin_wall_s: float | None = None,
        measure: Callable[[Any, int, float, float], bytes] | None = None,
        kpi: Callable[[], tuple[tuple[str, float | str], ...]] | None = None,
        max_send_bytes: int | None = None,
    ) -> None:
        self.area = area
        self.kpi = kpi  # the latest radio KPIs (extods.area.kpi.KpiPoller.latest): sent with every update
        self.measure = measure  # the measurement hook of continuous operation (None: nothing measured)
        # the wall time (this host's real clock) the impairment schedules count from: the coordinator's
        # start, so that uplink and downlink schedules share one origin (None: this agent's own start)
        self.schedule_origin_wall_s = schedule_origin_wall_s
        self.coordinator = coordinator
        self.impairment = impairment
        self.rng = np.random.default_rng(seed)
        self.hook: SetpointHook = hook or CsvSetpointHook(log_fn=log_fn)
        self.stay = stay
        self.hello_interval_s = hello_interval_s
        self.silence_s = silence_s
        self.no_answer_log_s = no_answer_log_s
        self.log = log_fn
        # datagrams from any other address than the coordinator's get their tag computed at a bounded rate
        # max_send_bytes: a larger message goes out in fragments (docs/protocol.md section 18; None: 1200 B)
        self.codec = Codec(sender_id=area, keys={area: key}, handshake_rate_per_s=FOREIGN_RATE_PER_S,
                           max_send_bytes=max_send_bytes)
        self.uplink: LinkModel | None = impairment.link(area, "uplink") if impairment else None
        self.compute: Distribution | None = impairment.compute_model(area) if impairment else None
        self.clock_offset_s = impairment.clock_offset_s(area) if impairment else 0.0
        self.worker = AreaWorker()
        self.counters: collections.Counter[str] = collections.Counter()
        self.machine: AgentMachine | None = None
        self.registrations = 0
        self.runs_finished = 0
        self.exit_reason = ""
        self.on_solve: Callable[[str, float], None] | None = None  # (solver status, Tlo s) after each solve (observe/)
        self._addr: Address | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._transport: DatagramSocket | None = None
        self._sender: ImpairedSender | None = None
        self._timer: DeadlineTimer | None = None
        self._done = asyncio.Event()
        self._wall_minus_mono_s = 0.0
        self._build_token = 0
        self._build_started = 0.0
        self._solve_token = 0
        self._applied: tuple[int, ApplySetpoints] | None = None
        self._hooks: set[asyncio.Future[None]] = set()
        self._resolved_at = 0.0
        self._resolving: asyncio.Task[None] | None = None
        self._unanswered_since: float | None = None  # loop time of the first Hello since the last answer
        self._unanswered_hellos = 0
        self._no_answer_logged_at: float | None = None

    # -- lifecycle -------------------------------------------------------------------------------
    async def run(self) -> str:
        """Register, serve runs, return the reason the agent stopped ("shutdown: <reason>" or "stopped")."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        host, port = self.coordinator
        try:
            self._addr = await resolve_udp(host, port)
        except OSError as exc:
            raise OSError(exc.errno, f"cannot resolve the coordinator's address {host}:{port}: "
                                     f"{exc.strerror or exc}") from None
        self._resolved_at = loop.time()
        self.codec.set_peer_address(COORDINATOR, self._addr)
        family = socket.AF_INET6 if len(self._addr) == 4 else socket.AF_INET
        start_s = loop.time()
        if self.schedule_origin_wall_s is not None:
            ago_s = time.time() - self.schedule_origin_wall_s
            start_s -= ago_s
            self.log(f"area {self.area}: impairment schedules count from wall time {self.schedule_origin_wall_s:.6f} "
                     f"({ago_s:.3f} s ago)")
        self._sender = ImpairedSender(loop, start_s=start_s, rng=self.rng)
        request_short_slice()  # this thread answers datagrams and releases the delay line; the solver's does not
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"extods-area{self.area}",
                                                           initializer=default_slice)
        try:
            try:
                sock = udp_socket(family)
                try:
                    sock.bind(("::" if family == socket.AF_INET6 else "0.0.0.0", 0))
                except OSError:
                    sock.close()
                    raise
            except OSError as exc:
                raise OSError(exc.errno, f"cannot open a UDP socket: {exc.strerror or exc}") from None
            transport = DatagramSocket(loop, sock, self.datagram_received, self._socket_error)
            self._transport = transport
            enlarge_receive_buffer(transport)
            self._sender.attach(transport)
            self._timer = DeadlineTimer(loop, self._on_timer)
            self._wall_minus_mono_s = time.time() - loop.time() + self.clock_offset_s
            self._new_machine()
            await self._done.wait()
            await self._sender.flush(1.0)
            if self._hooks:  # let the last setpoints reach the inverters before leaving
                await asyncio.wait(set(self._hooks), timeout=HOOK_TIMEOUT_S)
        finally:
            if self._timer is not None:
                self._timer.cancel()
            if self._sender is not None:
                self._sender.cancel_pending()
            if self._transport is not None:
                self._transport.close()
            self._pool.shutdown(wait=False, cancel_futures=True)
        return self.exit_reason or "stopped"

    @property
    def local_address(self) -> tuple | None:
        """The agent's own (host, port), once its socket is open."""
        return None if self._transport is None else self._transport.get_extra_info("sockname")

    def stop(self, reason: str = "stopped") -> None:
        """Leave ``run`` (e.g. on SIGTERM)."""
        if not self.exit_reason:
            self.exit_reason = reason
        self._done.set()

    def _new_machine(self) -> None:
        assert self._loop is not None
        self.machine = AgentMachine(
            self.area,
            nonce=make_nonce(),
            agent_version=f"extods {__version__}",
            wall_minus_mono_s=self._wall_minus_mono_s,
            hello_interval_s=self.hello_interval_s,
            silence_s=self.silence_s,
        )
        self._applied = None
        self._build_token += 1  # results of work for an earlier machine are dropped
        self._solve_token += 1
        self.codec.close_session(COORDINATOR)
        self._call(lambda m, now: m.start(now))

    # -- inputs ----------------------------------------------------------------------------------
    @property
    def receive_stamps(self) -> str:
        """"kernel" (SO_TIMESTAMPNS) or "read": how this agent stamps receipts (t2), once its socket is open."""
        return self._transport.stamping if self._transport is not None else "read"

    def _socket_error(self, exc: OSError) -> None:  # e.g. "connection refused": no coordinator yet
        self.counters["socket_error"] += 1

    def datagram_received(self, data: bytes, addr: Address, received: float | None = None) -> None:
        """One datagram, received at ``received`` (loop clock; None: now). Nothing raised here ever leaves."""
        if self._done.is_set():
            return
        try:
            assert self._loop is not None
            if received is None:
                received = self._loop.time()  # the receipt (t2 of a broadcast), before the tag check
            got = self.codec.decode(data, now=received, addr=addr)
            if got is None:
                if self.codec.drops["old_version"] == 1 and not self.counters["old_version_logged"]:
                    self.counters["old_version_logged"] = 1
                    log.warning("area %d: dropped a datagram of an older protocol version (%d) from %s:%s: this "
                                "agent speaks version %d: upgrade the coordinator; further ones are only counted",
                                self.area, data[2], *addr[:2], VERSION)
                return
            self._unanswered_since = None  # an authenticated answer: key and address are right
            self._no_answer_logged_at = None
            self._call(lambda m, now: m.on_message(now, got.message, new_session=got.new_session), now=received)
        except Exception as exc:  # a bug must not kill the receive path
            note_receive_error(self.counters, log, addr, exc)

    def _on_timer(self, now: float) -> None:
        self._call(lambda m, _now: m.on_timer(now))

    def _call(self, fn: Callable[[AgentMachine, float], list[Action]], now: float | None = None) -> None:
        """Call into the machine (at ``now``, default the loop's time), run its actions, re-arm its timer."""
        machine = self.machine
        assert machine is not None and self._loop is not None
        try:
            actions = fn(machine, self._loop.time() if now is None else now)
            self._execute(machine, actions)
        except Exception as exc:  # never a traceback out of a callback: count, log once, carry on
            self.counters["internal_error"] += 1
            if self.counters["internal_error"] == 1:
                log.warning("area %d: internal error (further ones only counted): %s", self.area, exc,
                            exc_info=log.isEnabledFor(logging.DEBUG))
        if self.machine is machine and self._timer is not None and not self._done.is_set():
            self._timer.arm(machine.next_deadline())

    def _execute(self, machine: AgentMachine, actions: list[Action]) -> None:
        for action in actions:
            if isinstance(action, Send):
                self._send(action)
            elif isinstance(action, OpenSession):
                self.codec.open_session(COORDINATOR, action.nonce_a, action.nonce_c, pending=action.pending)
                self.counters["sessions"] += 1
            elif isinstance(action, CancelPending):
                self.codec.cancel_pending(COORDINATOR)
            elif isinstance(action, StartSolve):
                self._start_solve(action)
            elif isinstance(action, BuildArea):
                self._start_build(action)
            elif isinstance(action, UpdateArea):
                self._start_update(action)
            elif isinstance(action, Measure):
                self._start_measure(action)
            elif isinstance(action, ApplySetpoints):
                self._apply(action)
            elif isinstance(action, Stop):
                self._stopped(action.reason)
                return

    def drop_counts(self) -> tuple[tuple[str, int], ...]:
        """This agent's codec drop counters, non-zero ones, at most MAX_DROP_REASONS (the largest)."""
        counts = sorted(((str(r), int(n)) for r, n in self.codec.drops.items() if n), key=lambda rn: (-rn[1], rn[0]))
        return tuple(sorted(counts[:MAX_DROP_REASONS]))

    def _send(self, send: Send) -> None:
        assert self._sender is not None and self._addr is not None and self._loop is not None
        message = outgoing(send, self._loop.time())  # a stamped message (t3) takes its stamp now, right before the send
        if isinstance(message, SetpointsAck):  # the coordinator reports the agents' drops in summary.json
            message = replace(message, drops=self.drop_counts())
        elif isinstance(message, LocalUpdate) and self.kpi is not None:  # a copy under a lock: never waits
            message = replace(message, kpi=self.kpi())
        try:
            datagrams = self.codec.encode_datagrams(message, to=COORDINATOR, iteration=send.iteration)
        except ValueError:
            self.counters["encode_error"] += 1
            log.warning("cannot encode %s", type(send.message).__name__, exc_info=log.isEnabledFor(logging.DEBUG))
            return
        for data in datagrams:  # one, or the fragments of a message over the datagram limit
            self._sender.send(data, self._addr, self.uplink)
        if isinstance(message, Hello):
            self._note_hello(self._loop.time())
        if isinstance(send.message, Hello) and self._resolving is None and (
                self._loop.time() - self._resolved_at > RESOLVE_EVERY_S):
            # looking for a coordinator: its name may point elsewhere by now (a moved server, new DHCP lease)
            self._resolving = self._loop.create_task(self._refresh_address())

    def _note_hello(self, now: float) -> None:
        """Count Hellos without an answer; after ``no_answer_log_s`` of them say so, then as often again."""
        if self._unanswered_since is None:
            self._unanswered_since = now
            self._unanswered_hellos = 0
        self._unanswered_hellos += 1
        waited = now - self._unanswered_since
        if waited < self.no_answer_log_s:
            return
        if self._no_answer_logged_at is not None and now - self._no_answer_logged_at < self.no_answer_log_s:
            return
        self._no_answer_logged_at = now
        self.counters["no_answer_logged"] += 1
        host, port = self.coordinator
        where = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
        self.log(f"area {self.area}: no answer from {where} after {waited:.0f} s (wrong key or address?); "
                 f"{self._unanswered_hellos} Hellos sent")

    async def _refresh_address(self) -> None:
        assert self._loop is not None
        try:
            addr = await resolve_udp(*self.coordinator)
            if len(addr) == len(self._addr or ()):  # same address family as the socket
                if addr != self._addr:
                    self.counters["coordinator_moved"] += 1
                self._addr = addr
                self.codec.set_peer_address(COORDINATOR, addr)
        except OSError:
            self.counters["resolve_error"] += 1
        finally:
            self._resolved_at = self._loop.time()
            self._resolving = None

    # -- work in the thread ----------------------------------------------------------------------
    def _start_build(self, action: BuildArea) -> None:
        assert self._loop is not None and self._pool is not None
        self._build_token += 1
        token = self._build_token
        self._build_started = time.perf_counter()
        fut = self._loop.run_in_executor(self._pool, self.worker.build, action.payload)
        fut.add_done_callback(lambda f: self._built(token, f))

    def _built(self, token: int, fut: asyncio.Future[str | None]) -> None:
        if token != self._build_token or self._done.is_set() or fut.cancelled():
            return
        try:
            error = fut.result()
        except Exception as exc:  # AreaWorker.build catches everything, but be sure
            error = f"{type(exc).__name__}: {exc}"
        build_ms = 1000 * (time.perf_counter() - self._build_started)
        infeasible = self.worker.build_infeasible
        self._call(lambda m, now: m.area_built(now, ok=error is None, error=error or "", infeasible=infeasible))
        if error is not None:
            self.log(f"area {self.area}: cannot build the area problem: {error}")
            return
        self.registrations += 1
        config = self.worker.config
        age = process_age_s()
        age_txt = f", {age:.3f} s after process start" if age is not None else ""
        buses = len(config.payload.buses) if config is not None else 0
        shared = len(config.payload.shared_keys) if config is not None else 0
        host, port = self.coordinator
        self.log(f"area {self.area}: registered with {host}:{port} (session {self.codec.session_id():016x}); "
                 f"area problem: {buses} buses, {shared} shared values, built in {build_ms:.1f} ms{age_txt}; "
                 f"receipts stamped at the {'kernel' if self.receive_stamps == 'kernel' else 'read'}")

    def _start_update(self, action: UpdateArea) -> None:
        """A period's data, applied in the worker thread (after any solve queued there: one thread)."""
        assert self._loop is not None and self._pool is not None
        token = self._build_token
        fut = self._loop.run_in_executor(self._pool, self.worker.update, action.payload)
        fut.add_done_callback(lambda f: self._updated(token, action, f))

    def _updated(self, token: int, action: UpdateArea, fut: asyncio.Future[str | None]) -> None:
        if token != self._build_token or self._done.is_set() or fut.cancelled():
            return
        try:
            error = fut.result()
        except Exception as exc:  # AreaWorker.update catches everything, but be sure
            error = f"{type(exc).__name__}: {exc}"
        if error is not None:
            self.log(f"area {self.area}: cannot apply the data of period {action.period}: {error}")
        self._call(lambda m, now: m.area_updated(now, action.period, ok=error is None, error=error or ""))

    def _start_measure(self, action: Measure) -> None:
        """The measurement hook in the worker thread (reading a meter may take a while); no hook: nothing."""
        assert self._loop is not None and self._pool is not None
        token = self._build_token
        config = self.worker.config
        if self.measure is None or config is None:
            self._call(lambda m, now: m.measured(now, action.period, b""))
            return

        def work() -> bytes:
            assert self.measure is not None
            return self.measure(config.feeder, action.period, action.t_start, action.period_s)

        fut = self._loop.run_in_executor(self._pool, work)
        fut.add_done_callback(lambda f: self._measured(token, action, f))

    def _measured(self, token: int, action: Measure, fut: asyncio.Future[bytes]) -> None:
        if token != self._build_token or self._done.is_set() or fut.cancelled():
            return
        try:
            data = fut.result()
        except Exception as exc:  # a failing meter: nothing measured, the coordinator's profile stands
            self.counters["measure_error"] += 1
            self.log(f"area {self.area}: measurement hook failed for period {action.period}: "
                     f"{type(exc).__name__}: {exc}")
            data = b""
        self._call(lambda m, now: m.measured(now, action.period, data))

    def _start_solve(self, action: StartSolve) -> None:
        assert self._loop is not None and self._pool is not None
        self._solve_token += 1
        token = self._solve_token
        target = float(self.compute.sample(self.rng)) if self.compute is not None else None
        fut = self._loop.run_in_executor(self._pool, timed_solve, self.worker, action.tau, action.lam, target,
                                         action.rho, action.curvature)
        fut.add_done_callback(lambda f: self._solved(token, action, f))

    def _solved(self, token: int, action: StartSolve, fut: asyncio.Future[SolveResult]) -> None:
        if token != self._solve_token or self._done.is_set() or fut.cancelled():
            return
        try:
            res = fut.result()
            sol = res.output.solution
            gamma, objective, status, t_lo, pv = sol.gamma, sol.objective, sol.status, res.t_lo_s, res.output.pv
            # ALADIN's answer only when there is one: a solve hook for (gamma, ...) alone keeps working
            answer = {} if res.output.gradient is None else {
                "gradient": res.output.gradient, "curvature": res.output.curvature, "active_set": res.output.active_set}
        except Exception as exc:  # report a failed solve; the coordinator keeps the area's previous gamma
            self.counters["solve_error"] += 1
            log.warning("area %d: solve for iteration %d failed: %s", self.area, action.iteration, exc)
            gamma, objective, status, t_lo, pv = np.array(action.tau), math.nan, "Error", 0.0, None
            answer = {}
        if not np.all(np.isfinite(gamma)):
            gamma = np.array(action.tau)  # what a failed solve reports; the status says it failed
        if self.on_solve is not None:
            self.on_solve(str(status), t_lo)
        self._call(lambda m, now: m.solve_finished(now, gamma=gamma, objective=objective, status=status,
                                                  t_lo_s=t_lo, pv=pv, **answer))

    # -- the end of a run ------------------------------------------------------------------------
    def _apply(self, action: ApplySetpoints) -> None:
        """Hand the setpoints to the hook in the worker thread (writing to inverters may take a while): once per
        run, and in operation once per period (``action.period``), whether or not they changed."""
        key = (self.codec.session_id(), action)
        if self._applied == key:  # the coordinator resends until it has our ack (the machine drops those too)
            return
        self._applied = key
        assert self._loop is not None and self._pool is not None
        fut = self._loop.run_in_executor(self._pool, self.hook, self.area, action)
        self._hooks.add(fut)
        fut.add_done_callback(self._hook_done)

    def _hook_done(self, fut: asyncio.Future[None]) -> None:
        self._hooks.discard(fut)
        if fut.cancelled():
            return
        exc = fut.exception()
        if exc is not None:  # the run's result is acknowledged all the same; the operator sees the error
            self.counters["hook_error"] += 1
            self.log(f"area {self.area}: setpoint hook failed: {type(exc).__name__}: {exc}")

    def _stopped(self, reason: str) -> None:
        self.runs_finished += 1
        if self.stay:
            self.log(f"area {self.area}: coordinator ended the run ({reason}); waiting for the next one")
            self._new_machine()
            return
        self.exit_reason = f"shutdown: {reason}"
        self._done.set()
