"""``extods run`` (a whole live run on this machine) and ``extods keys`` (link keys for a deployment).

``extods run`` is the main job on one machine: it generates the run's keys (DIR/keys), starts the
coordinator in this process on a free UDP port of 127.0.0.1 and one ``extods-agent`` process per area,
shows progress, collects the results in DIR and stops every process it started, also on Ctrl-C or an
error (each agent's process group is killed). Exit status as ``extods-coordinator``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import re
import signal
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from extods.cli import signals
from extods.cli.common import positive_int, result_dir, usage_error
from extods.cli.coordinator import LiveSetup, add_live_args, prepare_live, report, run_live
from extods.cli.model_cmds import case_config, case_feeder
from extods.cli.observe_flags import coordinator_observing
from extods.cli.signals import signal_name
from extods.errors import ExtodsError
from extods.net.loop import os_reason

AGENT_EXIT_GRACE_S = 5.0
INTERRUPT_GRACE_S = 1.0  # an interrupted run SIGTERMs its agents and SIGKILLs those still there after this


def _plot(out: Path) -> None:
    """Figures of the run, if this build has them (extods.plots.plot_run)."""
    try:
        from extods.plots import plot_run  # type: ignore[attr-defined]
    except ImportError:
        return
    try:
        written = plot_run(out)
    except Exception as exc:  # figures are a bonus; the run's result stands without them
        print(f"extods run: warning: no figures: {type(exc).__name__}: {exc}", file=sys.stderr)
        return
    if written:
        print(f"{len(written)} figures -> {Path(written[0]).parent}")


async def _watch_agents(node: Any, agents: Any, logs: Path, parent_pid: int | None = None) -> None:
    """End the run early when an agent process dies with an error (it would never register), or when the
    launcher of this run (``--exit-with-parent``) is gone and no parent-death signal came."""
    from extods.net.launch import parent_alive

    while not node.done:
        await asyncio.sleep(0.25)
        if parent_pid is not None and not parent_alive(parent_pid):
            node.interrupt("the end of its launcher")
            return
        failed = agents.failed()
        if failed and not node.done:
            area, rc = failed[0]
            node.abort(f"the agent of area {area} exited with status {rc} (see {logs / f'agent-{area}.log'})")


_PEAK_RSS = re.compile(r"area (\d+): exiting .*peak RSS ([0-9.]+) MiB")
_REGISTERED = re.compile(r"area (\d+): registered with .*?, ([0-9.]+) s after process start")


def agent_resources(logs: dict[int, str]) -> dict[str, dict[str, float]]:
    """Per area, from the agents' logs: ``agent_peak_rss_mib`` (the agent process's VmHWM, which it logs
    when it exits) and ``agent_startup_s`` (its first registration, seconds after its process started).
    An area whose agent logged neither is left out (e.g. an agent that was killed)."""
    rss: dict[str, float] = {}
    startup: dict[str, float] = {}
    for area, text in logs.items():
        for m in _PEAK_RSS.finditer(text):
            if int(m.group(1)) == area:
                rss[str(area)] = float(m.group(2))
        for m in _REGISTERED.finditer(text):
            if int(m.group(1)) == area and str(area) not in startup:
                startup[str(area)] = float(m.group(2))
    return {"agent_peak_rss_mib": rss, "agent_startup_s": startup}


def _add_resources(out: Path, summary: dict[str, Any], agents: Any) -> None:
    """summary.json gains the agents' peak RSS and start-up times and this process's (the coordinator's)
    peak RSS, once the agents have exited and logged them."""
    from extods.net.agent import peak_rss_kib
    from extods.results.writer import write_json

    summary.update(agent_resources({a: c.log_text() for a, c in agents.children.items()}))
    rss = peak_rss_kib()
    summary["coordinator_peak_rss_mib"] = None if rss is None else rss / 1024
    if (out / "summary.json").exists():
        write_json(out / "summary.json", summary)


@dataclass
class LocalRun:
    """A finished local run: its summary and the agent processes it started (ended by then)."""

    summary: dict[str, Any]
    agents: Any  # LocalAgents
    out: Path


def run_local(setup: LiveSetup, out: Path, *, quiet: bool = True, label: str = "run",
              parent_pid: int | None = None, observer: Any = None) -> LocalRun:
    """Keys in out/keys, the coordinator in this process on 127.0.0.1, one agent process per area.

    Every agent started is stopped before this returns, however the run ends: a signal (once
    ``signals.install`` ran) ends the run in order and summary.json says "interrupted"; the agents are
    then stopped at once (SIGTERM, SIGKILL after ``INTERRUPT_GRACE_S``). Each agent also exits by itself
    if this process dies (``--exit-with-parent``).
    """
    from extods.net.keys import key_path, write_area_keys
    from extods.net.launch import LocalAgents, agent_command
    from extods.results.writer import write_json
    from extods.runtime.live_run import interrupted_summary

    areas = sorted(setup.case.payloads)
    key_dir, logs = out / "keys", out / "logs"
    agents = LocalAgents()
    watchers: list[asyncio.Task[None]] = []  # a reference keeps the task alive

    def on_listening(node: Any) -> None:
        host, port = node.address
        if not quiet:
            print(f"extods run: coordinator on udp {host}:{port}; starting {len(areas)} agents (logs in {logs})",
                  flush=True)
        try:
            for a in areas:
                cmd = agent_command(a, f"{host}:{port}", key_path(key_dir, a), impairment=setup.impairment_path,
                                    setpoints_out=out / "agents" / f"area-{a}-setpoints.csv",
                                    seed=setup.seed * 1000 + a, max_datagram_bytes=node.codec.max_send_bytes,
                                    impairment_origin_wall_s=node.schedule_origin_wall_s if setup.impairment_path
                                    else None)
                try:
                    agents.start(a, cmd, log_path=logs / f"agent-{a}.log")
                except OSError as exc:
                    node.abort(f"cannot start the agent of area {a}: {os_reason(exc)}")
                    return
        finally:
            if not quiet and agents.children:
                print("extods run: agent pids: " + ", ".join(f"area {a} pid {c.pid}"
                                                             for a, c in sorted(agents.children.items())), flush=True)
        watchers.append(asyncio.get_running_loop().create_task(_watch_agents(node, agents, logs, parent_pid)))

    try:
        try:
            (out / "summary.json").unlink()  # from an earlier run in this folder
        except (FileNotFoundError, NotADirectoryError):
            pass  # none there (or --out is no folder: said below)
        except OSError as exc:
            raise usage_error(f"cannot remove the earlier {out / 'summary.json'}: {os_reason(exc)}") from None
        try:
            keys = write_area_keys(key_dir, areas, overwrite=True)
        except OSError as exc:
            raise usage_error(f"--out {out}: cannot write keys: {os_reason(exc)}") from None
        summary = run_live(setup, keys, host="127.0.0.1", port=0, out=out, quiet=quiet, on_listening=on_listening,
                           label=label, observer=observer)
        if signals.received() is None:
            agents.wait_all(AGENT_EXIT_GRACE_S)  # they leave after the coordinator's Shutdown
            _add_resources(out, summary, agents)
    except signals.Interrupted as exc:
        if out.is_dir() and not (out / "summary.json").exists():  # none of an earlier run: removed above
            with contextlib.suppress(OSError):  # the interruption is what gets reported
                write_json(out / "summary.json", interrupted_summary(setup.case, setup.policy,
                                                                     signal_name(exc.signum), seed=setup.seed))
        raise
    finally:
        agents.stop_all(grace_s=INTERRUPT_GRACE_S if signals.received() is not None else 3.0)
    return LocalRun(summary, agents, out)


def cmd_run(args: argparse.Namespace) -> int:
    if args.exit_with_parent is not None:  # started by a sweep: leave with it, however it ends
        from extods.net.launch import parent_alive, set_parent_death_signal

        set_parent_death_signal(signal.SIGTERM)  # Linux: SIGTERM when the launcher ends, even by SIGKILL
        if not parent_alive(args.exit_with_parent):
            raise usage_error(f"--exit-with-parent {args.exit_with_parent}: that process is gone")
    setup = prepare_live(args)
    out = result_dir(args.out)
    with coordinator_observing(args, "extods run", out, label=setup.cfg.name) as observer:
        result = run_local(setup, out, quiet=args.quiet, parent_pid=args.exit_with_parent, observer=observer)
        code = report(result.summary, out, "extods run")
        if not args.no_plots and not signals.received():
            _plot(out)  # before the status page's last snapshot (--status-linger shows the figures)
    return code


def cmd_keys(args: argparse.Namespace) -> int:
    from extods.net.keys import write_area_keys
    from extods.wire.body import U16

    max_areas = U16 - 1  # an agent's id is a uint16 of the datagram header; 0 is the coordinator

    cfg = case_config(args)
    n = cfg.partition.areas if args.areas is None else args.areas
    if cfg.partition.assignment and args.areas is None:
        n = len(set(cfg.partition.assignment.values()))
    if n > max_areas:
        raise usage_error(f"--areas {n}: the protocol allows at most {max_areas} areas (agent ids 1..{max_areas})")
    feeder = case_feeder(cfg)
    if n > len(feeder.buses):
        raise usage_error(f"--areas {n}: the case's feeder {feeder.name} has {len(feeder.buses)} buses, "
                          f"so at most {len(feeder.buses)} areas")
    try:
        write_area_keys(args.out, range(1, n + 1), overwrite=args.force)
    except FileExistsError as exc:
        raise usage_error(f"{exc}; give --force to replace them") from None
    except (OSError, ExtodsError) as exc:
        raise usage_error(f"--out {args.out}: {exc}") from None
    print(f"{n} key files area-1.key .. area-{n}.key -> {args.out} (copy area-N.key to the agent of area N only)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="a live run on this machine: coordinator plus one agent process per area over UDP")
    add_live_args(p)
    p.add_argument("--out", required=True, help="result folder (keys, logs and the usual result files)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures at the end")
    p.add_argument("--exit-with-parent", type=int, metavar="PID",
                   help="end the run in order (as on SIGTERM) when process PID, its launcher, ends")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("keys", help="generate one link key file per area for a deployment")
    p.add_argument("--config", help="case config (TOML): its number of areas")
    p.add_argument("--feeder", help="a feeder file with the paper's settings, instead of --config")
    p.add_argument("--areas", type=positive_int, help="number of areas (default: the config's)")
    p.add_argument("--out", required=True, help="folder for area-N.key files (mode 0600)")
    p.add_argument("--force", action="store_true", help="replace existing key files")
    p.set_defaults(func=cmd_keys)
