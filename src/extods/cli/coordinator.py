"""``extods-coordinator``: the live coordinator on a UDP port, for agents on other machines.

It partitions the case, waits for one agent per area (the [network] registration timeout; a timeout
names the missing areas), configures them, runs consensus ADMM, sends the final setpoints and writes
the same result files as ``extods sim`` (summary mode "live"). Exit status: 0 converged, 1 not
converged or registration timeout, 2 usage or configuration error.

The pieces shared with ``extods run`` (arguments, case setup, the closing report) live here too.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from extods.case.config import CaseConfig
from extods.cli.common import (
    add_policy_args,
    load_impairment_arg,
    policy_from_args,
    result_dir,
    usage_error,
)
from extods.cli.model_cmds import case_config, prepared_case, print_stopping_rule
from extods.cli.observe_flags import add_observe_args, coordinator_observing
from extods.cli.sim_cmds import add_case_args, print_summary
from extods.errors import ExtodsError
from extods.experiments.progress import RunLine
from extods.protocol.status import RunStatus

PROG = "extods-coordinator"


@dataclass
class LiveSetup:
    """Everything a live run needs that comes from the command line and the case config."""

    cfg: CaseConfig
    case: Any  # PreparedCase
    policy: Any  # ThresholdPolicy
    impairment: Any  # Impairment | None
    impairment_path: Path | None
    seed: int
    max_wall_s: float | None = None


def add_live_args(p: argparse.ArgumentParser) -> None:
    """The arguments ``extods-coordinator`` and ``extods run`` share."""
    add_case_args(p)
    add_policy_args(p)
    p.add_argument("--impairment", help="impairment TOML (delays, loss, compute, clock offsets) applied in user "
                                        "space; live runs use none unless given")
    p.add_argument("--seed", type=int, help="seed of the impairment's random draws (default: the config's)")
    p.add_argument("--max-time", type=float, metavar="S",
                   help="end the run after S seconds of wall time whatever its state (reported as aborted)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    add_observe_args(p)  # --metrics, --status, --status-token


def prepare_live(args: argparse.Namespace) -> LiveSetup:
    """Config, case, policy and impairment of a live run; UsageError (one line) on bad input."""
    cfg = case_config(args)
    if getattr(args, "feeder", None) and getattr(args, "config", None):
        cfg.feeder = str(Path(args.feeder).resolve())
    policy = policy_from_args(cfg, args)
    impairment = load_impairment_arg(args.impairment) if args.impairment else None
    case = prepared_case(cfg, args.areas)
    if impairment is not None:
        try:
            for a in case.payloads:
                impairment.settings(a)
        except ExtodsError as exc:
            raise usage_error(f"{args.impairment}: {exc}") from None
    path = Path(args.impairment).resolve() if args.impairment else None
    max_wall_s = getattr(args, "max_time", None)
    if max_wall_s is not None and not max_wall_s > 0:
        raise usage_error(f"--max-time {max_wall_s}: must be > 0")
    print_stopping_rule(cfg)
    return LiveSetup(cfg, case, policy, impairment, path, args.seed if args.seed is not None else cfg.seed, max_wall_s)


def run_live(setup: LiveSetup, keys: dict[int, bytes], *, host: str, port: int, out: Path, quiet: bool,
             on_listening: Callable[[Any], None] | None = None, label: str = "live",
             observer: Any = None) -> dict[str, Any]:
    """Run the coordinator to the end on the best event loop; returns the summary (files are in ``out``).

    SIGINT, SIGTERM and SIGHUP (once ``signals.install`` ran) end the run in order: the agents are told,
    summary.json says "interrupted". An OSError names what failed (one-line UsageError).
    """
    from extods.cli import signals
    from extods.net.loop import run
    from extods.runtime.live_run import LiveRunError, run_coordinator

    infeasible = infeasible_before_binding(setup, out)
    if infeasible is not None:
        return infeasible
    progress = RunLine(label, quiet=quiet)

    async def coordinate() -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        with contextlib.ExitStack() as stack:
            def on_node(node: Any) -> None:
                stack.enter_context(signals.forward_to(loop, node.interrupt))
                if observer is not None:  # --metrics / --status
                    observer.attach(node)

            return await run_coordinator(setup.case, setup.policy, keys, host=host, port=port,
                                         impairment=setup.impairment, seed=setup.seed, out_dir=out,
                                         progress=progress, on_listening=on_listening, on_node=on_node,
                                         max_wall_s=setup.max_wall_s)

    try:
        summary = run(coordinate())
    except LiveRunError as exc:
        raise usage_error(str(exc)) from None
    finally:
        progress.close()
    return summary


def infeasible_before_binding(setup: LiveSetup, out: Path) -> dict[str, Any] | None:
    """The summary of a case without a feasible point (written to out/summary.json), or None: checked
    before the coordinator binds, so no agent is started or waited for (``case_infeasibility``)."""
    from extods.case.feasibility import case_infeasibility, infeasible_summary
    from extods.results.writer import write_json

    why = case_infeasibility(setup.case)
    if why is None:
        return None
    summary = infeasible_summary("live", setup.case, setup.policy.describe(), why, seed=setup.seed)
    try:
        write_json(out / "summary.json", summary)
    except OSError as exc:
        raise usage_error(f"cannot write {out / 'summary.json'}: {exc.strerror or exc}") from None
    return summary


def report(summary: dict[str, Any], out: Path, prog: str) -> int:
    """Print the run's result; the exit status (0 converged, 1 otherwise)."""
    status = summary["status"]
    ended_early = status in (RunStatus.REGISTRATION_TIMEOUT, RunStatus.ABORTED, RunStatus.INTERRUPTED,
                             RunStatus.INFEASIBLE)
    if ended_early or summary["iterations"] == 0:
        print(f"{prog}: {status}: {summary.get('message') or 'no iteration ran'} -> {out}", file=sys.stderr)
        return 1
    if summary.get("centralized_objective") is not None:
        print_summary(summary, out)
    else:
        objective = summary["objective"]
        print(f"{status} after {summary['iterations']} iterations, T = {summary['total_time_s']:.2f} s, "
              f"objective {'n/a' if objective is None else format(objective, '.6g')} (no centralized optimum) -> {out}")
        if summary.get("message"):
            print(f"  {summary['message']}")
    return 0 if summary["converged"] else 1


