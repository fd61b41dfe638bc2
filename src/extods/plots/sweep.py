"""Figures of a threshold sweep: sweep.csv (one row per run), sweep_summary.json, runs/.

- ``sweep_iterations``, ``sweep_time_per_iteration``, ``sweep_total_time``: mean over repetitions
  against the threshold, standard deviation as error bars, the wait-all baseline as a horizontal
  line, thresholds where not every repetition converged marked, Thr* marked;
- ``sweep_lu``: LU percent per area against the threshold;
- ``sweep_convergence``: max residual and objective against iteration for a converging threshold
  (Thr*), a non-converging one and the baseline, read from their run folders.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.lines import Line2D

from extods.plots.common import (
    PlotError,
    Written,
    finite,
    fmt_s,
    load_json,
    markevery,
    mean_std,
    new_figure,
    note,
    num,
    read_rows,
    save,
    series,
    styled,
    truthy,
)
from extods.plots.run import RunData, load_run

BASELINE = None  # the group key of the wait-all rows (empty threshold_s)


@dataclass
class Group:
    """The runs at one threshold (or the baseline): their statistics."""

    threshold_s: float | None
    policy: str
    rows: list[dict[str, str]]
    iterations: tuple[float, float] = (math.nan, math.nan)
    total_time_s: tuple[float, float] = (math.nan, math.nan)
    mean_t_k_s: tuple[float, float] = (math.nan, math.nan)
    lu_percent: list[float] = field(default_factory=list)
    lu_std: list[float] = field(default_factory=list)
    converged_all: bool = False
    reps: int = 0


@dataclass
class SweepData:
    path: Path
    summary: dict[str, Any]
    rows: list[dict[str, str]]
    groups: list[Group]  # thresholds ascending
    baseline: Group | None
    n_areas: int

    @property
    def thr_star_s(self) -> float | None:
        v = self.summary.get("thr_star_s")
        return float(v) if finite(v) else None

    def run_dir(self, row: dict[str, str]) -> Path | None:
        rel = (row.get("run_dir") or "").strip()
        if not rel:
            return None
        p = Path(rel)
        p = p if p.is_absolute() else self.path / p
        return p if (p / "iterations.csv").is_file() or (p / "summary.json").is_file() else None


def _lu_columns(rows: list[dict[str, str]], summary: dict[str, Any]) -> int:
    n = 0
    if rows:
        while f"lu_percent_area{n + 1}" in rows[0]:
            n += 1
    for t in summary.get("thresholds") or []:
        if isinstance(t, dict) and isinstance(t.get("lu_percent_mean"), list):
            n = max(n, len(t["lu_percent_mean"]))
    return n


def _group_stats(g: Group, n_areas: int) -> None:
    m, s, n = mean_std(num(r.get("iterations")) for r in g.rows)
    g.iterations, g.reps = (m, s), n
    m, s, _ = mean_std(num(r.get("total_time_s")) for r in g.rows)
    g.total_time_s = (m, s)
    g.mean_t_k_s = mean_std(num(r.get("mean_t_k_s")) for r in g.rows)[:2]
    g.lu_percent, g.lu_std = [], []
    for a in range(1, n_areas + 1):
        m, s, _ = mean_std(num(r.get(f"lu_percent_area{a}")) for r in g.rows)
        g.lu_percent.append(m)
        g.lu_std.append(s)
    g.converged_all = bool(g.rows) and all(truthy(r.get("converged")) for r in g.rows)


def _overlay_summary(g: Group, entry: dict[str, Any]) -> None:
    """The sweep's own statistics win over ours where it has them (same numbers as its report)."""
    if finite(entry.get("iterations_mean")):
        g.iterations = (float(entry["iterations_mean"]), num(entry.get("iterations_std")))
    if finite(entry.get("total_time_s_mean")):
        g.total_time_s = (float(entry["total_time_s_mean"]), num(entry.get("total_time_s_std")))
    if isinstance(entry.get("lu_percent_mean"), list) and entry["lu_percent_mean"]:
        g.lu_percent = [num(v) for v in entry["lu_percent_mean"]]
        if len(g.lu_std) != len(g.lu_percent):
            g.lu_std = [math.nan] * len(g.lu_percent)
    if finite(entry.get("mean_t_k_s_mean")) and not finite(g.mean_t_k_s[0]):
        g.mean_t_k_s = (float(entry["mean_t_k_s_mean"]), math.nan)
    if "converged_all" in entry:
        g.converged_all = truthy(entry["converged_all"])
    if finite(entry.get("reps")):
        g.reps = int(entry["reps"])


