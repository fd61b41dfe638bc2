"""Figures of a day of continuous operation (a folder written by ``extods operate`` or ``--serve``).

Reads periods.csv (possibly cut short), operation_summary.json (optional), iterations.csv and
area_iterations.csv, and cold/periods.csv when ``--compare-cold`` wrote it:

- ``operation_voltages``: the AC voltage envelope (min and max over the feeder's nodes) per period for
  no control, Volt-VAR and the DOPF, with the band;
- ``operation_iterations``: ADMM iterations per period, warm-started against cold;
- ``operation_delays``: the threshold and every area's D(A,k) over the day (each period's iterations
  spread over its slot): per area hollow markers of its own shape and the period's median as a line of its
  own style, so the areas read apart in greyscale;
- ``operation_strategies`` (``extods.plots.strategies``): every strategy's voltage envelope, curtailment and
  losses over the day.
"""

from __future__ import annotations

import math
from datetime import datetime, time
from pathlib import Path
from typing import Any

import numpy as np

from extods.plots.common import (
    PlotError,
    Written,
    load_json,
    new_figure,
    note,
    num,
    read_rows,
    save,
    series,
    styled,
)
from extods.plots.report import write_report
from extods.plots.strategies import draw_strategies, strategies_table

CEILING_FACTOR = 5.0  # a threshold this far above every D is wait-all's safety ceiling, not drawn


def _hours(rows: list[dict[str, str]], period_s: float) -> np.ndarray:
    """Each period's start as hours after midnight of the first period's day (from ``t_start``; a day that
    runs past midnight goes on above 24), or after the first period where ``t_start`` does not parse."""
    try:
        starts = [datetime.fromisoformat(r["t_start"]) for r in rows]
    except (KeyError, TypeError, ValueError):
        return np.array([num(r.get("period")) * period_s / 3600.0 for r in rows])
    if not starts:
        return np.zeros(0)
    midnight = datetime.combine(starts[0].date(), time(0), tzinfo=starts[0].tzinfo)
    return np.array([(t - midnight).total_seconds() / 3600.0 for t in starts])


def _band(summary: dict[str, Any] | None) -> tuple[float, float]:
    """The voltage band the day was checked against (operation_summary.json ``v_band_pu``; 0.95-1.05 if absent)."""
    band = (summary or {}).get("v_band_pu")
    try:
        lo, hi = (float(v) for v in band)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        return 0.95, 1.05
    return lo, hi


def _col(rows: list[dict[str, str]], key: str) -> np.ndarray:
    return np.array([num(r.get(key)) for r in rows], dtype=float)


