"""A static-threshold sweep: every threshold times every repetition, plus the wait-all baseline.

Folder layout (DIR = the sweep's folder)::

    DIR/runs/thr-0.200/rep-1/     one run: summary.json, iterations.csv, ... (and task.json)
    DIR/runs/wait-all/rep-1/      the baseline (wait-all unless told otherwise), same impairment and seeds
    DIR/sweep.csv                 one row per run
    DIR/sweep_summary.json        per threshold statistics, Thr*, baseline, reduction
    DIR/report.md                 the tables, and links to DIR/figures/*.png

Repetition ``r`` (folders rep-1 .. rep-N, ``r`` = 0 .. N-1) runs with seed ``base_seed + r`` at every
threshold and for the baseline, so comparisons between thresholds are paired.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from extods.experiments.common import areas_of, base_seed, group_stats, num, run_columns, run_row, write_csv
from extods.experiments.executor import ExecutorSpec, execute_tasks
from extods.experiments.report import figures_section, fmt, md_table, pm, write_text
from extods.experiments.runs import (
    ExperimentError,
    PolicyChoice,
    RunResult,
    RunTask,
    file_digest,
)
from extods.experiments.stats import ThresholdOutcome, mean_std, reduction_percent, select_thr_star
from extods.results.writer import write_json

__all__ = ["SWEEP_COLUMNS_FIRST", "SweepSpec", "aggregate_sweep", "parse_thresholds", "plan_sweep",
           "run_sweep", "threshold_folder", "write_sweep"]

SWEEP_COLUMNS_FIRST = ("threshold_s", "policy")
BASELINE_POLICY = "wait-all"


def threshold_folder(threshold_s: float) -> str:
    """``thr-0.200``: thresholds are kept to the millisecond."""
    return f"thr-{threshold_s:.3f}"


def parse_thresholds(text: str | Sequence[float], *, where: str = "--thresholds") -> tuple[float, ...]:
    """``"0.10,0.15,0.20"`` (or numbers) -> sorted thresholds in seconds, rounded to 1 ms, distinct, > 0."""
    items = text.split(",") if isinstance(text, str) else list(text)
    out: list[float] = []
    for item in items:
        try:
            value = float(item)
        except (TypeError, ValueError):
            raise ExperimentError(f"{where}: {item!r} is not a number of seconds") from None
        if not math.isfinite(value) or value < 0.001:
            raise ExperimentError(f"{where}: {item!r} must be a finite number of seconds >= 0.001")
        out.append(round(value, 3))
    if not out:
        raise ExperimentError(f"{where}: no thresholds")
    dup = sorted({x for x in out if out.count(x) > 1})
    if dup:
        raise ExperimentError(f"{where}: {dup[0]:.3f} s is listed twice (thresholds are kept to 1 ms)")
    return tuple(sorted(out))


@dataclass(frozen=True)
class SweepSpec:
    """What a sweep runs. Paths are made absolute by :func:`plan_sweep`."""

    config_path: Path
    thresholds_s: tuple[float, ...]
    reps: int = 5
    impairment_path: Path | None = None
    baseline: bool = True
    base_seed: int | None = None  # None: the case config's seed
    mode: str = "sim"
    rtt_scale: float = 1.0
    tlo_scale: float = 1.0
    max_iter: int | None = None
    tcc_s: float | None = None
    compute: str = "auto"
    baseline_policy: PolicyChoice = field(default_factory=lambda: PolicyChoice(BASELINE_POLICY, BASELINE_POLICY))
    extra: dict[str, Any] = field(default_factory=dict)  # copied into sweep_summary.json (campaign info)


def plan_sweep(spec: SweepSpec, out_dir: Path, *, base_seed: int | None = None) -> list[RunTask]:
    """The sweep's runs: thresholds in ascending order (the slow, non-converging ones first), then the baseline."""
    if spec.reps < 1:
        raise ExperimentError(f"--reps must be >= 1, got {spec.reps}")
    if spec.mode not in ("sim", "live"):
        raise ExperimentError(f"--mode must be sim or live, got {spec.mode!r}")
    if spec.mode == "live" and (spec.max_iter is not None or spec.tcc_s is not None
                                or spec.rtt_scale != 1.0 or spec.tlo_scale != 1.0):
        raise ExperimentError("--mode live runs the case as configured: --max-iter, --tcc-s and scaled "
                              "impairments are for simulation")
    out_dir = Path(out_dir).resolve()
    config = Path(spec.config_path).resolve()
    imp = Path(spec.impairment_path).resolve() if spec.impairment_path is not None else None
    digests = (file_digest(config), file_digest(imp))
    seed0 = base_seed(spec.config_path, spec.base_seed) if base_seed is None else base_seed
    groups: list[tuple[str, PolicyChoice, float | None]] = [
        (threshold_folder(t), PolicyChoice(f"static:{t:.3f}", "static", (("threshold_s", t),)), t)
        for t in spec.thresholds_s
    ]
    if spec.baseline:
        groups.append((spec.baseline_policy.slug, spec.baseline_policy, None))
    tasks = []
    for folder, policy, thr in groups:
        for r in range(spec.reps):
            label = f"runs/{folder}/rep-{r + 1}"
            tasks.append(RunTask(
                run_dir=str(out_dir / label), label=label, policy=policy, seed=seed0 + r, rep=r + 1,
                config_path=str(config), impairment_path=None if imp is None else str(imp),
                rtt_scale=spec.rtt_scale, tlo_scale=spec.tlo_scale, max_iter=spec.max_iter, tcc_s=spec.tcc_s,
                compute=spec.compute, mode=spec.mode, threshold_s=thr, digests=digests,
            ))
    return tasks