def load_sweep(sweep_dir: str | Path) -> SweepData:
    path = Path(sweep_dir)
    summary_path = path / "sweep_summary.json"
    summary = load_json(summary_path) if summary_path.is_file() else {}
    rows = read_rows(path / "sweep.csv")
    if rows and "threshold_s" not in rows[0]:
        raise PlotError(f"{path / 'sweep.csv'}: no threshold_s column (columns: {', '.join(rows[0])})")
    n_areas = _lu_columns(rows, summary)
    by_key: dict[float | None, Group] = {}
    for r in rows:
        thr = num(r.get("threshold_s"))
        key = thr if math.isfinite(thr) else BASELINE
        if key not in by_key:
            by_key[key] = Group(key, (r.get("policy") or "").strip() or ("wait-all" if key is None else "static"), [])
        by_key[key].rows.append(r)
    for g in by_key.values():
        _group_stats(g, n_areas)
    for entry in summary.get("thresholds") or []:
        if not isinstance(entry, dict) or not finite(entry.get("threshold_s")):
            continue
        thr = float(entry["threshold_s"])
        key = next((k for k in by_key if k is not None and math.isclose(k, thr, rel_tol=1e-9, abs_tol=1e-12)), None)
        if key is None:
            by_key[thr] = g = Group(thr, "static", [])
            g.lu_percent = [math.nan] * n_areas
            g.lu_std = [math.nan] * n_areas
        else:
            g = by_key[key]
        _overlay_summary(g, entry)
    base = by_key.pop(BASELINE, None)
    b = summary.get("baseline")
    if isinstance(b, dict) and finite(b.get("iterations_mean")):
        if base is None:
            base = Group(None, str(b.get("policy") or "wait-all"), [])
        _overlay_summary(base, b)
    groups = sorted(by_key.values(), key=lambda g: g.threshold_s or 0.0)
    if not groups and base is None:
        raise PlotError(f"{path}: no sweep results to plot (sweep.csv has no rows, sweep_summary.json no thresholds)")
    return SweepData(path, summary, rows, groups, base, n_areas)


# -- figures ---------------------------------------------------------------------------------------
def _vs_threshold(sweep: SweepData, out_dir: Path, *, pdf: bool, stem: str, pick: str, ylabel: str,
                  title: str, caption: str, fmt: str) -> Written | None:
    groups = [g for g in sweep.groups if finite(getattr(g, pick)[0])]
    if not groups:
        return None
    with styled():
        fig, ax = new_figure(7.5, 4.6)
        x = np.array([g.threshold_s for g in groups], dtype=float)
        m = np.array([getattr(g, pick)[0] for g in groups])
        s = np.nan_to_num(np.array([getattr(g, pick)[1] for g in groups]), nan=0.0)
        ok = np.array([g.converged_all for g in groups])
        ax.plot(x, m, color="black", linewidth=1.0, zorder=1)
        if ok.any():
            ax.errorbar(x[ok], m[ok], yerr=s[ok], linestyle="none", marker="o", color="black", markersize=6,
                        label="all repetitions converged", zorder=3)
        if (~ok).any():
            ax.errorbar(x[~ok], m[~ok], yerr=s[~ok], linestyle="none", marker="X", color=series(2)["color"],
                        markersize=9, markeredgecolor="black", markeredgewidth=0.6,
                        label="not every repetition converged", zorder=3)
        base = sweep.baseline
        if base is not None and finite(getattr(base, pick)[0]):
            bm, bs = getattr(base, pick)
            spread = f" ± {fmt.format(bs)}" if finite(bs) and bs > 0 else ""
            ax.axhline(bm, color=series(1)["color"], linestyle="--", linewidth=1.5,
                       label=f"{base.policy} baseline: {fmt.format(bm)}{spread}")
        star = sweep.thr_star_s
        if star is not None:
            ax.axvline(star, color="0.35", linestyle=":", linewidth=1.5, label=f"Thr* = {star:g} s")
        ax.set_xlabel("threshold Thr (s)")
        values = np.concatenate([m, [getattr(base, pick)[0]] if base is not None else []]).astype(float)
        values = values[np.isfinite(values)]
        if len(values) and values.min() > 0 and values.max() > 10 * values.min():
            # runs that never converge dwarf the converging ones: a log axis keeps Thr* and the baseline apart
            ax.set_yscale("log")
            ylabel += ", log scale"
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.set_xticks(x)
        ax.tick_params(axis="x", labelrotation=45 if len(x) > 10 else 0)
        handles, labels = ax.get_legend_handles_labels()
        reps = sorted({g.reps for g in groups if g.reps})
        if reps:
            handles.append(Line2D([], [], linestyle="none"))
            labels.append("error bars: ±1 std over " + "/".join(str(r) for r in reps) + " repetitions")
        ax.legend(handles, labels, loc="best")
        return save(fig, out_dir, stem, caption, pdf=pdf)