def default_out(cfg: CaseConfig) -> Path:
    return Path("results") / f"{cfg.name}-live-{time.strftime('%Y%m%d-%H%M%S')}"


def serve(setup: LiveSetup, args: argparse.Namespace, keys: dict[int, bytes], *, host: str, port: int, out: Path,
          on_listening: Callable[[Any], None], observer: Any = None) -> int:
    """``--serve``: continuous operation with these (externally started) agents, one DOPF per period, until
    ``--periods`` are done or a signal; every finished period is in out/periods.csv (docs/operation.md)."""
    from extods.cli import signals
    from extods.cli.operate_cmds import day_progress, day_settings, end_of_day
    from extods.net.loop import run
    from extods.operation.loop import OperationDay
    from extods.operation.profiles import ProfileError
    from extods.runtime.live_day import operate_coordinator
    from extods.runtime.live_run import LiveRunError

    settings = day_settings(setup.cfg, args)
    try:
        day = OperationDay(setup.case, settings)
    except ProfileError as exc:
        raise usage_error(str(exc)) from None
    result_dir(out)
    realtime = not args.replay

    async def coordinate(on_row: Callable[[Any], None] | None) -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        with contextlib.ExitStack() as stack:
            def on_node(node: Any) -> None:
                stack.enter_context(signals.forward_to(loop, node.interrupt))
                if observer is not None:  # --metrics / --status
                    observer.attach(node, day)

            return await operate_coordinator(setup.case, setup.policy, day, keys, host=host, port=port,
                                             impairment=setup.impairment, seed=setup.seed, out_dir=out,
                                             periods=args.periods, realtime=realtime, on_listening=on_listening,
                                             on_node=on_node, on_period=on_row)

    try:
        with day_progress("serve", args.periods, args.quiet) as on_row:
            summary = run(coordinate(on_row))
    except LiveRunError as exc:
        raise usage_error(str(exc)) from None
    return end_of_day(summary, out, PROG)