def draw_voltages(rows: list[dict[str, str]], summary: dict[str, Any], out: Path, *, pdf: bool) -> Written | None:
    period_s = num(summary.get("period_s")) if summary else 900.0
    period_s = period_s if math.isfinite(period_s) else 900.0
    t = _hours(rows, period_s)
    fig, ax = new_figure(8.0, 4.6)
    drawn = 0
    for i, (label, lo_key, hi_key) in enumerate((("no control", "nocontrol_v_min_pu", "nocontrol_v_max_pu"),
                                                 ("Volt-VAR", "voltvar_v_min_pu", "voltvar_v_max_pu"),
                                                 ("DOPF", "ac_v_min_pu", "ac_v_max_pu"))):
        lo, hi = _col(rows, lo_key), _col(rows, hi_key)
        if not np.any(np.isfinite(lo)):
            continue
        style = {**series(i), "markevery": max(1, len(t) // 12)}
        ax.fill_between(t, lo, hi, color=style["color"], alpha=0.12, linewidth=0)
        ax.plot(t, hi, label=f"{label} max / min", **style)
        ax.plot(t, lo, **style)
        drawn += 1
    if not drawn:
        return None
    for v in _band(summary):
        ax.axhline(v, color="0.3", linewidth=0.8, linestyle=":")
    ax.set_xlabel("hour of the day (period start)")
    ax.set_ylabel("AC voltage, pu (min and max over nodes)")
    ax.set_title("Voltage envelope over the day (OpenDSS)")
    ax.legend(fontsize=8, ncol=3)
    return save(fig, out, "operation_voltages", "AC voltage envelope per period: no control, Volt-VAR, DOPF",
                pdf=pdf)


def draw_iterations(rows: list[dict[str, str]], cold: list[dict[str, str]], out: Path, *, pdf: bool
                    ) -> Written | None:
    if not rows:
        return None
    fig, ax = new_figure(8.0, 4.2)
    ax.plot(_col(rows, "period"), _col(rows, "iterations"), label="warm start", **series(0))
    if cold:
        ax.plot(_col(cold, "period"), _col(cold, "iterations"), label="cold start", **series(1))
    else:
        note(ax, "no cold run (extods operate --compare-cold)")
    fb = [r for r in rows if r.get("fallback_used")]
    if fb:
        ax.scatter(_col(fb, "period"), _col(fb, "iterations"), marker="x", color="k", label="fallback", zorder=5)
    ax.set_xlabel("period")
    ax.set_ylabel("ADMM iterations")
    ax.set_title("Iterations per period, warm against cold start")
    ax.legend(fontsize=8)
    return save(fig, out, "operation_iterations", "ADMM iterations per period (warm vs cold start)", pdf=pdf)


def draw_delays(folder: Path, rows: list[dict[str, str]], out: Path, *, pdf: bool) -> Written | None:
    its = read_rows(folder / "iterations.csv")
    areas = read_rows(folder / "area_iterations.csv")
    if not its or not rows:
        return None
    # the period of each iteration k and its position inside the period's slot
    where: dict[int, float] = {}
    for r in rows:
        k0, n, p = num(r.get("k_first")), num(r.get("iterations")), num(r.get("period"))
        if not (math.isfinite(k0) and math.isfinite(n) and n > 0 and k0 >= 0):
            continue
        for j in range(int(n)):
            where[int(k0) + j] = p + (j + 0.5) / n
    fig, ax = new_figure(8.0, 4.4)
    d_all = []
    by_area: dict[str, tuple[list[float], list[float]]] = {}
    for a in areas:
        k, d = num(a.get("k")), num(a.get("d_s"))
        if math.isfinite(k) and math.isfinite(d) and int(k) in where:
            xs, ys = by_area.setdefault(a.get("area", "?"), ([], []))
            xs.append(where[int(k)])
            ys.append(d)
            d_all.append(d)
    n_periods = len({int(x) for xs, _ in by_area.values() for x in xs})
    block = max(1, n_periods // 24)  # the median line over blocks of periods: about 24 points over the day
    handles: list[Any] = []
    for i, (area, (xs, ys)) in enumerate(sorted(by_area.items(), key=lambda kv: num(kv[0]))):
        # greyscale: a hollow marker of its own shape per area, and the median in its own line style
        st = series(i + 1)
        ax.scatter(xs, ys, s=14, facecolors="none", edgecolors=st["color"], marker=st["marker"], alpha=0.6,
                   linewidths=0.7, label=f"D(A,k), area {area}")
        blocks = np.floor(np.asarray(xs) / block)
        keys = sorted(set(blocks.tolist()))
        medians = [float(np.median(np.asarray(ys)[blocks == b])) for b in keys]
        (line,) = ax.plot([(b + 0.5) * block for b in keys], medians, color=st["color"], linestyle=st["linestyle"],
                          linewidth=1.4, marker=st["marker"], markevery=max(1, len(keys) // 8), markersize=5,
                          markerfacecolor="none", label=f"area {area}: D(A,k) and its median",
                          gid=f"delay-median:{area}")
        handles.append(line)
    thr_x, thr_y = [], []
    for r in its:
        k, thr = num(r.get("k")), num(r.get("threshold_s"))
        if math.isfinite(k) and int(k) in where and math.isfinite(thr):
            thr_x.append(where[int(k)])
            thr_y.append(thr)
    ceiling = d_all and thr_y and min(thr_y) > CEILING_FACTOR * max(d_all)
    if thr_y and not ceiling:
        (thr_line,) = ax.plot(thr_x, thr_y, color="k", linewidth=1.0, label="threshold")
        handles.append(thr_line)
    elif ceiling:
        note(ax, "threshold: wait-all's safety ceiling (not drawn)", loc="upper left")  # the legend is upper right
    if not d_all and not thr_y:
        return None
    ax.set_xlabel("period")
    ax.set_ylabel("seconds")
    ax.set_title("Threshold and D(A,k) over the day" + (f" (medians over {block} periods)" if block > 1 else
                                                         " (medians per period)"))
    ax.legend(handles=handles, fontsize=7, ncol=2, loc="upper right")
    return save(fig, out, "operation_delays", "The threshold and each area's D(A,k) over the day", pdf=pdf)


def _fmt(x: Any, digits: int = 4) -> str:
    v = num(x)
    return "-" if not math.isfinite(v) else f"{v:.{digits}g}"


def operation_tables(summary: dict[str, Any], rows: list[dict[str, str]]) -> str:
    lines: list[str] = []
    if summary:
        lines += [f"Case `{summary.get('case')}`, {summary.get('mode')} mode, status `{summary.get('status')}`: "
                  f"{summary.get('periods_run')} periods of {_fmt(summary.get('period_s'))} s from "
                  f"{summary.get('start')}, {summary.get('converged_periods')} converged, fallback "
                  f"`{summary.get('fallback')}` used {summary.get('fallback_periods')}, warm start "
                  f"{summary.get('warm_start', {}).get('enabled')}, AC correction {summary.get('ac_correction')}.",
                  ""]
        lines += strategies_table(summary, _band(summary))
        ws = summary.get("warm_start") or {}
        lines += ["| warm start | value |", "| --- | ---: |"]
        for key in ("iterations_first", "iterations_median", "iterations_mean", "cold_iterations_median",
                    "median_ratio", "iterations_total", "cold_iterations_total"):
            if key in ws:
                lines.append(f"| {key} | {_fmt(ws[key])} |")
        lines.append("")
        gap = summary.get("objective_gap_rel_median")
        if gap is not None:
            lines += [f"DOPF objective against the period's centralized OPF: median relative gap {gap:.2e}, "
                      f"largest {summary.get('objective_gap_rel_max'):.2e}.", ""]
    elif rows:
        lines += [f"{len(rows)} periods in periods.csv (no operation_summary.json: the day was cut short).", ""]
    return "\n".join(lines)


def plot_operation(folder: str | Path, *, pdf: bool = False, out_dir: str | Path | None = None,
                   report: bool = True) -> list[Path]:
    """Figures of a day folder (into ``folder/figures`` unless ``out_dir``) and its report.md; the files."""
    folder = Path(folder)
    rows = read_rows(folder / "periods.csv")
    summary_path = folder / "operation_summary.json"
    summary = load_json(summary_path) if summary_path.is_file() else {}
    if not rows:
        raise PlotError(f"{folder}: nothing to plot (periods.csv has no rows)")
    cold = read_rows(folder / "cold" / "periods.csv")
    out = Path(out_dir) if out_dir is not None else folder / "figures"
    written: list[Written] = []
    with styled():
        for w in (draw_voltages(rows, summary, out, pdf=pdf), draw_strategies(folder, _band(summary), out, pdf=pdf),
                  draw_iterations(rows, cold, out, pdf=pdf), draw_delays(folder, rows, out, pdf=pdf)):
            if w is not None:
                written.append(w)
    if report:
        write_report(folder, f"Operation {folder.resolve().name}", operation_tables(summary, rows), written)
    return [p for w in written for p in w.paths]
