"""``extods sweep``, ``extods campaign``, ``extods fit`` and ``extods compare``: many runs and their statistics.

Each command writes its folder (docs/experiments.md has the files and keys), is resumable (finished
runs are re-read, not redone) and, unless ``--no-plots``, draws the folder's figures at the end.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from extods.cli.common import positive_int, require_server, result_dir, result_file, usage_error
from extods.errors import ExtodsError

PAPER_THRESHOLDS = "0.10,0.15,0.20,0.25,0.30,0.35,0.40,0.50"


def _fail(exc: Exception) -> Exception:
    return usage_error(str(exc).splitlines()[0])


def _config(args: argparse.Namespace):  # -> CaseConfig
    from extods.case.config import ConfigError, load_config

    require_server()  # every run of an experiment would fail on its own otherwise
    try:
        return load_config(args.config)
    except ConfigError as exc:
        raise usage_error(str(exc)) from None


def _print_stopping_rules(cfg: Any, methods: tuple[str, ...] = ()) -> None:
    """The stopping rule its runs will use, before any starts: the config's, or one per ``--admm`` method."""
    from extods.case.config import stopping_rule_of, with_admm_method

    if not methods:
        print(stopping_rule_of(cfg).line(), flush=True)
    for method in methods:
        try:
            line = stopping_rule_of(with_admm_method(cfg, method)).line()
        except ExtodsError as exc:  # an unknown --admm method
            raise usage_error(str(exc)) from None
        print(f"[{method}] {line}", flush=True)


def _impairment_path(args: argparse.Namespace, cfg: Any) -> Path | None:
    """--impairment, else the config's [sim] impairment (as ``extods sim``), checked by loading it once."""
    from extods.impairment import load_impairment

    if args.impairment:
        path = Path(args.impairment)
    elif cfg.sim.impairment:
        path = cfg.resolve(cfg.sim.impairment)
    else:
        return None
    try:
        load_impairment(path)
    except ExtodsError as exc:
        raise usage_error(str(exc).splitlines()[0]) from None
    return path


def _plot(folder: Path, args: argparse.Namespace, prog: str) -> None:
    """The folder's figures (extods.plots), unless --no-plots; a failure is a warning, the results stand."""
    if getattr(args, "no_plots", False):
        return
    try:
        from extods.plots import plot_any
    except ImportError:
        return
    try:
        plot_any(folder)
    except Exception as exc:
        print(f"extods {prog}: warning: figures not drawn: {type(exc).__name__}: {str(exc).splitlines()[0]}",
              file=sys.stderr)


def _executor(args: argparse.Namespace):  # -> ExecutorSpec (ExperimentError on a bad --executor)
    from extods.experiments.executor import parse_executor

    return parse_executor(args.executor)


def _add_executor_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--executor", default="local", metavar="local|dask://HOST:PORT[?return=files]",
                   help="where runs execute: local (the --jobs pool, default) or a Dask scheduler "
                        "(extods[cluster]); docs/scale.md")


def _num(x: Any, digits: int = 2, scale: float = 1.0) -> str:
    return "-" if x is None else f"{scale * x:.{digits}f}"


# -- sweep ------------------------------------------------------------------------------------------


