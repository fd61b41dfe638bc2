"""Subcommands on the model: power flow, centralized OPF, partition, AC check of setpoints."""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING, Any

from extods.case.config import (
    CaseConfig,
    ConfigError,
    default_config_for_feeder,
    load_config,
    stopping_rule_of,
    with_admm_method,
    with_algorithm,
    with_objective,
)
from extods.cli.common import add_objective_args, positive_int, result_dir, result_file, usage_error
from extods.errors import ExtodsError
from extods.feeder.model import Feeder, FeederFormatError, load_feeder
from extods.results.writer import write_json, write_setpoints_csv, write_voltages_csv

if TYPE_CHECKING:
    from extods.case.prepared import PreparedCase
    from extods.model.lindist import LossTerms


def case_config(args: argparse.Namespace) -> CaseConfig:
    """The config named by --config, or the paper's settings around --feeder."""
    try:
        if getattr(args, "config", None):
            cfg = load_config(args.config)
        elif getattr(args, "feeder", None):
            areas = getattr(args, "areas", None)
            cfg = default_config_for_feeder(args.feeder, areas=5 if areas is None else areas)
        else:
            raise usage_error("give --config FILE (or --feeder FILE)")
        if getattr(args, "admm", None):
            cfg = with_admm_method(cfg, args.admm)
        if getattr(args, "algorithm", None):
            cfg = with_algorithm(cfg, args.algorithm)
        if getattr(args, "objective", None) or getattr(args, "band", None):
            cfg = with_objective(cfg, getattr(args, "objective", None), getattr(args, "band", None))
    except ExtodsError as exc:  # ConfigError, or --admm's InputError
        raise usage_error(str(exc)) from None
    return cfg


def print_stopping_rule(cfg: CaseConfig) -> None:
    """The line every run prints before it starts: the stopping rule in force and who chose it (the method,
    or the config's explicit setting), e.g. ``stopping rule: physical (...), the adaptive-accelerated
    method's own``."""
    print(stopping_rule_of(cfg).line(), flush=True)


def prepared_case(cfg: CaseConfig, areas: int | None) -> PreparedCase:
    """``prepare_case`` with a bad config as a one-line usage error."""
    from extods.case.prepared import prepare_case
    from extods.model.lindist import print_warnings

    try:
        case = prepare_case(cfg, areas=areas)
    except ConfigError as exc:
        raise usage_error(str(exc)) from None
    print_warnings(case.model_warnings)
    return case


def case_feeder(cfg: CaseConfig) -> Feeder:
    try:
        return cfg.load_case_feeder()
    except ConfigError as exc:
        raise usage_error(str(exc)) from None


# -- powerflow ------------------------------------------------------------------------------------
def cmd_powerflow(args: argparse.Namespace) -> int:
    from extods.model.lindist import (
        ModelRangeError,
        drop_warnings,
        feeder_losses,
        loss_warnings,
        print_warnings,
    )
    from extods.model.lindist.pv import mode_powerflow

    if args.config:
        feeder = case_feeder(case_config(args))
    else:
        try:
            feeder = load_feeder(args.feeder)
        except FeederFormatError as exc:
            raise usage_error(str(exc)) from None
    out = result_file(args.out)
    mode = "off" if args.no_pv else args.pv
    try:
        if args.iterate:
            model, x, _ = mode_powerflow(feeder, mode, iterate=True)  # refused unless its loss terms settle
        else:
            base = feeder_losses(feeder)
            print_warnings(loss_warnings(feeder.name, base.status))
            model, x, _ = mode_powerflow(feeder, mode, losses=base.terms)
    except ModelRangeError as exc:
        raise usage_error(str(exc)) from None
    voltages = model.voltages_pu(x)
    print_warnings(drop_warnings(feeder.name, feeder.source.v_pu, voltages))
    write_voltages_csv(out, voltages)
    v = list(voltages.values())
    how = f"PV {mode}" + (", loss terms iterated" if args.iterate else "")
    print(f"{feeder.name}: {len(v)} nodes, |V| {min(v):.4f} .. {max(v):.4f} pu ({how}) -> {args.out}")
    return 0


def base_case_checked(feeder: Feeder) -> LossTerms:
    """The base case's loss terms, after printing where the PV-off power flow leaves the model's range (the
    check ``prepare_case`` makes for sim and run); a solution with w < 0 is a usage error."""
    from extods.model.lindist import (
        ModelRangeError,
        feeder_losses,
        powerflow_state,
        print_warnings,
        validity_warnings,
    )

    base = feeder_losses(feeder)
    try:
        model, x = powerflow_state(feeder, use_pv=False, losses=base.terms)
    except ModelRangeError as exc:
        raise usage_error(str(exc)) from None
    print_warnings(validity_warnings(model, x, base.status))
    return base.terms