def aggregate_sweep(spec: SweepSpec, results: Sequence[RunResult], *, base_seed: int) -> dict[str, Any]:
    """sweep_summary.json from the runs' results."""
    areas = areas_of(results)
    thresholds = []
    for t in spec.thresholds_s:
        group = [r for r in results if r.task.threshold_s == t]
        thresholds.append({"threshold_s": t, "policy": f"static:{t:.3f}", **group_stats(group, spec.reps, areas)})
    thr_star = select_thr_star([ThresholdOutcome(x["threshold_s"], x["converged_all"], x["total_time_s_mean"])
                                for x in thresholds])
    star = next((x for x in thresholds if x["threshold_s"] == thr_star), None)
    baseline = None
    if spec.baseline:
        group = [r for r in results if r.task.threshold_s is None]
        baseline = {"policy": spec.baseline_policy.spec, **group_stats(group, spec.reps, areas)}
    finished = [r.summary for r in results if r.summary is not None]
    rtt_mean, rtt_std = mean_std([num(s.get("rtt_max_s")) for s in finished])
    tlo_mean, tlo_std = mean_std([num(s.get("t_lo_max_s")) for s in finished])
    return {
        "kind": "sweep",
        "mode": spec.mode,
        "config": str(Path(spec.config_path).resolve()),
        "impairment": None if spec.impairment_path is None else str(Path(spec.impairment_path).resolve()),
        "rtt_scale": spec.rtt_scale,
        "tlo_scale": spec.tlo_scale,
        "reps": spec.reps,
        "base_seed": base_seed,
        "seeds": [base_seed + r for r in range(spec.reps)],
        "max_iter": spec.max_iter,
        "areas": areas,
        "thresholds": thresholds,
        "thr_star_s": thr_star,
        "thr_star_total_time_s_mean": star["total_time_s_mean"] if star else None,
        "thr_star_iterations_mean": star["iterations_mean"] if star else None,
        "baseline": baseline,
        "reduction_percent": reduction_percent(baseline["total_time_s_mean"] if baseline else None,
                                               star["total_time_s_mean"] if star else None),
        # the paper's RTT_max / Tlo_max (means of the slowest area), averaged over every run of the sweep
        "rtt_max_s": rtt_mean,
        "rtt_max_s_std": rtt_std,
        "t_lo_max_s": tlo_mean,
        "t_lo_max_s_std": tlo_std,
        "runs": len(results),
        "failed_runs": [r.task.label for r in results if r.summary is None],
        **spec.extra,
    }


