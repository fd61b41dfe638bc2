"""The strategies of a day side by side (``extods operate``; docs/figures.md, docs/operation.md).

- ``operation_strategies``: three panels over the day, one above the other: the AC voltage envelope
  (the highest and lowest node voltage per period) of every strategy with the band, its curtailed PV
  energy per period and the network's losses per period, all from OpenDSS (strategies.csv). Each strategy
  has its own line style and marker (and colour), so the figure reads in greyscale;
- the utility's table of report.md: per strategy, the day's metrics from operation_summary.json.
"""

from __future__ import annotations

import math
from datetime import datetime, time
from pathlib import Path
from typing import Any

import numpy as np

from extods.plots.common import Written, markevery, new_figure, num, read_rows, save, series

#: how the strategies are labelled in the figure and the table, in their order
LABELS = {"no-control": "no control", "volt-var": "Volt-VAR (1547 B)",
          "volt-watt": "Volt-VAR + Volt-Watt (1547 B)", "pf-0.95-absorbing": "PF 0.95 absorbing", "dopf": "DOPF"}


def _hour(text: str, first: datetime | None) -> float:
    try:
        t = datetime.fromisoformat(text)
    except (TypeError, ValueError):
        return math.nan
    if first is None:
        return math.nan
    midnight = datetime.combine(first.date(), time(0), tzinfo=first.tzinfo)
    return (t - midnight).total_seconds() / 3600.0


def strategy_series(rows: list[dict[str, str]]) -> dict[str, dict[str, np.ndarray]]:
    """strategies.csv as per-strategy columns (``hour`` after midnight of the first period's day), in
    LABELS order and then any other name."""
    try:
        first = min(datetime.fromisoformat(r["t_start"]) for r in rows)
    except (KeyError, TypeError, ValueError):
        first = None
    by: dict[str, list[dict[str, str]]] = {}
    for r in rows:
        by.setdefault(r.get("strategy", ""), []).append(r)
    order = [n for n in LABELS if n in by] + sorted(n for n in by if n not in LABELS)
    out: dict[str, dict[str, np.ndarray]] = {}
    for name in order:
        rs = sorted(by[name], key=lambda r: num(r.get("period")))
        cols = {k: np.array([num(r.get(k)) for r in rs], dtype=float)
                for k in ("period", "v_min_pu", "v_max_pu", "curtailed_kwh", "losses_kwh", "available_pv_kwh")}
        hours = np.array([_hour(r.get("t_start", ""), first) for r in rs], dtype=float)
        cols["hour"] = hours if np.all(np.isfinite(hours)) else cols["period"]
        out[name] = cols
    return out


def draw_strategies(folder: Path, band: tuple[float, float], out: Path, *, pdf: bool) -> Written | None:
    """operation_strategies (module docstring); None when the day has no strategies.csv rows."""
    data = strategy_series(read_rows(folder / "strategies.csv"))
    if not data:
        return None
    fig, (ax_v, ax_c, ax_l) = new_figure(8.0, 9.0, nrows=3, sharex=True)
    for i, (name, cols) in enumerate(data.items()):
        style = {**series(i), "markevery": markevery(len(cols["hour"]), 12), "linewidth": 1.3}
        label = LABELS.get(name, name)
        for ax, key, lab in ((ax_v, "v_max_pu", label), (ax_v, "v_min_pu", None), (ax_c, "curtailed_kwh", label),
                             (ax_l, "losses_kwh", label)):
            ax.plot(cols["hour"], cols[key], label=lab, gid=f"strategy:{name}:{key}", **style)
    for v in band:
        ax_v.axhline(v, color="0.3", linewidth=0.9, linestyle=(0, (1, 2)))
    ax_v.set_ylabel("AC voltage, pu\n(max and min over nodes)")
    ax_v.set_title("Strategies over the day (OpenDSS): voltage envelope, curtailment, losses")
    ax_v.legend(fontsize=7.5, ncol=2, loc="best")
    peaks = sorted(float(np.nanmax(c["curtailed_kwh"])) for c in data.values()
                   if np.any(np.isfinite(c["curtailed_kwh"])) and np.nanmax(c["curtailed_kwh"]) > 0.01)
    wide = len(peaks) > 1 and peaks[-1] > 10 * peaks[0]  # one strategy curtails far more: show the others too
    if wide:
        ax_c.set_yscale("symlog", linthresh=1.0)
    ax_c.set_ylabel("curtailed PV energy\nper period, kWh" + ("\n(log above 1 kWh)" if wide else ""))
    ax_l.set_ylabel("network losses\nper period, kWh")
    ax_l.set_xlabel("hour of the day (period start)")
    return save(fig, out, "operation_strategies", "Every strategy over the day in OpenDSS: the voltage envelope "
                "with the band, the curtailed PV energy and the network's losses per period", pdf=pdf)


def _cell(x: Any, digits: int = 4) -> str:
    v = num(x)
    return "-" if not math.isfinite(v) else f"{v:.{digits}g}"


def _pu(x: Any) -> str:
    v = num(x)
    return "-" if not math.isfinite(v) else f"{v:.4f}"


def _energy(x: Any) -> str:
    v = num(x)
    return "-" if not math.isfinite(v) else f"{v:,.1f}"


def _taps(m: dict[str, Any]) -> str:
    if "regulators" not in m:  # a summary written before the key existed
        return "-"
    if not m.get("regulators"):
        return "n/a (no regulator)"
    ops = m.get("tap_operations")
    return "-" if ops is None else f"{ops}" + ("" if m.get("taps_controlled") else " (taps fixed)")


def strategies_table(summary: dict[str, Any], band: tuple[float, float]) -> list[str]:
    """The day's table per strategy (operation_summary.json ``strategies``; docs/results.md has the keys)."""
    strategies = summary.get("strategies") or {}
    if not strategies:
        return []
    lo, hi = band
    available = next((m.get("available_pv_kwh") for m in strategies.values()
                      if m.get("available_pv_kwh") is not None), None)
    lines = [f"The day in OpenDSS per strategy ({summary.get('periods_run')} periods; available PV energy "
             f"{_energy(available)} kWh, each unit capped at its kVA rating):", "",
             f"| strategy | node-periods outside [{lo:g}, {hi:g}] | worst violation pu | curtailed kWh | "
             "curtailed % of available | reactive kvarh | losses kWh | tap operations | objective sum (V-1)^2 | "
             "V min | V max |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, m in strategies.items():
        pct = m.get("curtailed_percent")
        lines.append(f"| {LABELS.get(name, name)} (`{name}`) | {m.get('node_periods_outside')} | "
                     f"{_pu(m.get('worst_violation_pu'))} | {_energy(m.get('curtailed_kwh'))} | "
                     f"{'-' if pct is None else f'{pct:.2f}'} | {_energy(m.get('reactive_kvarh'))} | "
                     f"{_energy(m.get('losses_kwh'))} | {_taps(m)} | {_cell(m.get('objective'), 6)} | "
                     f"{_pu(m.get('v_min_pu'))} | {_pu(m.get('v_max_pu'))} |")
    return [*lines, ""]