def print_sweep(summary: dict[str, Any], out: Path) -> None:
    areas = summary["areas"]
    print(f"{'Thr s':>8s} {'conv':>5s} {'iterations':>14s} {'T s':>16s} " + " ".join(f"LU{a:<4d}" for a in areas))
    entries = [*summary["thresholds"], *([summary["baseline"]] if summary["baseline"] else [])]
    for x in entries:
        name = f"{x['threshold_s']:.3f}" if "threshold_s" in x else x["policy"]
        its = f"{_num(x['iterations_mean'], 1)} ± {_num(x['iterations_std'], 1)}"
        t = f"{_num(x['total_time_s_mean'])} ± {_num(x['total_time_s_std'])}"
        lu = " ".join(f"{_num(v, 1):>6s}" for v in x["lu_percent_mean"])
        print(f"{name:>8s} {x['converged_reps']:>2d}/{summary['reps']:<2d} {its:>14s} {t:>16s} {lu}")
    thr = summary["thr_star_s"]
    line = f"Thr* = {thr:.3f} s" if thr is not None else "Thr*: none (no threshold converged in every repetition)"
    if summary["reduction_percent"] is not None:
        line += f", total time {summary['reduction_percent']:.2f} % below {summary['baseline']['policy']}"
    line += (f"; RTT_max {_num(summary['rtt_max_s'], 1, 1000)} ms, Tlo_max {_num(summary['t_lo_max_s'], 1, 1000)} ms"
             f" -> {out}")
    print(line)
    if summary["failed_runs"]:
        print(f"{len(summary['failed_runs'])} run(s) failed (see their error.txt; rerun to retry): "
              + ", ".join(summary["failed_runs"]), file=sys.stderr)


def cmd_sweep(args: argparse.Namespace) -> int:
    from extods.experiments.runs import ExperimentError, PolicyChoice
    from extods.experiments.sweep import SweepSpec, parse_thresholds, run_sweep

    cfg = _config(args)
    try:
        spec = SweepSpec(
            config_path=Path(args.config), thresholds_s=parse_thresholds(args.thresholds), reps=args.reps,
            impairment_path=_impairment_path(args, cfg), baseline=not args.no_baseline, base_seed=args.seed,
            mode=args.mode, max_iter=args.max_iter, tcc_s=args.tcc_s, compute=args.compute,
            baseline_policy=PolicyChoice.parse(args.baseline_policy, base_dirs=[cfg.base_dir]),
        )
        result_dir(args.out)
        _print_stopping_rules(cfg)
        summary = run_sweep(spec, args.out, jobs=args.jobs, quiet=args.quiet, executor=_executor(args))
    except ExperimentError as exc:
        raise _fail(exc) from None
    out = Path(args.out)
    print_sweep(summary, out)
    _plot(out, args, "sweep")
    return 1 if summary["failed_runs"] else 0


# -- compare ----------------------------------------------------------------------------------------


def _algorithms(value: str | None) -> tuple[str, ...]:
    """--algorithm admm,aladin as a tuple; a name that is no algorithm is a usage error."""
    from extods.case.config import ALGORITHMS

    names = tuple(m.strip() for m in (value or "").split(",") if m.strip())
    bad = [n for n in names if n not in ALGORITHMS]
    if bad:
        raise usage_error(f"--algorithm {bad[0]!r}: must be one of {', '.join(ALGORITHMS)}")
    return names


def cmd_compare(args: argparse.Namespace) -> int:
    from extods.experiments.compare import CompareSpec, run_compare
    from extods.experiments.runs import ExperimentError, parse_policies

    cfg = _config(args)
    try:
        spec = CompareSpec(
            config_path=Path(args.config), policies=tuple(parse_policies(args.policies, base_dirs=[cfg.base_dir])),
            reps=args.reps, impairment_path=_impairment_path(args, cfg), base_seed=args.seed, mode=args.mode,
            max_iter=args.max_iter, tcc_s=args.tcc_s, compute=args.compute,
            admm=tuple(m.strip() for m in args.admm.split(",") if m.strip()) if args.admm else (),
            algorithms=_algorithms(args.algorithm),
        )
        result_dir(args.out)
        _print_stopping_rules(cfg, spec.admm)
        s = run_compare(spec, args.out, jobs=args.jobs, quiet=args.quiet, executor=_executor(args))
    except ExperimentError as exc:
        raise _fail(exc) from None
    out = Path(args.out)
    areas = s["areas"]
    def label(p: dict) -> str:
        tags = "".join(f" [{p[k]}]" for k in ("admm", "algorithm") if p.get(k) is not None)
        return p["policy"] + tags

    width = max(8, *(len(label(p)) for p in s["policies"]))
    print(f"{'policy':<{width}s} {'conv':>5s} {'iterations':>14s} {'T s':>16s} "
          + " ".join(f"LU{a:<4d}" for a in areas) + "  max residual")
    for p in s["policies"]:
        its = f"{_num(p['iterations_mean'], 1)} ± {_num(p['iterations_std'], 1)}"
        t = f"{_num(p['total_time_s_mean'])} ± {_num(p['total_time_s_std'])}"
        lu = " ".join(f"{_num(v, 1):>6s}" for v in p["lu_percent_mean"])
        res = "-" if p["max_residual_mean"] is None else f"{p['max_residual_mean']:.1e}"
        print(f"{label(p):<{width}s} {p['converged_reps']:>2d}/{s['reps']:<2d} {its:>14s} {t:>16s} {lu}  {res}")
    if s["reduction_percent"] is not None:
        last, first = s["reduction_of"]
        print(f"{last} vs {first}: total time {s['reduction_percent']:.2f} % lower -> {out}")
    else:
        print(f"-> {out}")
    if s["failed_runs"]:
        print(f"{len(s['failed_runs'])} run(s) failed (see their error.txt; rerun to retry): "
              + ", ".join(s["failed_runs"]), file=sys.stderr)
    _plot(out, args, "compare")
    return 1 if s["failed_runs"] else 0


