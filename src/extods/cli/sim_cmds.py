"""``extods sim``: one run of the protocol in virtual time."""

from __future__ import annotations

import argparse
from pathlib import Path

from extods.cli.common import (
    add_objective_args,
    add_policy_args,
    load_impairment_arg,
    policy_from_args,
    positive_int,
    result_dir,
)
from extods.cli.model_cmds import case_config, prepared_case, print_stopping_rule
from extods.experiments.progress import RunLine
from extods.protocol.recorder import INFEASIBLE


def print_summary(summary: dict, out: Path) -> None:
    def num(value: float | None) -> str:
        return "n/a" if value is None or value != value else f"{value:.6g}"

    if summary["status"] == INFEASIBLE:  # ended before iterating: nothing else to show
        print(f"{INFEASIBLE}: {summary['message']} -> {out}")
        return
    gap = summary.get("objective_gap_rel")
    gap_txt = f", gap {100 * gap:.3f} %" if gap is not None else ""
    print(f"{summary['status']} after {summary['iterations']} iterations, T = {summary['total_time_s']:.2f} s, "
          f"objective {num(summary['objective'])} (centralized {num(summary['centralized_objective'])}{gap_txt})"
          f" -> {out}")
    if summary.get("message"):
        print(f"  {summary['message']}")
    for a in summary["areas"]:
        implausible = f" implausible {a['implausible']}" if a.get("implausible") else ""
        print(f"  area {a['area']}: {a['buses']:3d} buses {a['pvs']:2d} PVs  LU {a['lu_percent']:6.2f} %  "
              f"RTT {1000 * (a['rtt_mean_s'] or 0):6.1f} ms  Tlo {1000 * (a['t_lo_mean_s'] or 0):6.1f} ms  "
              f"late {a['late']} lost {a['lost']}{implausible}")


def cmd_sim(args: argparse.Namespace) -> int:
    from extods.sim.runner import Simulation

    cfg = case_config(args)
    if args.feeder and args.config:
        cfg.feeder = str(Path(args.feeder).resolve())
    policy = policy_from_args(cfg, args)
    impairment = load_impairment_arg(args.impairment, cfg)
    case = prepared_case(cfg, args.areas)
    out = result_dir(args.out)
    print_stopping_rule(cfg)
    progress = RunLine("sim", quiet=args.quiet)
    sim = Simulation(case, policy, impairment, seed=args.seed if args.seed is not None else cfg.seed,
                     compute=args.compute, tcc_s=args.tcc_s)
    try:
        summary = sim.run(out, progress=progress)
    finally:
        progress.close()
    print_summary(summary, out)
    return 0 if summary["converged"] else 1


def add_case_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="case config (TOML); may be left out when --feeder is given")
    p.add_argument("--feeder", help="feeder JSON; without --config the defaults and the feeder's PVs apply")
    p.add_argument("--areas", type=positive_int, help="number of areas (default: the config's, or 5)")
    p.add_argument("--admm", metavar="METHOD",
                   help="ADMM method over the config's [admm] method: plain, adaptive, accelerated, "
                        "adaptive-accelerated, or paper (plain with the paper's stopping rule and one rho)")
    add_objective_args(p)
    add_algorithm_arg(p)


def add_algorithm_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--algorithm", metavar="NAME", choices=("admm", "aladin"),
                   help="coordination scheme over the config's [dopf] algorithm: admm or aladin (docs/coordination.md)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="run coordinator and agents in virtual time with modelled delays")
    add_case_args(p)
    add_policy_args(p)
    p.add_argument("--impairment", help="impairment TOML (delays, loss, compute, clock offsets, schedules)")
    p.add_argument("--seed", type=int, help="random seed (default: the config's)")
    p.add_argument("--compute", choices=("auto", "measured", "modelled"), default="auto",
                   help="Tlo: measured solve time, or the impairment file's compute model (auto: model if given)")
    p.add_argument("--tcc-s", type=float, help="model the consensus time Tcc as this constant (default: measured);"
                                               " with modelled compute the run then repeats exactly for a seed")
    p.add_argument("--out", required=True, help="result folder")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=cmd_sim)
