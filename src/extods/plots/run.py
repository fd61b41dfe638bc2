"""Figures of one run (a folder written by ``extods sim`` or ``extods run``).

Reads summary.json (optional: a run that crashed has none), iterations.csv and area_iterations.csv
(each possibly cut short by a crash) and draws what the data allow:

- ``run_convergence``: primal and dual residuals (log scale) and the objective against iteration,
  the centralized optimum as a reference line;
- ``run_iteration_time``: T(k) = D(k) + Tcc(k) and the threshold against iteration;
- ``run_delays``: the threshold and every area's D(A,k) over time (cumulative T), degraded intervals
  of the impairment's schedules shaded;
- ``run_lu``: LU percent per area.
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
    bar_style,
    column,
    finite,
    load_json,
    markevery,
    new_figure,
    note,
    num,
    read_rows,
    save,
    schedule_windows,
    series,
    shade_windows,
    styled,
)
from extods.protocol.status import RunStatus

FIGURES_DIR = "figures"
# a threshold this far above every measured D(k) is a safety ceiling (wait-all), not a real threshold
CEILING_FACTOR = 5.0


@dataclass
class RunData:
    """What could be read of one run folder."""

    path: Path
    summary: dict[str, Any] | None
    k: np.ndarray
    threshold_s: np.ndarray
    d_k_s: np.ndarray
    t_cc_s: np.ndarray
    t_k_s: np.ndarray
    primal: np.ndarray
    dual: np.ndarray
    objective: np.ndarray
    area_rows: list[dict[str, str]] = field(default_factory=list)

    @property
    def n(self) -> int:
        return int(self.k.size)

    @property
    def policy_name(self) -> str:
        pol = (self.summary or {}).get("policy")
        if isinstance(pol, dict):
            return str(pol.get("name", "policy unknown"))
        return str(pol) if pol else "policy unknown"

    @property
    def label(self) -> str:
        """A short description: policy, threshold, status."""
        s = self.summary or {}
        pol = s.get("policy") if isinstance(s.get("policy"), dict) else {}
        name = self.policy_name
        if name == "static" and finite(pol.get("threshold_s")):
            name = f"static {pol['threshold_s']:g} s"
        its = s.get("iterations", self.n)
        if self.summary is None:
            return f"{name}, incomplete (no summary.json): {self.n} iterations read"
        status = s.get("status", "?")
        if status == RunStatus.CONVERGED:
            return f"{name}, converged in {its} iterations"
        return f"{name}, not converged ({status}) after {its} iterations"

    def t_start_s(self) -> np.ndarray:
        """Time at the start of each iteration: the sum of T(j) for j < k (NaN T counted as 0)."""
        t = np.nan_to_num(self.t_k_s, nan=0.0)
        return np.concatenate([[0.0], np.cumsum(t)[:-1]]) if t.size else t

    def max_residual(self) -> np.ndarray:
        return np.fmax(self.primal, self.dual)

    def areas(self) -> list[int]:
        found = {int(num(r.get("area"))) for r in self.area_rows if math.isfinite(num(r.get("area")))}
        if self.summary:
            found |= {int(a["area"]) for a in self.summary.get("areas") or [] if finite(a.get("area"))}
        return sorted(found)

    def real_threshold(self) -> bool:
        """Whether the threshold column holds a waiting threshold (not wait-all's safety ceiling)."""
        thr = self.threshold_s[np.isfinite(self.threshold_s)]
        if thr.size == 0 or self.policy_name == "wait-all":
            return False
        d = self.d_k_s[np.isfinite(self.d_k_s)]
        return not (d.size and float(np.min(thr)) > CEILING_FACTOR * float(np.max(d)))


def load_run(run_dir: str | Path) -> RunData:
    """Read a run folder; PlotError when it holds neither summary.json nor iteration rows."""
    path = Path(run_dir)
    summary_path = path / "summary.json"
    summary = load_json(summary_path) if summary_path.is_file() else None
    rows = read_rows(path / "iterations.csv")
    rows = [r for r in rows if math.isfinite(num(r.get("k")))]
    rows.sort(key=lambda r: num(r["k"]))
    area_rows = read_rows(path / "area_iterations.csv")
    area_rows = [r for r in area_rows if math.isfinite(num(r.get("k"))) and math.isfinite(num(r.get("area")))
                 and r.get("outcome", "on_time") in ("on_time", "late", "lost")]
    if summary is None and not rows:
        raise PlotError(f"{path}: no run results to plot (no summary.json, no rows in iterations.csv)")
    return RunData(
        path=path, summary=summary, k=column(rows, "k"), threshold_s=column(rows, "threshold_s"),
        d_k_s=column(rows, "d_k_s"), t_cc_s=column(rows, "t_cc_s"), t_k_s=column(rows, "t_k_s"),
        primal=column(rows, "primal_residual"), dual=column(rows, "dual_residual"),
        objective=column(rows, "objective"), area_rows=area_rows,
    )


# -- figures ---------------------------------------------------------------------------------------
def fig_convergence(run: RunData, out_dir: Path, *, pdf: bool) -> Written | None:
    if run.n == 0:
        return None
    with styled():
        fig, (ax_r, ax_o) = new_figure(7.5, 6.4, 2, 1, sharex=True)
        every = markevery(run.n)
        thin = run.n > 200  # long runs: thinner lines so the two residuals stay apart
        lw = 0.9 if thin else 1.4
        ax_r.semilogy(run.k, run.primal, label="primal residual max|γ − τ|", markevery=every, linewidth=lw + 0.4,
                      zorder=3, **series(0))
        ax_r.semilogy(run.k, run.dual, label="dual residual max|τ(k) − τ(k−1)|", markevery=every, linewidth=lw,
                      alpha=0.85, zorder=2, **series(1))
        floor = _residual_floor(run)
        if floor is not None:
            ax_r.set_ylim(bottom=floor)
            ax_r.plot([], [], linestyle="none", label="(dual ≈ 0 without a fresh update: below the axis)")
        eps = (run.summary or {}).get("epsilon")
        if finite(eps):
            ax_r.axhline(eps, color="0.3", linestyle=(0, (2, 2)), linewidth=1.0, label=f"tolerance ε = {eps:g}")
        ax_r.set_ylabel("residual (pu)")
        fig.suptitle(f"Convergence: {run.label}")
        _legend_above(ax_r, ncol=2)
        summary = run.summary or {}
        if np.isfinite(run.objective).any():
            ax_o.plot(run.k, run.objective, label="DOPF objective Σ(w − 1)²", markevery=every, **series(2))
        central = summary.get("centralized_objective")
        if finite(central):
            ax_o.axhline(central, color="black", linestyle="--", linewidth=1.1,
                         label=f"centralized optimum ({central:.4g})")
        final, gap = summary.get("objective"), summary.get("objective_gap_rel")
        if not np.isfinite(run.objective).any():
            note(ax_o, "no objective recorded: some area never delivered a solution", loc="upper left")
            if finite(central) and central > 0:
                ax_o.set_ylim(0.9 * central, 1.15 * central)
        elif finite(final) and finite(gap):
            note(ax_o, f"final {final:.4g}, gap {100 * gap:+.3f} %", loc="lower right")
        _zoom_objective(ax_o, run.objective, central)
        ax_o.set_ylabel("objective (pu²)")
        ax_o.set_xlabel("iteration k")
        _legend_above(ax_o)
        return save(fig, out_dir, "run_convergence", "Residuals and objective against iteration", pdf=pdf)


def _legend_above(ax: Any, ncol: int = 3) -> None:
    """The legend in a row just above the axes, where it hides no data."""
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(handles, labels, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=ncol, borderaxespad=0.2,
                  frameon=False)


def _residual_floor(run: RunData) -> float | None:
    """A bottom for the residual axis when the dual residual drops to round-off (stale iterates)."""
    res = np.concatenate([run.primal, run.dual])
    res = res[np.isfinite(res) & (res > 0)]
    if res.size == 0:
        return None
    meaningful = np.concatenate([run.primal[np.isfinite(run.primal) & (run.primal > 0)],
                                 run.dual[np.isfinite(run.dual) & (run.dual > 1e-11)]])
    lo = float(np.min(meaningful)) if meaningful.size else float(np.min(res))
    if float(np.min(res)) < 1e-11 and lo > 1e-11:
        return 10 ** math.floor(math.log10(lo) - 1)
    return None


def _zoom_objective(ax: Any, objective: np.ndarray, central: Any) -> None:
    """Keep the first iterations' large objectives from flattening the tail onto the reference line."""
    vals = objective[np.isfinite(objective)]
    if vals.size < 10:
        return
    tail = vals[vals.size // 10:]
    lo, hi = float(np.min(tail)), float(np.max(tail))
    if finite(central):
        lo, hi = min(lo, central), max(hi, central)
    span = hi - lo or abs(hi) * 0.05 or 1.0
    full_lo, full_hi = float(np.min(vals)), float(np.max(vals))
    if full_hi - full_lo > 4 * span:  # the start dominates: zoom on the rest, say so
        ax.set_ylim(lo - 0.5 * span, hi + 0.5 * span)
        note(ax, "y axis zoomed on iterations after the first 10 %", loc="upper left")


def fig_iteration_time(run: RunData, out_dir: Path, *, pdf: bool) -> Written | None:
    if run.n == 0 or not np.isfinite(run.t_k_s).any():
        return None
    with styled():
        fig, ax = new_figure()
        every = markevery(run.n)
        ax.plot(run.k, run.t_k_s, label="T(k) = D(k) + Tcc(k)", markevery=every, **series(0))
        if run.real_threshold():
            ax.step(run.k, run.threshold_s, where="post", color=series(2)["color"], linestyle="--", linewidth=1.6,
                    label="threshold Thr(k)")
        else:
            ceiling = run.threshold_s[np.isfinite(run.threshold_s)]
            if ceiling.size:
                ax.plot([], [], linestyle="none",
                        label=f"no threshold ({run.policy_name}; safety ceiling {float(ceiling.max()):g} s)")
        t_k = run.t_k_s[np.isfinite(run.t_k_s) & (run.t_k_s > 0)]
        if t_k.size > 2 and float(t_k.max()) > 10 * float(np.median(t_k)):
            # a few very long iterations (a lost update waited out to the ceiling) would flatten the rest
            ax.set_yscale("log")
            ax.plot([], [], linestyle="none", label="log scale: a few iterations were far longer")
            where = "best"
        else:
            top = float(np.nanmax(run.t_k_s))
            if run.real_threshold():
                top = max(top, float(np.nanmax(run.threshold_s)))
            ax.set_ylim(0, 1.12 * top if top > 0 else None)
            where = "lower right"  # the data sit well above zero
        t_cc = run.t_cc_s[np.isfinite(run.t_cc_s)]
        total = np.nansum(run.t_k_s)
        text = f"total T = {total:.2f} s"
        if t_cc.size:
            text += f", mean Tcc = {1000 * float(np.mean(t_cc)):.2f} ms"
        ax.set_title(f"Time per iteration ({text})\n{run.label}")
        ax.set_xlabel("iteration k")
        ax.set_ylabel("time (s)")
        ax.legend(loc=where)
        return save(fig, out_dir, "run_iteration_time", "Per-iteration time T(k) and the threshold", pdf=pdf)


def fig_delays(run: RunData, out_dir: Path, *, pdf: bool) -> Written | None:
    if run.n == 0:
        return None
    t_start = run.t_start_s()
    start_of = {int(k): float(t) for k, t in zip(run.k, t_start, strict=True)}
    t_end = float(t_start[-1] + np.nan_to_num(run.t_k_s[-1], nan=0.0))
    summary = run.summary or {}
    n_points = sum(1 for r in run.area_rows if math.isfinite(num(r.get("d_s"))))
    size = 4.0 if n_points < 600 else 2.5 if n_points < 3000 else 1.8
    with styled():
        fig, ax = new_figure(9.5, 4.8)
        handles: list[Any] = []
        offset = num(summary.get("iterations_start_s"))
        known_offset = math.isfinite(offset)
        windows = schedule_windows(summary.get("impairment"), t_end, offset_s=offset if known_offset else 0.0)
        handles += shade_windows(ax, windows)
        lost_counts: dict[int, int] = {}
        for i, area in enumerate(run.areas()):
            rows = [r for r in run.area_rows if int(num(r["area"])) == area]
            got = [(start_of[int(num(r["k"]))], num(r.get("d_s")), r.get("outcome")) for r in rows
                   if int(num(r["k"])) in start_of and math.isfinite(num(r.get("d_s")))]
            lost_x = [start_of[int(num(r["k"]))] for r in rows
                      if r.get("outcome") == "lost" and int(num(r["k"])) in start_of]
            lost_counts[area] = len(lost_x)
            st = series(i)
            if lost_x:  # a rug along the bottom edge: when updates were lost
                ax.plot(lost_x, np.full(len(lost_x), 0.015 + 0.012 * i), linestyle="none", marker="x",
                        color=st["color"], markersize=size + 1, transform=ax.get_xaxis_transform(), clip_on=False)
            if not got:
                continue
            x = np.array([g[0] for g in got])
            d = np.array([g[1] for g in got])
            late = np.array([g[2] == "late" for g in got])
            ax.plot(x[~late], d[~late], linestyle="none", marker=st["marker"], color=st["color"], markersize=size,
                    alpha=0.85)
            ax.plot(x[late], d[late], linestyle="none", marker=st["marker"], color=st["color"],
                    markersize=size + 1, markerfacecolor="white", markeredgewidth=0.9)
            handles.append(Line2D([], [], linestyle="none", marker=st["marker"], color=st["color"],
                                  label=f"D(A={area}, k)"))
        if run.real_threshold():
            x = np.append(t_start, t_end)
            y = np.append(run.threshold_s, run.threshold_s[-1])
            (thr_line,) = ax.step(x, y, where="post", color="black", linewidth=1.8, label="threshold Thr(k)",
                                  zorder=4)
            handles.insert(len(windows), thr_line)
        else:
            note(ax, f"no threshold ({run.policy_name}: the coordinator waits for every area)", loc="upper left")
        handles.append(Line2D([], [], linestyle="none", marker="o", color="0.3", markerfacecolor="white",
                              label="open marker: late update"))
        lost = {a: n for a, n in lost_counts.items() if n}
        if lost:
            per = ", ".join(f"{a}: {n}" for a, n in lost.items())
            handles.append(Line2D([], [], linestyle="none", marker="x", color="0.3",
                                  label=f"× along the bottom: lost update\n(area: count {per})"))
        t_k = run.t_k_s[np.isfinite(run.t_k_s)]
        if t_k.size > 2 and float(t_k.max()) > 5 * float(np.median(t_k)):
            j = int(np.nanargmax(run.t_k_s))
            note(ax, f"longest iteration: k = {int(run.k[j])}, T = {run.t_k_s[j]:.2f} s", loc="upper right")
        if windows and not known_offset:
            handles.append(Line2D([], [], linestyle="none",
                                  label="windows drawn with the schedule\nclock starting at iteration 0"))
        if not windows and isinstance(summary.get("impairment"), dict) and summary["impairment"].get("schedules"):
            note(ax, "no schedule window falls inside the run", loc="upper right")
        ax.set_xlim(0, t_end if t_end > 0 else None)
        ax.set_ylim(bottom=0)
        ax.set_xlabel("time since the first iteration, Σ T(k) (s)")
        ax.set_ylabel("delay D(A,k) = RTT + Tlo (s)")
        ax.set_title(f"Threshold and per-area delay over time\n{run.label}")
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
        return save(fig, out_dir, "run_delays", "Threshold and per-area delay D(A,k) over time", pdf=pdf)


def lu_by_area(run: RunData) -> dict[int, float]:
    """LU percent per area: from summary.json, else counted from area_iterations.csv."""
    if run.summary and run.summary.get("areas"):
        return {int(a["area"]): num(a.get("lu_percent")) for a in run.summary["areas"] if finite(a.get("area"))}
    if run.n == 0 or not run.area_rows:
        return {}
    # the two CSVs may be cut at different iterations: count over the iterations both cover
    last_k = max(int(num(r["k"])) for r in run.area_rows)
    covered = {int(k) for k in run.k if k <= last_k}
    if not covered:
        return {}
    out: dict[int, float] = {}
    for area in run.areas():
        on_time = sum(1 for r in run.area_rows if int(num(r["area"])) == area and r.get("outcome") == "on_time"
                      and int(num(r["k"])) in covered)
        out[area] = 100.0 * on_time / len(covered)
    return out


def fig_lu(run: RunData, out_dir: Path, *, pdf: bool) -> Written | None:
    lu = lu_by_area(run)
    if not lu:
        return None
    info = {int(a["area"]): a for a in (run.summary or {}).get("areas") or [] if finite(a.get("area"))}
    with styled():
        fig, ax = new_figure(7.0, 4.3)
        areas = sorted(lu)
        x = np.arange(len(areas))
        for i, a in enumerate(areas):
            ax.bar(x[i], lu[a], width=0.65, **bar_style(i))
            if finite(lu[a]):
                ax.text(x[i], lu[a] + 1.0, f"{lu[a]:.1f}", ha="center", va="bottom", fontsize=9)
        labels = []
        for a in areas:
            meta = info.get(a, {})
            extra = f"\n{meta['buses']} buses, {meta['pvs']} PV" if "buses" in meta and "pvs" in meta else ""
            labels.append(f"area {a}{extra}")
        ax.set_xticks(x, labels)
        ax.set_ylim(0, 112)
        ax.set_ylabel("local updates on time, LU (%)")
        ax.set_xlabel("area (local controller)")
        ax.set_title(f"Local updates on time per area\n{run.label}")
        src = "" if run.summary else " (counted from area_iterations.csv)"
        if src:
            note(ax, src.strip(" ()"), loc="upper right")
        return save(fig, out_dir, "run_lu", "Local updates on time (LU %) per area", pdf=pdf)


def draw_run(run: RunData, out_dir: Path, *, pdf: bool = False) -> list[Written]:
    """Every run figure the data allow."""
    out = []
    for fn in (fig_convergence, fig_iteration_time, fig_delays, fig_lu):
        w = fn(run, out_dir, pdf=pdf)
        if w is not None:
            out.append(w)
    return out


def run_tables(run: RunData) -> str:
    """Markdown: the run's headline numbers and its per-area table."""
    s = run.summary or {}
    lines = ["| quantity | value |", "| --- | --- |"]

    def row(name: str, value: Any, fmt: str = "{}") -> None:
        if value is None or (isinstance(value, float) and not math.isfinite(value)):
            return
        lines.append(f"| {name} | {fmt.format(value)} |")

    row("policy", run.label.split(",")[0])
    row("status", s.get("status", "incomplete (no summary.json)" if not s else None))
    row("iterations", s.get("iterations", run.n))
    row("total time T (s)", s.get("total_time_s", float(np.nansum(run.t_k_s)) if run.n else None), "{:.3f}")
    row("objective", s.get("objective"), "{:.6g}")
    row("centralized objective", s.get("centralized_objective"), "{:.6g}")
    gap = s.get("objective_gap_rel")
    row("objective gap (%)", 100 * gap if finite(gap) else None, "{:+.4f}")
    row("max primal residual", s.get("max_primal_residual"), "{:.3g}")
    row("max dual residual", s.get("max_dual_residual"), "{:.3g}")
    tcc = s.get("t_cc_mean_s")
    row("mean Tcc (ms)", 1000 * tcc if finite(tcc) else None, "{:.3f}")
    out = "\n".join(lines)
    areas = s.get("areas") or []
    if areas:
        t = ["| area | buses | PVs | LU (%) | mean RTT (ms) | mean Tlo (ms) | mean D (ms) | late | lost |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for a in areas:
            def ms(key: str, a: dict[str, Any] = a) -> str:
                v = a.get(key)
                return f"{1000 * v:.1f}" if finite(v) else "-"

            lu = a.get("lu_percent")
            t.append(f"| {a.get('area')} | {a.get('buses', '-')} | {a.get('pvs', '-')} | "
                     f"{lu:.2f} | {ms('rtt_mean_s')} | {ms('t_lo_mean_s')} | {ms('d_mean_s')} | "
                     f"{a.get('late', '-')} | {a.get('lost', '-')} |" if finite(lu) else
                     f"| {a.get('area')} | - | - | - | - | - | - | - | - |")
        out += "\n\n" + "\n".join(t)
    return out