def cmd_coordinator(args: argparse.Namespace) -> int:
    from extods.cli.operate_cmds import check_serve_only, day_settings
    from extods.net.keys import load_area_keys
    from extods.wire.keys import KeyFileError

    check_serve_only(args)
    setup = prepare_live(args)
    if args.serve:
        day_settings(setup.cfg, args)  # the day's flags are checked before keys, sockets or files
    cfg = setup.cfg
    areas = sorted(setup.case.payloads)
    key_dir = args.key_dir or (str(cfg.resolve(cfg.network.key_dir)) if cfg.network.key_dir else None)
    if key_dir is None:
        raise usage_error("no link keys: give --key-dir DIR (or [network] key_dir); `extods keys` writes them")
    try:
        keys = load_area_keys(key_dir, areas)
    except KeyFileError as exc:
        raise usage_error(f"{exc} (`extods keys --config ... --out {key_dir}` writes one per area)") from None
    host = args.host or cfg.network.host
    port = cfg.network.port if args.port is None else args.port
    if not 0 <= port <= 65535:
        raise usage_error(f"--port {port}: outside 0..65535")
    out = Path(args.out) if args.out else default_out(cfg)

    def on_listening(node: Any) -> None:
        h, p = node.address
        print(f"{PROG}: listening on udp {h}:{p}; waiting for area(s) {', '.join(map(str, areas))} "
              f"(registration timeout {cfg.network.register_timeout_s:g} s)", flush=True)
        if setup.impairment is not None and setup.impairment.schedules:
            print(f"{PROG}: impairment schedules count from wall time {node.schedule_origin_wall_s:.6f}; "
                  f"start agents with --impairment-origin {node.schedule_origin_wall_s:.6f}", flush=True)

    with coordinator_observing(args, PROG, out, label=cfg.name) as observer:
        if args.serve:
            return serve(setup, args, keys, host=host, port=port, out=out, on_listening=on_listening,
                         observer=observer)
        summary = run_live(setup, keys, host=host, port=port, out=result_dir(out), quiet=args.quiet,
                           on_listening=on_listening, observer=observer)
        return report(summary, out, PROG)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    add_live_args(p)
    p.add_argument("--out", help="result folder (default: results/<case>-live-<date>-<time>)")
    p.add_argument("--host", help="address to listen on (default: the config's [network] host)")
    p.add_argument("--port", type=int, help="UDP port (default: the config's [network] port; 0: any free port)")
    p.add_argument("--key-dir", help="folder of area-N.key files (default: the config's [network] key_dir)")
    p.add_argument("--log-format", choices=("text", "json"), default="text",
                   help="text (default: human-readable lines) or json (one object per line: time, level, area, "
                        "event; for journald and log shippers)")
    from extods.cli.operate_cmds import add_operate_args

    g = p.add_argument_group("continuous operation (--serve, docs/operation.md)")
    g.add_argument("--serve", action="store_true",
                   help="run one DOPF per period with agents that stay connected, until --periods or a signal")
    g.add_argument("--replay", action="store_true",
                   help="with --serve: periods back to back (default: each at its wall-clock slot)")
    add_operate_args(g)  # --periods (default: indefinitely), --period, --start, --fallback, ...
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from extods.cli import signals
    from extods.cli.main import run_guarded

    previous = signals.install()  # first: SIGINT/SIGTERM/SIGHUP end the run in order, never with a traceback
    try:
        try:
            args = build_parser().parse_args(argv)
        except signals.Interrupted as exc:
            print(f"{PROG}: interrupted ({exc})", file=sys.stderr)
            return exc.exit_code
        from extods.cli.logs import install, restore

        streams = install(args.log_format, PROG)
        try:
            return run_guarded(PROG, lambda: cmd_coordinator(args))
        finally:
            restore(streams)
    finally:
        if argv is not None:
            signals.restore(previous)


if __name__ == "__main__":
    sys.exit(main())