# -- campaign ---------------------------------------------------------------------------------------


def cmd_campaign(args: argparse.Namespace) -> int:
    from extods.experiments.campaign import load_grid, run_campaign
    from extods.experiments.runs import ExperimentError

    _config(args)
    try:
        grid = load_grid(args.grid)
        result_dir(args.out)
        rows = run_campaign(args.config, grid, args.out, jobs=args.jobs, quiet=args.quiet, executor=_executor(args))
    except ExperimentError as exc:
        raise _fail(exc) from None
    out = Path(args.out)
    print(f"{'RTT x':>6s} {'Tlo x':>6s} {'RTT_max ms':>10s} {'Tlo_max ms':>10s} {'Thr* s':>7s}")
    for r in rows:
        edge = f" ({r['thr_star_edge']} threshold of the sweep)" if r["thr_star_edge"] else ""
        print(f"{r['rtt_scale']:6.2f} {r['tlo_scale']:6.2f} {_num(r['rtt_max_s'], 1, 1000):>10s} "
              f"{_num(r['t_lo_max_s'], 1, 1000):>10s} {_num(r['thr_star_s'], 3):>7s}{edge}")
    n_thr = sum(1 for r in rows if r["thr_star_s"] is not None)
    print(f"{len(rows)} sweeps, {n_thr} with a Thr* -> {out / 'campaign.csv'}; next: extods fit {out}")
    _plot(out, args, "campaign")
    return 0


# -- fit --------------------------------------------------------------------------------------------


def cmd_fit(args: argparse.Namespace) -> int:
    from extods.experiments.fit import points_table, run_fit, summary_lines
    from extods.experiments.runs import ExperimentError

    if args.out:
        result_file(args.out)
    try:
        result, out, skipped = run_fit(args.dirs, train=args.train, seed=args.seed, out=args.out)
    except ExperimentError as exc:
        raise _fail(exc) from None
    print(points_table(result))
    for line in summary_lines(result):
        print(line)
    if skipped:
        print(f"{skipped} sweep(s) without a Thr* left out")
    print(f"-> {out}")
    return 0


# -- registration -----------------------------------------------------------------------------------



def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number > 0")
    return value


def _fraction(text: str) -> float:
    value = _positive_float(text)
    if value > 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be in (0, 1]")
    return value


