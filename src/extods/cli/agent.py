"""``extods-agent``: one area's local controller, as run on a Raspberry Pi next to the feeder area.

It needs nothing but its key file and the coordinator's address: the area's problem arrives over the
network. It prints a line once registered, logs the final setpoints (and writes them with
--setpoints-out), and exits after the coordinator's Shutdown unless --stay is given. It finds a
restarted coordinator by itself (it says Hello again after a silence).

Kept light on purpose: importing this module pulls in numpy, scipy, clarabel and pydantic, but not
opendssdirect, scikit-learn, matplotlib or cvxpy (tests/test_live.py checks it, and
tests/test_light_install.py runs it from the base package, installed without extods[server]).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import os
import signal
import sys
from collections.abc import Sequence
from typing import Any

from extods.cli.agent_base import PROG, AgentUsageError, say
from extods.cli.multi_agent import main_multi
from extods.cli.observe_flags import add_observe_args, observing, wanted
from extods.errors import ExtodsError, InputError
from extods.observe.agent import AgentObserver


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` or ``[IPv6]:PORT`` -> (host, port); InputError with one line otherwise."""
    host, sep, port_txt = text.rpartition(":")
    if not sep or not host:
        raise InputError(f"--coordinator {text!r}: expected HOST:PORT")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        port = int(port_txt)
    except ValueError:
        raise InputError(f"--coordinator {text!r}: port {port_txt!r} is not a number") from None
    if not 1 <= port <= 65535:
        raise InputError(f"--coordinator {text!r}: port {port} is outside 1..65535")
    return host, port


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--area", type=int, help="this agent's area number (1..N)")
    which.add_argument("--areas", metavar="LIST",
                       help="several areas in one process, e.g. 1-20 or 1-3,7,9-10 (keys from --key-dir)")
    p.add_argument("--coordinator", required=True, metavar="HOST:PORT", help="the coordinator's UDP address")
    p.add_argument("--key-file", help="this area's link key (extods keys writes area-N.key)")
    p.add_argument("--key-dir", help="folder of area-N.key files (instead of --key-file; needed for --areas)")
    p.add_argument("--impairment", help="impairment TOML: this area's uplink, compute time and clock offset apply")
    p.add_argument("--setpoints-out", metavar="CSV", help="write the final setpoints to this CSV file")
    p.add_argument("--profile", metavar="CSV",
                   help="continuous operation: the local profile file the measurement hook reads (docs/operation.md)")
    p.add_argument("--stay", action="store_true", help="after a run, wait for the next one instead of exiting")
    p.add_argument("--seed", type=int, help="seed of the impairment's random draws (default: random)")
    p.add_argument("--hello-interval", type=float, default=1.0, metavar="S",
                   help="seconds between Hellos while unregistered (default 1)")
    p.add_argument("--silence", type=float, default=10.0, metavar="S",
                   help="say Hello again after S seconds without a word from the coordinator (default 10)")
    p.add_argument("--impairment-origin", type=float, metavar="UNIX_S",
                   help="wall time (seconds since the epoch) the impairment's schedules count from, e.g. the "
                        "coordinator's start (extods run passes it; default: this agent's start)")
    p.add_argument("--no-answer-log", type=float, default=60.0, metavar="S",
                   help="after S seconds of Hellos without an answer log 'no answer from HOST:PORT', then every "
                        "S seconds (default 60)")
    p.add_argument("--max-datagram-bytes", type=int, default=1200, metavar="BYTES",
                   help="the largest datagram this agent sends; a larger message goes in fragments (default 1200; "
                        "docs/protocol.md section 18)")
    p.add_argument("--exit-with-parent", type=int, metavar="PID",
                   help="exit when process PID (the launcher that started this agent) ends, even by SIGKILL")
    p.add_argument("--kpi-cmd", metavar="CMD",
                   help="a command that prints the modem's radio KPIs as JSON (e.g. \"mmcli -m 0 --signal-get "
                        "--output-json\"), run every --kpi-interval s in a thread; the latest values go with "
                        "every update (docs/deploy.md, Radio KPIs)")
    p.add_argument("--kpi-interval", type=float, default=5.0, metavar="S",
                   help="seconds between two runs of --kpi-cmd (also its timeout; default 5)")
    p.add_argument("--log-format", choices=("text", "json"), default="text",
                   help="text (default: human-readable lines) or json (one object per line: time, level, area, "
                        "event; for journald and log shippers)")
    p.add_argument("--quiet", action="store_true", help="only errors, the registration line and 'no answer' lines")
    p.add_argument("--verbose", action="store_true", help="debug logging (with tracebacks of internal errors)")
    add_observe_args(p)  # --metrics, --status, --status-token (one agent: --area)
    return p