# -- centralized ----------------------------------------------------------------------------------
def cmd_centralized(args: argparse.Namespace) -> int:
    from extods.model.centralized import solve_centralized

    cfg = case_config(args)
    feeder = case_feeder(cfg)
    out = result_dir(args.out)
    losses = base_case_checked(feeder)
    result = solve_centralized(feeder, cfg.opf.limits, losses=losses, objective=cfg.opf.opf_objective)
    volts = list(result.voltages_pu.values())
    summary: dict[str, Any] = {
        "case": cfg.name,
        "status": result.status,
        "objective": result.objective,
        "opf_objective": cfg.opf.opf_objective.as_wire(),
        "solve_time_s": result.solve_time_s,
        "v_min_pu": min(volts) if volts else None,
        "v_max_pu": max(volts) if volts else None,
        "nodes": len(volts),
        "pv_units": len(feeder.pvs),
    }
    write_json(out / "summary.json", summary)
    if result.ok:
        write_setpoints_csv(out / "setpoints.csv", result.setpoints)
        write_voltages_csv(out / "voltages.csv", result.voltages_pu)
        print(f"{cfg.name}: {result.status}, objective {result.objective:.6g}, |V| {summary['v_min_pu']:.4f} .. "
              f"{summary['v_max_pu']:.4f} pu, {result.solve_time_s * 1000:.1f} ms -> {out}")
        return 0
    print(f"{cfg.name}: centralized OPF {result.status}; see {out / 'summary.json'}", file=sys.stderr)
    return 1


# -- partition ------------------------------------------------------------------------------------
DEFAULT_BALANCE = 2.0  # max/min area size target of --balanced when the config sets none


def cmd_partition(args: argparse.Namespace) -> int:
    from extods.partition import partition_feeder

    cfg = case_config(args)
    feeder = case_feeder(cfg)
    n = cfg.partition.areas if args.areas is None else args.areas
    balance = args.balance if args.balance is not None else cfg.partition.balance
    if args.balanced and balance is None:
        balance = DEFAULT_BALANCE
    try:
        part = partition_feeder(feeder, n, seed=cfg.partition.seed, assignment=cfg.partition.assignment,
                                     embedding=cfg.partition.embedding, balance=balance)
    except ExtodsError as exc:
        raise usage_error(f"{cfg.source_path or cfg.name}: partition: {exc}") from None
    if args.json:
        print(json.dumps(part.to_json(), indent=2))
        return 0
    print(f"{feeder.name}: {len(part.areas)} areas ({part.method}), {len(part.ties)} tie lines")
    for area in part.areas:
        ties = ", ".join(f"{t.branch}({t.from_bus}->{t.to_bus})" for t in area.ties)
        print(f"  area {area.area}: {len(area.buses):3d} buses, {len(area.pvs):2d} PVs, root {area.root_bus};"
              f" ties {ties}")
    for line in part.repairs:
        print(f"  repair: {line}")
    sizes = sorted(part.sizes())
    print(f"  sizes: min {sizes[0]}, median {sizes[len(sizes) // 2]}, max {sizes[-1]} buses"
          f" (max/min {sizes[-1] / sizes[0]:.2f})")
    return 0