def _add_runs_args(p: argparse.ArgumentParser, *, reps_default: int = 5) -> None:
    p.add_argument("--config", required=True, help="case config (TOML)")
    p.add_argument("--impairment", help="impairment TOML (default: the config's [sim] impairment, else none)")
    p.add_argument("--reps", type=positive_int, default=reps_default,
                   help=f"repetitions; repetition r = 0..N-1 uses seed SEED + r (default {reps_default})")
    p.add_argument("--seed", type=int, help="base seed SEED (default: the config's seed)")
    p.add_argument("--mode", choices=("sim", "live"), default="sim",
                   help="sim: virtual time (default); live: one `extods run` (real processes, UDP) per run")
    p.add_argument("--jobs", type=positive_int, default=1,
                   help="runs at the same time (sim: worker processes; default 1)")
    p.add_argument("--max-iter", type=positive_int, help="iteration cap of every run (default: the config's)")
    p.add_argument("--tcc-s", type=_positive_float, help="sim: model Tcc as this constant (default: measured)")
    p.add_argument("--compute", choices=("auto", "measured", "modelled"), default="auto",
                   help="sim: Tlo measured or from the impairment's compute model (auto: model if given)")
    p.add_argument("--out", required=True, help="result folder (an existing one is resumed)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--no-plots", action="store_true", help="do not draw figures at the end")
    _add_executor_arg(p)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="static-threshold sweep with a wait-all baseline; Thr* and the reduction",
                       description="Run every static threshold --reps times (paired seeds) and the baseline; "
                                   "write DIR/runs/*, DIR/sweep.csv, DIR/sweep_summary.json and DIR/report.md.")
    _add_runs_args(p)
    p.add_argument("--thresholds", default=PAPER_THRESHOLDS,
                   help=f"static thresholds in seconds, comma separated (default: the paper's {PAPER_THRESHOLDS})")
    p.add_argument("--no-baseline", action="store_true", help="leave out the baseline runs")
    p.add_argument("--baseline-policy", default="wait-all",
                   help="policy of the baseline (default wait-all; the paper's 'No Thr' was static:0.50)")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("campaign", help="one sweep per RTT/Tlo scaling of an impairment: points for extods fit",
                       description="Run the sweeps of a grid file (configs/campaign-grid.toml) into "
                                   "DIR/sweeps/rtt-X_tlo-Y/ and write DIR/campaign.csv and DIR/report.md.")
    p.add_argument("--config", required=True, help="case config (TOML)")
    p.add_argument("--grid", required=True, help="campaign grid (TOML): impairment, scales, thresholds, reps")
    p.add_argument("--jobs", type=positive_int, default=1, help="worker processes (default 1)")
    p.add_argument("--out", required=True, help="result folder (an existing one is resumed)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--no-plots", action="store_true", help="do not draw figures at the end")
    _add_executor_arg(p)
    p.set_defaults(func=cmd_campaign)

    p = sub.add_parser("fit", help="fit Thr* = alpha RTT_max + beta Tlo_max to campaign or sweep results",
                       description="Least squares without intercept on the points of campaign.csv files (or "
                                   "sweep_summary.json files), with a seeded train/held-out split; writes fit.json.")
    p.add_argument("dirs", nargs="+", metavar="DIR", help="campaign or sweep folders (or their csv/json files)")
    p.add_argument("--train", type=_fraction, default=0.75, help="fraction of the points to fit on (default 0.75)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random split (default 0)")
    p.add_argument("--out", help="fit.json to write (default: the first DIR's fit.json)")
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("compare", help="threshold policies side by side under one impairment (paired seeds)",
                       description="Run every policy --reps times; write DIR/runs/<policy>/rep-N/, "
                                   "DIR/compare.csv, DIR/compare_summary.json and DIR/report.md.")
    _add_runs_args(p)
    p.add_argument("--policies", required=True,
                   help="comma separated policy specs, e.g. wait-all,static:0.20,dynamic:thr0=0.2,batch=5")
    p.add_argument("--admm", help="comma separated ADMM methods to run every policy with, e.g. "
                                  "plain,adaptive,accelerated (entries of compare_summary.json gain admm)")
    p.add_argument("--algorithm", help="comma separated coordination schemes to run every policy with: admm,aladin "
                                       "(crossed with --admm and the policies; docs/coordination.md)")
    p.set_defaults(func=cmd_compare)