def agent_from_args(args: argparse.Namespace):  # -> LiveAgent
    from extods.net.agent import CsvSetpointHook, LiveAgent
    from extods.wire.keys import KeyFileError, load_key

    if not 1 <= args.area < 65536:
        raise AgentUsageError(f"--area {args.area}: area numbers are 1..65535")
    if args.key_file is None:
        if args.key_dir is None:
            raise AgentUsageError("no link key: give --key-file FILE or --key-dir DIR (with area-N.key)")
        from extods.net.keys import key_path

        args.key_file = str(key_path(args.key_dir, args.area))
    for name in ("hello_interval", "silence", "no_answer_log"):
        value = getattr(args, name)
        if not value > 0:
            raise AgentUsageError(f"--{name.replace('_', '-')} {value}: must be > 0")
    from extods.wire.fragments import MIN_MAX_DATAGRAM_BYTES

    if not MIN_MAX_DATAGRAM_BYTES <= args.max_datagram_bytes <= 65507:
        raise AgentUsageError(f"--max-datagram-bytes {args.max_datagram_bytes}: must be "
                              f"{MIN_MAX_DATAGRAM_BYTES}..65507")
    origin = args.impairment_origin
    if origin is not None and not (math.isfinite(origin) and origin >= 0):
        raise AgentUsageError(f"--impairment-origin {origin}: must be a finite wall time in seconds >= 0")
    try:
        coordinator = parse_address(args.coordinator)
    except ExtodsError as exc:
        raise AgentUsageError(str(exc)) from None
    try:
        key = load_key(args.key_file)
    except KeyFileError as exc:
        raise AgentUsageError(str(exc)) from None
    impairment = None
    if args.impairment:
        from extods.impairment import load_impairment

        try:
            impairment = load_impairment(args.impairment)
            impairment.settings(args.area)
        except ExtodsError as exc:
            raise AgentUsageError(str(exc).splitlines()[0]) from None
    log_fn = (lambda line: None) if args.quiet else say

    def registered_or_log(line: str) -> None:
        if args.quiet and (": registered with " in line or ": no answer from " in line):
            say(line)
        else:
            log_fn(line)

    hook = CsvSetpointHook(args.setpoints_out, log_fn=registered_or_log)
    measure = None
    if args.profile:
        from extods.operation.measure import CsvMeasurement

        if not os.path.isfile(args.profile):
            raise AgentUsageError(f"--profile {args.profile}: no such file")
        measure = CsvMeasurement(args.profile)
    return LiveAgent(args.area, key, coordinator, impairment=impairment, seed=args.seed, hook=hook, stay=args.stay,
                     hello_interval_s=args.hello_interval, silence_s=args.silence,
                     no_answer_log_s=args.no_answer_log, log_fn=registered_or_log, schedule_origin_wall_s=origin,
                     measure=measure, kpi=kpi_source(args), max_send_bytes=args.max_datagram_bytes)


def kpi_source(args: argparse.Namespace):  # -> Callable[[], tuple] | None
    """The latest radio KPIs of ``--kpi-cmd`` (a started KpiPoller's ``latest``), or None without it. The
    agents of one process (``--areas``) share one modem, so they share one poller."""
    if not getattr(args, "kpi_cmd", None):
        return None
    from extods.area.kpi import KpiPoller

    key = (args.kpi_cmd, args.kpi_interval)
    if key not in _KPI_POLLERS:
        try:
            poller = KpiPoller(args.kpi_cmd, interval_s=args.kpi_interval, warn=lambda line: say(f"warning: {line}"))
        except ValueError as exc:
            raise AgentUsageError(str(exc)) from None
        _KPI_POLLERS[key] = poller.start()
    return _KPI_POLLERS[key].latest


_KPI_POLLERS: dict[tuple[str, float], Any] = {}


# exit status after a signal: SIGTERM is the service manager's normal stop (0); Ctrl-C and SIGHUP as a shell's
SIGNAL_EXIT = {"SIGTERM": 0, "SIGINT": 130, "SIGHUP": 129}
PARENT_CHECK_S = 1.0