# -- validate -------------------------------------------------------------------------------------
def cmd_validate(args: argparse.Namespace) -> int:
    from extods.feeder.dss import dss_solution_of, read_setpoints_csv, ungrounded_delta_buses
    from extods.model.lindist import solve_powerflow

    cfg = case_config(args)
    feeder = case_feeder(cfg)
    try:
        setpoints = read_setpoints_csv(args.setpoints)
    except ExtodsError as exc:
        raise usage_error(str(exc)) from None
    known = {(pv.name, ph) for pv in feeder.pvs for ph in pv.phases}
    unknown = sorted(set(setpoints) - known)
    if unknown:
        raise usage_error(f"{args.setpoints}: pv {unknown[0][0]!r} phase {unknown[0][1]} is not in the case")
    ac = dss_solution_of(feeder, setpoints)
    lin = solve_powerflow(feeder, setpoints)
    lo, hi = cfg.opf.v_min_pu, cfg.opf.v_max_pu
    # nodes of ungrounded delta systems: their phase-to-ground voltage is set by stray shunts only, so they
    # are reported apart (docs/feeders.md)
    floating = ungrounded_delta_buses(feeder)
    loose = [n for n in lin if n in ac and n[0] in floating]
    common = [n for n in lin if n in ac and n[0] not in floating]
    # nodes the model has (a phase only an open switch reaches is dead: 0 V in OpenDSS, no node in the model)
    outside = sorted((f"{b}.{p}", round(ac[(b, p)], 5)) for b, p in common if not lo - 1e-9 <= ac[(b, p)] <= hi + 1e-9)
    diffs = {n: abs(lin[n] - ac[n]) for n in common}
    worst = max(diffs, key=diffs.__getitem__)
    report = {
        "case": cfg.name,
        "setpoints": str(args.setpoints),
        "ac_v_min_pu": min(ac[n] for n in common),
        "ac_v_max_pu": max(ac[n] for n in common),
        "nodes": len(ac),
        "nodes_outside_band": [{"node": n, "v_pu": v} for n, v in outside],
        "max_abs_diff_lindist_ac_pu": diffs[worst],
        "mean_abs_diff_lindist_ac_pu": sum(diffs.values()) / len(diffs),
        "worst_node": f"{worst[0]}.{worst[1]}",
        "band_pu": [lo, hi],
        "ungrounded_delta_nodes": len(loose),
        "max_abs_diff_ungrounded_delta_pu": max((abs(lin[n] - ac[n]) for n in loose), default=0.0),
    }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"{cfg.name}: AC |V| {report['ac_v_min_pu']:.4f} .. {report['ac_v_max_pu']:.4f} pu over {len(ac)} nodes;"
              f" {len(outside)} outside [{lo}, {hi}]")
        for n, v in outside[:20]:
            print(f"  outside: {n} {v:.4f}")
        print(f"  LinDist3Flow vs AC: max {diffs[worst]:.5f} pu at {report['worst_node']},"
              f" mean {report['mean_abs_diff_lindist_ac_pu']:.5f} pu")
        if loose:
            print(f"  {len(loose)} nodes on ungrounded delta systems left out (phase to ground undefined):"
                  f" max difference {report['max_abs_diff_ungrounded_delta_pu']:.5f} pu")
    return 0 if not outside else 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("powerflow", help="LinDist3Flow power flow of a feeder (PV units as OpenDSS runs them)")
    p.add_argument("--feeder", help="feeder JSON file")
    p.add_argument("--config", help="case config (its PV units) instead of --feeder")
    p.add_argument("--out", required=True, help="CSV to write: bus,phase,v_pu")
    p.add_argument("--pv", choices=("model", "unity", "off"), default="model",
                   help="PV outputs: model (each unit's pf and kVA cap, as OpenDSS has them; default), unity "
                        "(available power at unity pf, uncapped), off")
    p.add_argument("--no-pv", action="store_true", help="all PV units off (the same as --pv off)")
    p.add_argument("--iterate", action="store_true",
                   help="re-linearise the loss terms at this operating point until they settle")
    p.set_defaults(func=cmd_powerflow)

    p = sub.add_parser("centralized", help="centralized OPF of a case (the accuracy benchmark)")
    p.add_argument("--config", help="case config (TOML)")
    p.add_argument("--feeder", help="a feeder file with the paper's settings, instead of --config")
    p.add_argument("--out", required=True, help="folder for summary.json, setpoints.csv, voltages.csv")
    add_objective_args(p)
    p.set_defaults(func=cmd_centralized)

    p = sub.add_parser("partition", help="split the case's feeder into areas")
    p.add_argument("--config", help="case config (TOML)")
    p.add_argument("--feeder", help="a feeder file, instead of --config")
    p.add_argument("--areas", type=positive_int, help="number of areas (default: the config's)")
    p.add_argument("--json", action="store_true", help="print the partition as JSON")
    p.add_argument("--balanced", action="store_true",
                   help=f"balance area sizes ([partition] balance, or max/min {DEFAULT_BALANCE:g} if unset)")
    p.add_argument("--balance", type=float, metavar="RATIO", help="balance area sizes to this max/min target")
    p.set_defaults(func=cmd_partition)

    p = sub.add_parser("validate", help="apply PV setpoints in OpenDSS and check the AC voltages")
    p.add_argument("--config", required=True, help="case config (TOML)")
    p.add_argument("--setpoints", required=True, help="setpoints.csv (pv,bus,phase,p_kw,q_kvar)")
    p.add_argument("--json", action="store_true", help="machine-readable report")
    p.set_defaults(func=cmd_validate)