def fig_iterations(sweep: SweepData, out_dir: Path, *, pdf: bool) -> Written | None:
    return _vs_threshold(sweep, out_dir, pdf=pdf, stem="sweep_iterations", pick="iterations",
                         ylabel="iterations to stop", title="Iterations against threshold",
                         caption="Iterations against threshold", fmt="{:.1f}")


def fig_time_per_iteration(sweep: SweepData, out_dir: Path, *, pdf: bool) -> Written | None:
    return _vs_threshold(sweep, out_dir, pdf=pdf, stem="sweep_time_per_iteration", pick="mean_t_k_s",
                         ylabel="mean time per iteration T(k) (s)", title="Mean time per iteration against threshold",
                         caption="Mean time per iteration against threshold", fmt="{:.3f} s")


def fig_total_time(sweep: SweepData, out_dir: Path, *, pdf: bool) -> Written | None:
    return _vs_threshold(sweep, out_dir, pdf=pdf, stem="sweep_total_time", pick="total_time_s",
                         ylabel="total time T = Σ T(k) (s)", title="Total time against threshold",
                         caption="Total time against threshold", fmt="{:.2f} s")


def fig_lu(sweep: SweepData, out_dir: Path, *, pdf: bool) -> Written | None:
    groups = [g for g in sweep.groups if any(finite(v) for v in g.lu_percent)]
    if not groups or sweep.n_areas == 0:
        return None
    with styled():
        fig, ax = new_figure(7.5, 4.6)
        x = np.array([g.threshold_s for g in groups], dtype=float)
        for a in range(sweep.n_areas):
            y = np.array([g.lu_percent[a] if a < len(g.lu_percent) else math.nan for g in groups])
            e = np.nan_to_num(np.array([g.lu_std[a] if a < len(g.lu_std) else math.nan for g in groups]), nan=0.0)
            ax.errorbar(x, y, yerr=e, label=f"area {a + 1}", markersize=6, **series(a))
        ax.set_xlabel("threshold Thr (s)")
        ax.set_ylabel("local updates on time, LU (%)")
        ax.set_ylim(-3, 105)
        ax.set_xticks(x)
        star = sweep.thr_star_s
        if star is not None:
            ax.axvline(star, color="0.35", linestyle=":", linewidth=1.5, label=f"Thr* = {star:g} s")
        ax.set_title("LU per area against threshold")
        ax.legend(loc="lower right", ncol=2)
        return save(fig, out_dir, "sweep_lu", "Local updates on time (LU %) per area against threshold", pdf=pdf)


def _pick_run(sweep: SweepData, group: Group, *, want_converged: bool) -> RunData | None:
    rows = sorted(group.rows, key=lambda r: num(r.get("rep")))
    rows.sort(key=lambda r: truthy(r.get("converged")) != want_converged)  # preferred outcome first
    for r in rows:
        d = sweep.run_dir(r)
        if d is None:
            continue
        try:
            run = load_run(d)
        except PlotError:
            continue
        if run.n:
            return run
    return None


def convergence_choices(sweep: SweepData) -> list[tuple[str, RunData]]:
    """(label, run) for Thr* (or the smallest converging threshold), the largest non-converging one
    below it (or any), and the baseline: the runs the convergence figure compares."""
    out: list[tuple[str, RunData]] = []
    conv = [g for g in sweep.groups if g.converged_all]
    star = sweep.thr_star_s
    good = next((g for g in conv if star is not None and math.isclose(g.threshold_s or 0, star, rel_tol=1e-9)), None)
    good = good or (conv[0] if conv else None)
    bad_all = [g for g in sweep.groups if not g.converged_all]
    bad = None
    if bad_all:
        below = [g for g in bad_all if good is None or (g.threshold_s or 0) < (good.threshold_s or 0)]
        bad = (below or bad_all)[-1]
    for g, want, what in ((good, True, "converging"), (bad, False, "not converging")):
        if g is None:
            continue
        run = _pick_run(sweep, g, want_converged=want)
        if run is not None:
            out.append((f"Thr = {g.threshold_s:g} s ({what})", run))
    if sweep.baseline is not None:
        run = _pick_run(sweep, sweep.baseline, want_converged=True)
        if run is not None:
            out.append((f"{sweep.baseline.policy} baseline", run))
    return out