async def _watch_parent(agent, parent_pid: int) -> None:  # agent: LiveAgent
    """The fallback of the parent-death signal: look once a second whether the launcher is still there."""
    from extods.net.launch import parent_alive

    while parent_alive(parent_pid):
        await asyncio.sleep(PARENT_CHECK_S)
    agent.stop("launcher gone")


async def _serve(agent, parent_pid: int | None, observer=None) -> str:  # agent: LiveAgent
    loop = asyncio.get_running_loop()
    if observer is not None:  # --metrics / --status
        observer.attach(agent)
    from extods.cli.signals import HANDLED, signal_name

    for sig in HANDLED:  # SIGINT, SIGTERM, SIGHUP, whatever the process inherited (SIG_IGN too)
        with contextlib.suppress(NotImplementedError, RuntimeError):  # not on this platform / not the main thread
            loop.add_signal_handler(sig, agent.stop, signal_name(sig))
    watcher = loop.create_task(_watch_parent(agent, parent_pid)) if parent_pid is not None else None
    feeder = loop.create_task(_feed_kpis(agent, observer)) if observer is not None and agent.kpi else None
    try:
        return await agent.run()
    finally:
        for task in (watcher, feeder):
            if task is not None:
                task.cancel()


KPI_FEED_S = 1.0


async def _feed_kpis(agent, observer) -> None:  # agent: LiveAgent, observer: AgentObserver
    """--kpi-cmd with --metrics/--status: the poller's latest numeric KPIs to the observer once a second."""
    while True:
        observer.set_kpis({name: value for name, value in agent.kpi() if isinstance(value, float)})
        await asyncio.sleep(KPI_FEED_S)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from extods.cli.logs import install, restore

    streams = install(args.log_format, PROG, level=logging.DEBUG if args.verbose else logging.WARNING)
    try:
        return _run_agent(args)
    finally:
        restore(streams)


def _run_agent(args: argparse.Namespace) -> int:
    if args.exit_with_parent is not None:
        from extods.net.launch import parent_alive, set_parent_death_signal

        set_parent_death_signal(signal.SIGTERM)  # Linux: SIGTERM when the launcher ends, even by SIGKILL
        if not parent_alive(args.exit_with_parent):  # it ended before the line above
            print(f"{PROG}: error: the launcher (pid {args.exit_with_parent}) is gone", file=sys.stderr)
            return 1

    if args.areas is not None and wanted(args):
        print(f"{PROG}: error: --metrics/--status watch one agent: give --area N (one process per area)",
              file=sys.stderr)
        return 2
    if args.areas is not None:  # several agents in one process (extods.cli.multi_agent)
        return main_multi(args, agent_from_args)
    try:
        agent = agent_from_args(args)
        from extods.net.agent import peak_rss_kib
        from extods.net.loop import run

        # hand the GIL to the event loop quickly while the solver thread runs, so receive stamps stay exact
        sys.setswitchinterval(0.0005)
        with observing(args, PROG, lambda metrics: AgentObserver(args.area, metrics=metrics),
                       error=AgentUsageError) as observer:
            say(f"area {args.area}: contacting the coordinator at {args.coordinator}")
            reason = run(_serve(agent, args.exit_with_parent, observer))
            if observer is not None and reason in SIGNAL_EXIT:
                observer.stopped_by_signal = True
    except AgentUsageError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        from extods.cli.common import server_module_missing

        message = server_module_missing(exc)
        if message is None:
            raise
        print(f"{PROG}: error: {message}", file=sys.stderr)
        return 2
    except OSError as exc:  # cannot resolve the coordinator or open a socket (the message says which)
        print(f"{PROG}: error: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # a signal before the event loop took them over
        name = str(exc) or "SIGINT"
        print(f"{PROG}: interrupted ({name})", file=sys.stderr)
        return SIGNAL_EXIT.get(name, 130)
    rss = peak_rss_kib()
    rss_txt = f", peak RSS {rss / 1024:.1f} MiB" if rss else ""
    drops = ", ".join(f"{k} {v}" for k, v in sorted(agent.codec.drops.items()) if v) or "none"
    say(f"area {args.area}: exiting ({reason}); {agent.registrations} registration(s), dropped datagrams: "
         f"{drops}{rss_txt}")
    return 1 if reason == "launcher gone" else SIGNAL_EXIT.get(reason, 0)


if __name__ == "__main__":
    sys.exit(main())
