"""``extods operate``: continuous operation, one DOPF per period over a day (docs/operation.md).

``--mode sim`` (the default) runs the day in virtual time with the same machines as live; ``--mode
live`` starts the coordinator in this process and one ``extods-agent`` per area on 127.0.0.1, as
``extods run`` does, and keeps them connected for the whole day. Result files in ``--out``:
periods.csv, operation_summary.json, iterations.csv, area_iterations.csv, report.md and figures.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import sys
from collections.abc import Callable, Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

from extods.cli.common import (
    add_policy_args,
    load_impairment_arg,
    policy_from_args,
    positive_int,
    result_dir,
    usage_error,
)
from extods.cli.model_cmds import case_config, prepared_case, print_stopping_rule
from extods.cli.observe_flags import add_observe_args, coordinator_observing
from extods.errors import ExtodsError
from extods.experiments.progress import RunsBar
from extods.protocol.status import RunStatus


def _start(text: str) -> datetime:
    try:
        return datetime.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an ISO timestamp such as 2024-06-21T00:00") from None


def _period(text: str) -> float:
    from extods.case.operation import parse_period_s

    try:
        return parse_period_s(text)
    except ExtodsError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _baselines(text: str) -> list[str]:
    """``--baselines``: a comma-separated list of baseline names, or ``none``."""
    from extods.case.operation import BASELINE_NAMES

    names = [] if text.strip().lower() == "none" else [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in BASELINE_NAMES]
    if unknown or len(set(names)) != len(names):
        what = f"unknown baseline {unknown[0]!r}" if unknown else "a baseline named twice"
        raise argparse.ArgumentTypeError(f"{text!r}: {what} (choose from {', '.join(BASELINE_NAMES)}, or none)")
    return names


def _positive_s(text: str) -> float:
    """Seconds > 0 (``--deadline-s``: the config's ``deadline_s`` check, which a model_copy override skips)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number of seconds > 0")
    return value


def day_settings(cfg: Any, args: argparse.Namespace, *, cold: bool | None = None, reference: bool = True):
    """The day's settings: the config's [operation] with the command line's overrides."""
    from extods.operation.loop import DaySettings

    section = cfg.operation
    updates: dict[str, Any] = {}
    if getattr(args, "fallback", None):
        updates["fallback"] = args.fallback
    if getattr(args, "deadline_s", None) is not None:
        updates["deadline_s"] = args.deadline_s
    if getattr(args, "ac_correction", None) is not None:
        updates["ac_correction"] = args.ac_correction
    if getattr(args, "baselines", None) is not None:
        updates["baselines"] = args.baselines
    if updates:
        section = section.model_copy(update=updates)
    settings = DaySettings.from_section(section, periods=getattr(args, "periods", None),
                                        period_s=getattr(args, "period", None), start=getattr(args, "start", None),
                                        cold=bool(getattr(args, "cold", False) if cold is None else cold))
    if settings.deadline_s > settings.period_s:  # the next period would begin before this one may end
        given = "--deadline-s" if getattr(args, "deadline_s", None) is not None else "[operation] deadline_s"
        raise usage_error(f"{given} {settings.deadline_s:g}: above the period ({settings.period_s:g} s); a period "
                          "must be over before the next one starts")
    return dataclasses.replace(settings, reference=reference, baselines=reference)


#: the continuous-operation flags of extods-coordinator, which only --serve uses (dest, flag, default)
SERVE_ONLY = (("periods", "--periods", None), ("period", "--period", None), ("start", "--start", None),
              ("fallback", "--fallback", None), ("deadline_s", "--deadline-s", None),
              ("ac_correction", "--ac-correction", None), ("cold", "--cold", False), ("replay", "--replay", False),
              ("baselines", "--baselines", None))


def check_serve_only(args: argparse.Namespace) -> None:
    """extods-coordinator without --serve runs one DOPF: a flag of continuous operation cannot apply (one line)."""
    given = [flag for dest, flag, default in SERVE_ONLY if getattr(args, dest, default) != default]
    if given and not getattr(args, "serve", False):
        raise usage_error(f"{', '.join(given)}: continuous operation only (add --serve), a single run has no periods")


@contextlib.contextmanager
def day_progress(label: str, periods: int | None, quiet: bool) -> Iterator[Callable[[Any], None] | None]:
    """The day's row printer (one line per period on stdout) with a bar of the periods done and the ETA on a
    terminal (``periods`` None: a count, ``--serve`` until a signal); None with ``--quiet``."""
    if quiet:
        yield None
        return
    bar = RunsBar(label, periods, unit="periods", plain=False)

    def on_row(row: Any) -> None:
        print_row(row)
        bar.advance()

    try:
        yield on_row
    finally:
        bar.close()


def print_row(row: Any) -> None:
    def num(x: float) -> str:
        return "n/a" if x != x else f"{x:.6g}"

    fb = f" fallback {row.fallback_used}" if row.fallback_used else ""
    print(f"period {row.period:3d} {row.t_start}: {'converged' if row.converged else row.status} in "
          f"{row.iterations} iterations, objective {num(row.objective)} (centralized "
          f"{num(row.centralized_objective)}), AC {num(row.ac_v_min_pu)}..{num(row.ac_v_max_pu)} pu, "
          f"{row.ac_nodes_outside} nodes outside{fb}", flush=True)


def end_of_day(summary: dict[str, Any], out: Path, prog: str) -> int:
    """The day's closing lines and exit status: 0 done (or interrupted: the signal's status comes on top), 1
    otherwise; a day that ended before its first period finished says why in one line on stderr."""
    status = summary["status"]
    if not summary.get("periods_run") and status not in (RunStatus.DONE, RunStatus.INTERRUPTED):
        why = str(summary.get("message") or "").splitlines()[0:1]
        print(f"{prog}: error: the day ended before its first period finished ({status}"
              f"{': ' + why[0] if why else ''}); {out / 'operation_summary.json'} says so", file=sys.stderr)
        return 1
    print_day(summary, out)
    return 0 if status in (RunStatus.DONE, RunStatus.INTERRUPTED) else 1


def print_day(summary: dict[str, Any], out: Path) -> None:
    ws = summary.get("warm_start", {})
    line = (f"{summary['status']}: {summary['periods_run']} periods, {summary['converged_periods']} converged, "
            f"median iterations {ws.get('iterations_median')} after the first")
    if ws.get("cold_iterations_median") is not None:
        line += f" (cold {ws['cold_iterations_median']})"
    print(f"{line} -> {out}")
    infeasible = summary.get("infeasible_periods") or []
    if infeasible:
        print(f"  {len(infeasible)} period(s) infeasible (fallback applied), the first: {infeasible[0]['message']}")
    for name, m in summary.get("strategies", {}).items():
        if m.get("objective") is not None:
            pct = m.get("curtailed_percent")
            print(f"  {name:17s} node-periods outside {m['node_periods_outside']:5d}  objective {m['objective']:.6g}  "
                  f"curtailed {m['curtailed_kwh']:.1f} kWh ({'n/a' if pct is None else f'{pct:.2f} %'})  "
                  f"reactive {m['reactive_kvarh']:.1f} kvarh")


def cmd_operate(args: argparse.Namespace) -> int:
    from extods.operation.profiles import ProfileError

    try:
        return _cmd_operate(args)
    except ProfileError as exc:  # a profile named in the config that cannot be used: one line
        raise usage_error(str(exc)) from None


def check_operate_flags(args: argparse.Namespace) -> None:
    """Flags of ``extods operate`` that cannot apply together are refused in one line, not silently ignored."""
    if args.mode == "live":
        sim_only = [flag for flag, given in (("--compare-cold", args.compare_cold), ("--tcc-s", args.tcc_s is not None))
                    if given]
        if sim_only:
            raise usage_error(f"{', '.join(sim_only)}: --mode sim only (a live day runs once, on real time)")
    if args.mode == "sim" and (args.metrics or args.status):
        raise usage_error("--metrics/--status: --mode live only (a simulated day has no wall clock to watch)")
    if args.compare_cold and args.cold:
        raise usage_error("--compare-cold with --cold: the day is already started cold; give one of them")


def _cmd_operate(args: argparse.Namespace) -> int:
    check_operate_flags(args)
    cfg = case_config(args)
    policy = policy_from_args(cfg, args)
    impairment = load_impairment_arg(args.impairment, cfg)
    case = prepared_case(cfg, args.areas)
    day_settings(cfg, args)  # the flags' and [operation]'s own checks, before anything is written
    out = result_dir(args.out)
    print_stopping_rule(cfg)
    if args.mode == "live":  # --status-linger: the page stays up after the day's report
        settings = day_settings(cfg, args)
        with coordinator_observing(args, "extods operate", out, label=cfg.name) as observer:
            with day_progress("operate", settings.periods, args.quiet) as on_row:
                summary = operate_local(case, policy, settings, out=out, impairment_path=args.impairment,
                                        seed=args.seed if args.seed is not None else cfg.seed,
                                        on_period=on_row, plots=not args.no_plots, observer=observer)
            return end_of_day(summary, out, "extods operate")
    summary = _operate_sim(case, cfg, policy, impairment, args, out)
    return end_of_day(summary, out, "extods operate")


def _operate_sim(case: Any, cfg: Any, policy: Any, impairment: Any, args: argparse.Namespace, out: Path) -> dict:
    from extods.operation.loop import OperationDay
    from extods.runtime.sim_day import run_sim_day

    seed = args.seed if args.seed is not None else cfg.seed
    cold_iterations = None
    if args.compare_cold and not args.cold:
        cold_day = OperationDay(case, day_settings(cfg, args, cold=True, reference=False), ac=False)
        cold = run_sim_day(case, policy_from_args(cfg, args), cold_day, impairment=impairment, seed=seed,
                           out_dir=out / "cold", plots=False, tcc_s=args.tcc_s)
        cold_iterations = [r.iterations for r in cold_day.rows]
        if not args.quiet:
            print(f"cold start: median iterations {cold['warm_start']['iterations_median']} after the first "
                  f"-> {out / 'cold'}", flush=True)
    day = OperationDay(case, day_settings(cfg, args))
    with day_progress("operate", day.settings.periods, args.quiet) as on_row:
        return run_sim_day(case, policy, day, impairment=impairment, seed=seed, out_dir=out,
                           on_period=on_row, tcc_s=args.tcc_s, plots=not args.no_plots,
                           cold_iterations=cold_iterations)


def operate_local(case: Any, policy: Any, settings: Any, *, out: Path, impairment_path: str | None = None,
                  seed: int = 0, on_period: Callable[[Any], None] | None = None, plots: bool = True,
                  quiet: bool = True, observer: Any = None) -> dict[str, Any]:
    """``extods operate --mode live``: keys in out/keys, the coordinator here on 127.0.0.1, one ``extods-agent``
    process per area (as ``extods run``); every agent started is stopped before this returns."""
    import asyncio
    import contextlib

    from extods.cli import signals
    from extods.impairment import load_impairment
    from extods.net.keys import key_path, write_area_keys
    from extods.net.launch import LocalAgents, agent_command
    from extods.net.loop import os_reason, run
    from extods.operation.loop import OperationDay
    from extods.runtime.live_day import operate_coordinator
    from extods.runtime.live_run import LiveRunError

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
                                max_datagram_bytes=node.codec.max_send_bytes,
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
                if observer is not None:  # --metrics / --status
                    observer.attach(node, day)

            return await operate_coordinator(case, policy, day, keys, impairment=impairment, seed=seed, out_dir=out,
                                             periods=settings.periods, realtime=case.config.operation.realtime,
                                             on_listening=on_listening, on_node=on_node, on_period=on_period,
                                             plots=plots)

    try:
        try:
            keys = write_area_keys(key_dir, areas, overwrite=True)
        except OSError as exc:
            raise usage_error(f"--out {out}: cannot write keys: {os_reason(exc)}") from None
        try:
            summary = run(coordinate())
        except LiveRunError as exc:
            raise usage_error(str(exc)) from None
        if signals.received() is None:
            agents.wait_all(5.0)
    finally:
        agents.stop_all(grace_s=1.0 if signals.received() is not None else 3.0)
    return summary


def add_operate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--periods", type=positive_int, help="periods to run (extods operate: default [operation] periods; "
                                                          "--serve: indefinitely)")
    p.add_argument("--period", type=_period, help="period length: 15min, 900s, 1h (default: [operation] period)")
    p.add_argument("--start", type=_start, help="the first period's start, ISO time (default: [operation] start)")
    p.add_argument("--fallback", choices=("hold", "volt-var"), help="a late period's setpoints (default: config)")
    p.add_argument("--deadline-s", type=_positive_s, help="a period's deadline (default: [operation], or 0.8 x period)")
    p.add_argument("--ac-correction", action=argparse.BooleanOptionalAction, default=None,
                   help="re-anchor each period's linear model at the last AC solve (default: config)")
    p.add_argument("--cold", action="store_true", help="start every period's ADMM from scratch (no warm start)")
    p.add_argument("--baselines", type=_baselines, metavar="LIST",
                   help="baselines solved in OpenDSS every period, comma-separated: no-control, volt-var, volt-watt, "
                        "pf-0.95-absorbing, or none (default: [operation] baselines, all four)")


def register(sub: argparse._SubParsersAction) -> None:
    from extods.cli.sim_cmds import add_case_args

    p = sub.add_parser("operate", help="continuous operation: one DOPF per period over a day (sim or live)")
    add_case_args(p)
    add_policy_args(p)
    add_operate_args(p)
    p.add_argument("--mode", choices=("sim", "live"), default="sim", help="virtual time (default) or live on loopback")
    p.add_argument("--impairment", help="impairment TOML, as for extods sim / run")
    p.add_argument("--compare-cold", action="store_true",
                   help="sim: also run the day cold (out/cold) for the warm-start statistics and figure")
    p.add_argument("--seed", type=int, help="random seed (default: the config's)")
    p.add_argument("--tcc-s", type=float, help="sim: model the consensus time Tcc as this constant")
    p.add_argument("--out", required=True, help="result folder")
    p.add_argument("--quiet", action="store_true", help="no line per period")
    p.add_argument("--no-plots", action="store_true", help="skip report.md and the figures")
    add_observe_args(p)  # --mode live: --metrics, --status, --status-token
    p.set_defaults(func=cmd_operate)


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use: extods operate ...")