def _report(out_dir: Path, summary: dict[str, Any]) -> str:
    areas = summary["areas"]
    lines = [f"# Threshold sweep {out_dir.name}", ""]
    lines.append(f"- case config: `{summary['config']}`")
    lines.append(f"- impairment: `{summary['impairment']}`" + (
        f" scaled RTT x{summary['rtt_scale']:g}, Tlo x{summary['tlo_scale']:g}"
        if (summary["rtt_scale"], summary["tlo_scale"]) != (1.0, 1.0) else ""))
    lines.append(f"- mode {summary['mode']}, {summary['reps']} repetition(s) per threshold, seeds "
                 f"{', '.join(str(s) for s in summary['seeds'])}"
                 + (f", at most {summary['max_iter']} iterations" if summary.get("max_iter") else ""))
    lines.append(f"- RTT_max {fmt(summary['rtt_max_s'], 1, scale=1000)} ms, Tlo_max "
                 f"{fmt(summary['t_lo_max_s'], 1, scale=1000)} ms (slowest area, mean over all runs)")
    thr = summary["thr_star_s"]
    lines.append(f"- **Thr* = {fmt(thr)} s**" if thr is not None else "- **Thr*: none** (no threshold converged "
                                                                          "in every repetition)")
    if summary["reduction_percent"] is not None:
        lines.append(f"- total time at Thr* vs the baseline `{summary['baseline']['policy']}`: "
                     f"{fmt(summary['reduction_percent'], 2)} % lower")
    if summary["failed_runs"]:
        lines.append(f"- runs that failed (rerun the command to retry): {', '.join(summary['failed_runs'])}")
    lines += ["", "## Per threshold (mean ± sample std over repetitions)", ""]
    headers = ["Thr (s)", "converged", "iterations", "T (s)", "mean T(k) (s)",
               *[f"LU{a} (%)" for a in areas], "max residual"]
    rows = []
    entries = list(summary["thresholds"]) + ([summary["baseline"]] if summary["baseline"] else [])
    for x in entries:
        name = fmt(x["threshold_s"], 3) if "threshold_s" in x else f"baseline `{x['policy']}`"
        if x.get("threshold_s") == thr and thr is not None:
            name = f"**{name}** (Thr*)"
        rows.append([name, f"{x['converged_reps']}/{summary['reps']}", pm(x["iterations_mean"], x["iterations_std"], 1),
                     pm(x["total_time_s_mean"], x["total_time_s_std"], 2), fmt(x["mean_t_k_s_mean"], 3),
                     *[fmt(v, 1) for v in x["lu_percent_mean"]], fmt(x["max_residual_mean"], 6)])
    lines.append(md_table(headers, rows))
    lines += ["", figures_section(out_dir)]
    return "\n".join(lines).rstrip() + "\n"


def write_sweep(out_dir: Path, results: Sequence[RunResult], summary: dict[str, Any]) -> None:
    """sweep.csv, sweep_summary.json and report.md."""

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    areas = summary["areas"]
    write_csv(out_dir / "sweep.csv", run_columns(areas, first=SWEEP_COLUMNS_FIRST),
              [run_row(r, out_dir.resolve(), areas) for r in results])
    write_json(out_dir / "sweep_summary.json", summary)
    write_text(out_dir / "report.md", _report(out_dir, summary))


def run_sweep(spec: SweepSpec, out_dir: str | Path, *, jobs: int = 1, quiet: bool = False,
              label: str = "sweep", executor: ExecutorSpec | None = None) -> dict[str, Any]:
    """Plan, run (resuming), aggregate and write a sweep; returns sweep_summary.json's content."""
    out = Path(out_dir)
    seed0 = base_seed(spec.config_path, spec.base_seed)
    tasks = plan_sweep(spec, out, base_seed=seed0)
    results = execute_tasks(tasks, root=out.resolve(), jobs=jobs, label=label, quiet=quiet, executor=executor)
    summary = aggregate_sweep(spec, results, base_seed=seed0)
    write_sweep(out, results, summary)
    return summary
