"""Figures of a policy comparison: compare_summary.json and runs/<policy>/rep-N/.

- ``compare_iterations_time``: iterations and total time per policy (bars, ±1 std);
- ``compare_lu``: LU percent per area, one hatched bar per policy;
- ``compare_residual``: the final max residual per policy (log scale);
- ``compare_threshold_time``: each policy's threshold over time in its first repetition, degraded
  intervals of the impairment schedule shaded (needs the run folders).

Standard deviations of LU and residual are not in compare_summary.json; they are computed from the
repetitions' summary.json files when the run folders are there.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.lines import Line2D

from extods.plots.common import (
    PlotError,
    Written,
    bar_style,
    finite,
    load_json,
    mean_std,
    new_figure,
    note,
    num,
    save,
    schedule_windows,
    series,
    shade_windows,
    styled,
    truthy,
)
from extods.plots.run import RunData, load_run


@dataclass
class PolicyResult:
    label: str
    converged_all: bool
    iterations: tuple[float, float]
    total_time_s: tuple[float, float]
    lu_percent: list[float]
    lu_std: list[float]
    max_residual: tuple[float, float]
    rep_dirs: list[Path] = field(default_factory=list)


@dataclass
class ComparisonData:
    path: Path
    summary: dict[str, Any]
    policies: list[PolicyResult]

    @property
    def n_areas(self) -> int:
        return max((len(p.lu_percent) for p in self.policies), default=0)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.]+", "-", text).strip("-").lower()


def _rep_dirs(folder: Path, label: str) -> list[Path]:
    runs = folder / "runs"
    if not runs.is_dir():
        return []
    for cand in (runs / label, *(d for d in runs.iterdir() if d.is_dir() and _slug(d.name) == _slug(label))):
        if cand.is_dir():
            reps = [d for d in cand.iterdir() if d.is_dir() and ((d / "summary.json").is_file()
                                                                  or (d / "iterations.csv").is_file())]
            return sorted(reps, key=lambda d: (len(d.name), d.name))
    return []


def _rep_summaries(dirs: list[Path]) -> list[dict[str, Any]]:
    out = []
    for d in dirs:
        p = d / "summary.json"
        if p.is_file():
            try:
                out.append(load_json(p))
            except PlotError:
                continue
    return out


def load_comparison(compare_dir: str | Path) -> ComparisonData:
    path = Path(compare_dir)
    summary = load_json(path / "compare_summary.json")
    entries = summary.get("policies")
    if not isinstance(entries, list):
        raise PlotError(f"{path / 'compare_summary.json'}: field policies must be a list (value {entries!r})")
    policies = []
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise PlotError(f"{path / 'compare_summary.json'}: policies[{i}] must be an object (value {e!r})")
        label = str(e.get("policy") or f"policy {i + 1}")
        dirs = _rep_dirs(path, str(e.get("slug") or label))
        reps = _rep_summaries(dirs)
        lu = [num(v) for v in e.get("lu_percent_mean") or []]
        lu_std = [math.nan] * len(lu)
        res = (num(e.get("max_residual_mean")), num(e.get("max_residual_std")))
        if reps:
            per_area = [[num(a.get("lu_percent")) for a in r.get("areas") or []] for r in reps]
            n = max(len(x) for x in per_area)
            stats = [mean_std(x[a] for x in per_area if a < len(x)) for a in range(n)]
            lu = lu or [m for m, _, _ in stats]
            lu_std = [s for _, s, _ in stats][: len(lu)]
            m, s, _ = mean_std(max(num(r.get("max_primal_residual")), num(r.get("max_dual_residual"))) for r in reps)
            res = (res[0] if finite(res[0]) else m, res[1] if finite(res[1]) else s)
        policies.append(PolicyResult(
            label=label, converged_all=truthy(e.get("converged_all")),
            iterations=(num(e.get("iterations_mean")), num(e.get("iterations_std"))),
            total_time_s=(num(e.get("total_time_s_mean")), num(e.get("total_time_s_std"))),
            lu_percent=lu, lu_std=lu_std, max_residual=res, rep_dirs=dirs,
        ))
    if not policies:
        raise PlotError(f"{path / 'compare_summary.json'}: no policies to compare")
    return ComparisonData(path, summary, policies)


# -- figures ---------------------------------------------------------------------------------------
def _bars(ax: Any, comp: ComparisonData, pick: str, ylabel: str, fmt: str, *, log: bool = False) -> None:
    x = np.arange(len(comp.policies))
    for i, p in enumerate(comp.policies):
        m, s = getattr(p, pick)
        if not finite(m):
            continue
        err = s if finite(s) else None
        ax.bar(x[i], m, width=0.6, yerr=err, ecolor="black", capsize=5, **bar_style(i))
        top = m + (err or 0.0)
        ax.annotate(fmt.format(m), (x[i], top), xytext=(0, 3), textcoords="offset points", ha="center",
                    va="bottom", fontsize=9)
    ax.set_xticks(x, [p.label + ("" if p.converged_all else "\n(not all converged)") for p in comp.policies])
    ax.set_ylabel(ylabel)
    ax.set_xlabel("policy")
    if log:
        ax.set_yscale("log")
        vals = [getattr(p, pick)[0] for p in comp.policies if finite(getattr(p, pick)[0]) and getattr(p, pick)[0] > 0]
        if vals:
            ax.set_ylim(min(vals) / 4, max(vals) * 4)
    else:
        ax.set_ylim(0, ax.get_ylim()[1] * 1.12)


def fig_iterations_time(comp: ComparisonData, out_dir: Path, *, pdf: bool) -> Written | None:
    if not any(finite(p.iterations[0]) or finite(p.total_time_s[0]) for p in comp.policies):
        return None
    with styled():
        fig, (ax_i, ax_t) = new_figure(9.0, 4.4, 1, 2)
        _bars(ax_i, comp, "iterations", "iterations to stop", "{:.1f}")
        ax_i.set_title("Iterations")
        _bars(ax_t, comp, "total_time_s", "total time T = Σ T(k) (s)", "{:.2f} s")
        ax_t.set_title("Total time")
        fig.suptitle("Iterations and total time per policy")
        note(ax_t, "error bars: ±1 std over repetitions", loc="upper right")
        return save(fig, out_dir, "compare_iterations_time", "Iterations and total time per policy", pdf=pdf)


def fig_lu(comp: ComparisonData, out_dir: Path, *, pdf: bool) -> Written | None:
    n = comp.n_areas
    if n == 0:
        return None
    with styled():
        fig, ax = new_figure(max(7.5, 1.3 * n + 2), 4.6)
        k = len(comp.policies)
        width = 0.8 / k
        x = np.arange(n)
        for i, p in enumerate(comp.policies):
            y = np.array((p.lu_percent + [math.nan] * n)[:n])
            e = np.array((p.lu_std + [math.nan] * n)[:n])
            err = np.nan_to_num(e, nan=0.0) if np.isfinite(e).any() else None
            ax.bar(x - 0.4 + width * (i + 0.5), y, width=width * 0.95, yerr=err, ecolor="black", capsize=3,
                   label=p.label, **bar_style(i))
        ax.set_xticks(x, [f"area {a + 1}" for a in range(n)])
        ax.set_ylim(0, 115)
        ax.set_ylabel("local updates on time, LU (%)")
        ax.set_xlabel("area (local controller)")
        ax.set_title("LU per area and policy")
        ax.legend(loc="upper center", ncol=min(k, 4), bbox_to_anchor=(0.5, 1.0))
        return save(fig, out_dir, "compare_lu", "Local updates on time (LU %) per area and policy", pdf=pdf)


def fig_residual(comp: ComparisonData, out_dir: Path, *, pdf: bool) -> Written | None:
    if not any(finite(p.max_residual[0]) and p.max_residual[0] > 0 for p in comp.policies):
        return None
    with styled():
        fig, ax = new_figure(6.5, 4.4)
        _bars(ax, comp, "max_residual", "final max residual, max(primal, dual) (pu)", "{:.2g}", log=True)
        ax.set_title("Final max residual per policy")
        return save(fig, out_dir, "compare_residual", "Final max residual per policy", pdf=pdf)


def fig_threshold_time(comp: ComparisonData, out_dir: Path, *, pdf: bool) -> Written | None:
    runs: list[tuple[str, RunData]] = []
    skipped: list[str] = []
    for p in comp.policies:
        for d in p.rep_dirs:
            try:
                run = load_run(d)
            except PlotError:
                continue
            if run.n and run.real_threshold():
                runs.append((f"{p.label} ({d.name})", run))
                break
            if run.n:  # wait-all: its safety ceiling is no threshold, and its lost-packet waits dwarf the rest
                skipped.append(p.label)
                break
    if not runs:
        return None
    with styled():
        fig, ax = new_figure(8.5, 4.6)
        t_end = 0.0
        handles: list[Any] = []
        for i, (label, run) in enumerate(runs):
            t = run.t_start_s()
            end = float(t[-1] + np.nan_to_num(run.t_k_s[-1], nan=0.0))
            t_end = max(t_end, end)
            st = series(i)
            (line,) = ax.step(np.append(t, end), np.append(run.threshold_s, run.threshold_s[-1]), where="post",
                              color=st["color"], linestyle=st["linestyle"], linewidth=1.8, label=f"{label}: threshold")
            handles.append(line)
            (line,) = ax.plot(t, run.d_k_s, linestyle="none", marker=st["marker"], color=st["color"], markersize=3.5,
                              alpha=0.7, label=f"{label}: wait D(k)")
            handles.append(line)
            ax.axvline(end, color=st["color"], linestyle=st["linestyle"], linewidth=0.9, alpha=0.8)
        summary = runs[0][1].summary or {}
        windows = schedule_windows(summary.get("impairment"), t_end,
                                   offset_s=num(summary.get("iterations_start_s")) if finite(
                                       summary.get("iterations_start_s")) else 0.0)
        handles = shade_windows(ax, windows) + handles
        if skipped:
            handles.append(Line2D([], [], linestyle="none", label="not drawn (no threshold): " + ", ".join(skipped)))
        ax.set_xlim(0, t_end)
        ax.set_ylim(bottom=0)
        ax.set_xlabel("time since the first iteration, Σ T(k) (s)")
        ax.set_ylabel("threshold and wait D(k) (s)")
        ax.set_title("Threshold over time per policy (vertical lines: end of each run)")
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
        return save(fig, out_dir, "compare_threshold_time", "Threshold and per-iteration wait over time per policy",
                    pdf=pdf)


def draw_comparison(comp: ComparisonData, out_dir: Path, *, pdf: bool = False) -> list[Written]:
    out = []
    for fn in (fig_iterations_time, fig_lu, fig_residual, fig_threshold_time):
        w = fn(comp, out_dir, pdf=pdf)
        if w is not None:
            out.append(w)
    return out


def comparison_tables(comp: ComparisonData) -> str:
    n = comp.n_areas

    def pm(pair: tuple[float, float], fmt: str) -> str:
        m, s = pair
        if not finite(m):
            return "-"
        return fmt.format(m) + (f" ± {fmt.format(s)}" if finite(s) and s > 0 else "")

    lines = ["| policy | converged (all reps) | iterations | total time (s) | max residual | "
             + " | ".join(f"LU{a + 1} (%)" for a in range(n)) + " |", "|" + " --- |" * (5 + n)]
    for p in comp.policies:
        lu = " | ".join(f"{v:.2f}" if finite(v) else "-" for v in (p.lu_percent + [math.nan] * n)[:n])
        res = f"{p.max_residual[0]:.3g}" if finite(p.max_residual[0]) else "-"
        lines.append(f"| {p.label} | {'yes' if p.converged_all else 'no'} | {pm(p.iterations, '{:.1f}')} | "
                     f"{pm(p.total_time_s, '{:.2f}')} | {res} | {lu} |")
    red, of = comp.summary.get("reduction_percent"), comp.summary.get("reduction_of")
    if finite(red):
        what = f"{of[0]} against {of[1]}" if isinstance(of, list) and len(of) == 2 else "last against first policy"
        lines += ["", f"- total time reduction, {what}: {red:.2f} %"]
    return "\n".join(lines)