def fig_convergence(sweep: SweepData, out_dir: Path, *, pdf: bool) -> Written | None:
    choices = convergence_choices(sweep)
    if not choices:
        return None
    with styled():
        fig, (ax_r, ax_o) = new_figure(7.5, 6.4, 2, 1, sharex=True)
        central = None
        step = markevery(max(run.n for _, run in choices))
        for i, (label, run) in enumerate(choices):
            st = series(i)
            every = ((i * step) // len(choices), step)  # staggered so overlapping curves keep their markers
            res = run.max_residual()
            res = np.where(res > 0, res, np.nan)
            caption = "converged" if (run.summary or {}).get("converged") else "stopped"  # a legend's words
            ax_r.semilogy(run.k, res, label=f"{label}: {caption} at k = {run.n}", markevery=every, **st)
            ax_o.plot(run.k, run.objective, label=label, markevery=every, **st)
            c = (run.summary or {}).get("centralized_objective")
            central = c if finite(c) else central
        if central is not None:
            ax_o.axhline(central, color="0.4", linestyle=(0, (1, 1)), linewidth=1.4,
                         label=f"centralized optimum ({central:.4g})")
        ax_r.set_ylabel("max residual, max(primal, dual) (pu)")
        ax_o.set_ylabel("objective (pu²)")
        ax_o.set_xlabel("iteration k")
        fig.suptitle("Convergence at a converging and a non-converging threshold")
        ax_r.legend(loc="best")
        ax_o.legend(loc="best")
        vals = np.concatenate([r.objective[np.isfinite(r.objective)] for _, r in choices])
        if vals.size > 10:  # the first iterations' objective can dwarf the rest
            lo, hi = np.percentile(vals, [2, 95])
            if central is not None:
                lo, hi = min(lo, central), max(hi, central)
            span = hi - lo or 1.0
            ax_o.set_ylim(lo - 0.3 * span, hi + 0.6 * span)
        if not any(np.isfinite(r.objective).any() for _, r in choices[1:2]) and len(choices) > 1:
            note(ax_o, f"{choices[1][0]}: no objective (an area never delivered)", loc="lower left")
        return save(fig, out_dir, "sweep_convergence",
                    "Max residual and objective against iteration, converging and non-converging thresholds", pdf=pdf)


def draw_sweep(sweep: SweepData, out_dir: Path, *, pdf: bool = False) -> list[Written]:
    out = []
    for fn in (fig_iterations, fig_time_per_iteration, fig_total_time, fig_lu, fig_convergence):
        w = fn(sweep, out_dir, pdf=pdf)
        if w is not None:
            out.append(w)
    return out


def _pm(pair: tuple[float, float], fmt: str) -> str:
    m, s = pair
    if not finite(m):
        return "-"
    return fmt.format(m) + (f" ± {fmt.format(s)}" if finite(s) and s > 0 else "")


def sweep_tables(sweep: SweepData) -> str:
    n = sweep.n_areas
    head = "| threshold (s) | converged (all reps) | reps | iterations | mean T(k) (s) | total time (s) | " + \
        " | ".join(f"LU{a + 1} (%)" for a in range(n)) + " |"
    lines = [head, "|" + " --- |" * (6 + n)]
    rows = [*sweep.groups, *([sweep.baseline] if sweep.baseline else [])]
    for g in rows:
        thr = f"{g.threshold_s:g}" if g.threshold_s is not None else f"{g.policy} (baseline)"
        lu = " | ".join(f"{v:.2f}" if finite(v) else "-" for v in (g.lu_percent + [math.nan] * n)[:n])
        lines.append(f"| {thr} | {'yes' if g.converged_all else 'no'} | {g.reps} | {_pm(g.iterations, '{:.1f}')} | "
                     f"{_pm(g.mean_t_k_s, '{:.4f}')} | {_pm(g.total_time_s, '{:.2f}')} | {lu} |")
    s = sweep.summary
    facts = []
    if sweep.thr_star_s is not None:
        facts.append(f"- optimal static threshold Thr* = {sweep.thr_star_s:g} s")
    if finite(s.get("reduction_percent")):
        facts.append(f"- total time reduction at Thr* against the baseline: {s['reduction_percent']:.2f} %")
    if finite(s.get("rtt_max_s")) or finite(s.get("t_lo_max_s")):
        facts.append(f"- RTT_max = {fmt_s(s.get('rtt_max_s'), 4)} s, Tlo_max = {fmt_s(s.get('t_lo_max_s'), 4)} s")
    return "\n".join(lines) + ("\n\n" + "\n".join(facts) if facts else "")
