"""What sweeps and comparisons share: one CSV row per run, statistics of a group of runs, files."""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from extods.case.config import ConfigError, load_config
from extods.experiments.runs import ExperimentError, RunResult
from extods.experiments.stats import mean_std

__all__ = ["areas_of", "base_seed", "group_stats", "num", "run_columns", "run_row", "write_csv"]


def base_seed(config_path: str | Path, given: int | None) -> int:
    """The seed of repetition 1: ``given``, or the case config's ``seed``."""
    if given is not None:
        return given

    try:
        return load_config(config_path).seed
    except ConfigError as exc:
        raise ExperimentError(str(exc)) from None


def num(value: Any) -> float | None:
    """A finite float, or None (missing, null, NaN, not a number)."""
    if value is None or isinstance(value, bool):
        return None
    try:
        out = float(value)
    except (TypeError, ValueError):
        return None
    return out if math.isfinite(out) else None


def areas_of(results: Iterable[RunResult]) -> list[int]:
    """Every area number that appears in the runs' summaries, sorted."""
    found: set[int] = set()
    for r in results:
        for a in (r.summary or {}).get("areas") or []:
            if isinstance(a, dict) and a.get("area") is not None:
                found.add(int(a["area"]))
    return sorted(found)


def _lu_by_area(summary: dict[str, Any]) -> dict[int, float | None]:
    return {int(a["area"]): num(a.get("lu_percent")) for a in summary.get("areas") or [] if isinstance(a, dict)}


def mean_t_k_s(summary: dict[str, Any]) -> float | None:
    """Mean time per iteration, total time / iterations."""
    t, k = num(summary.get("total_time_s")), num(summary.get("iterations"))
    return t / k if t is not None and k else None


def max_residual(summary: dict[str, Any]) -> float | None:
    """The larger of the final primal and dual residuals (what the stopping rule compares with epsilon)."""
    vals = [v for v in (num(summary.get("max_primal_residual")), num(summary.get("max_dual_residual")))
            if v is not None]
    return max(vals) if vals else None


def run_columns(areas: Sequence[int], *, first: Sequence[str]) -> list[str]:
    return [*first, "rep", "seed", "converged", "iterations", "total_time_s", "mean_t_k_s",
            *[f"lu_percent_area{a}" for a in areas], "rtt_max_s", "t_lo_max_s", "max_primal_residual",
            "objective_gap_rel", "run_dir"]


def run_row(result: RunResult, root: Path, areas: Sequence[int]) -> dict[str, Any]:
    """One CSV row of a finished run (the task's own fields for one that failed: results left empty)."""
    task = result.task
    s = result.summary or {}
    row: dict[str, Any] = {
        "threshold_s": "" if task.threshold_s is None else f"{task.threshold_s:.3f}",
        "policy": task.policy.spec,
        "rep": task.rep,
        "seed": task.seed,
        "run_dir": os.path.relpath(task.run_dir, root),
    }
    if result.summary is None:
        row["converged"] = "error"
        return row
    lu = _lu_by_area(s)
    row.update({
        "converged": bool(s.get("converged")),
        "iterations": s.get("iterations"),
        "total_time_s": _fmt(num(s.get("total_time_s"))),
        "mean_t_k_s": _fmt(mean_t_k_s(s)),
        "rtt_max_s": _fmt(num(s.get("rtt_max_s"))),
        "t_lo_max_s": _fmt(num(s.get("t_lo_max_s"))),
        "max_primal_residual": _fmt(num(s.get("max_primal_residual"))),
        "objective_gap_rel": _fmt(num(s.get("objective_gap_rel"))),
    })
    for a in areas:
        row[f"lu_percent_area{a}"] = _fmt(lu.get(a))
    return row


def _fmt(value: float | None) -> str:
    return "" if value is None else repr(float(value))


def group_stats(results: Sequence[RunResult], reps_wanted: int, areas: Sequence[int]) -> dict[str, Any]:
    """Means and sample spreads (ddof=1) over the finished runs of one group (a threshold, a policy).

    ``converged_all`` holds only when all ``reps_wanted`` runs finished and every one converged.
    """
    done = [r.summary for r in results if r.summary is not None]
    its_mean, its_std = mean_std([num(s.get("iterations")) for s in done])
    t_mean, t_std = mean_std([num(s.get("total_time_s")) for s in done])
    lu = [_lu_by_area(s) for s in done]
    res_mean, res_std = mean_std([max_residual(s) for s in done])
    return {
        "converged_all": len(done) == reps_wanted and all(bool(s.get("converged")) for s in done),
        "converged_reps": sum(1 for s in done if s.get("converged")),
        "reps": len(done),
        "iterations_mean": its_mean,
        "iterations_std": its_std,
        "total_time_s_mean": t_mean,
        "total_time_s_std": t_std,
        "mean_t_k_s_mean": mean_std([mean_t_k_s(s) for s in done])[0],
        "lu_percent_mean": [mean_std([x.get(a) for x in lu])[0] for a in areas],
        "max_primal_residual_mean": mean_std([num(s.get("max_primal_residual")) for s in done])[0],
        "max_residual_mean": res_mean,
        "max_residual_std": res_std,
        "objective_gap_rel_mean": mean_std([num(s.get("objective_gap_rel")) for s in done])[0],
        "rtt_max_s_mean": mean_std([num(s.get("rtt_max_s")) for s in done])[0],
        "t_lo_max_s_mean": mean_std([num(s.get("t_lo_max_s")) for s in done])[0],
        "failed_runs": [r.task.label for r in results if r.summary is None],
    }


def write_csv(path: Path, columns: Sequence[str], rows: Iterable[dict[str, Any]]) -> None:
    """A CSV with a header, written to a temporary file first (a reader never sees half a file)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(columns), extrasaction="ignore")
        w.writeheader()
        for row in rows:
            w.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in columns})
    os.replace(tmp, path)
