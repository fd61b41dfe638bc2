"""Result files of continuous operation (``extods operate``; docs/results.md, "Operation").

periods.csv is written and flushed row by row (an interrupted day keeps every finished period);
operation_summary.json is written atomically at the end, also when a day is cut short by a signal (status
``interrupted``; docs/results.md).
"""

from __future__ import annotations

import contextlib
import csv
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: the columns the issue names, in order (a contract), then more
PERIOD_COLUMNS = ("period", "t_start", "converged", "iterations", "total_time_s", "objective",
                  "centralized_objective", "ac_v_min_pu", "ac_v_max_pu", "ac_nodes_outside", "curtailed_kwh",
                  "fallback_used")
EXTRA_COLUMNS = ("status", "k_first", "ready_s", "missing_areas", "ac_objective", "reactive_kvarh",
                 "linear_v_min_pu", "linear_v_max_pu", "data_changes", "measured_areas",
                 "nocontrol_v_min_pu", "nocontrol_v_max_pu", "nocontrol_nodes_outside", "nocontrol_objective",
                 "voltvar_v_min_pu", "voltvar_v_max_pu", "voltvar_nodes_outside", "voltvar_objective",
                 "bad_measurements")
STRATEGIES = ("no-control", "volt-var", "dopf")


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.9g}"
    return str(value)


def row_values(row: Any) -> list[str]:
    """A PeriodRow as the cells of periods.csv."""
    values = [getattr(row, c) for c in PERIOD_COLUMNS] + [getattr(row, c) for c in EXTRA_COLUMNS[:10]]
    for name in ("no-control", "volt-var"):
        s = row.strategies.get(name)
        values += [math.nan] * 4 if s is None or not s.ok else [s.v_min_pu, s.v_max_pu, s.nodes_outside, s.objective]
    values.append(getattr(row, "bad_measurements", 0))
    return [_fmt(v) for v in values]


class PeriodsWriter:
    """periods.csv, one flushed row per finished period. Opened at once (an unwritable folder is found before
    the day starts); a day that ends before its first period finished leaves no periods.csv (``close``)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "w", newline="", encoding="utf-8")  # noqa: SIM115
        self._csv = csv.writer(self._file)
        self._csv.writerow((*PERIOD_COLUMNS, *EXTRA_COLUMNS))
        self._file.flush()
        self.rows = 0

    def write(self, row: Any) -> None:
        self._csv.writerow(row_values(row))
        self._file.flush()
        self.rows += 1

    def close(self) -> None:
        """Close the file; remove it when no period was written (a header-only CSV is no result)."""
        if self._file.closed:
            return
        self._file.close()
        if not self.rows:
            with contextlib.suppress(OSError):
                self.path.unlink()


def read_periods_csv(path: str | Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _finite(values: Iterable[float]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def strategy_metrics(rows: Sequence[Any], name: str) -> dict[str, Any]:
    """The day's metrics of one strategy (issue item 5, ``extods.operation.metrics.day_metrics``): node-periods
    outside the band, the AC objective sum (|V| - 1)^2 over the day, curtailed PV energy, reactive energy; the
    extreme voltages. Periods whose AC solve failed are not counted."""
    from extods.operation.metrics import PeriodMetrics, day_metrics

    periods = [PeriodMetrics(period=int(r.period), v_min_pu=s.v_min_pu, v_max_pu=s.v_max_pu,
                             nodes_outside=s.nodes_outside, objective=s.objective, curtailed_kwh=s.curtailed_kwh,
                             reactive_kvarh=s.reactive_kvarh)
               for r in rows if (s := r.strategies.get(name)) is not None and s.ok]
    out = day_metrics(name, periods).as_dict()
    if not periods:
        out.update({k: None for k in ("objective", "curtailed_kwh", "reactive_kvarh", "v_min_pu", "v_max_pu")})
    return out


def warm_start_stats(iterations: Sequence[int], cold: Sequence[int] | None = None) -> dict[str, Any]:
    """Medians over the periods after the first (the first has nothing to start from)."""
    after = [float(i) for i in iterations[1:]]
    out: dict[str, Any] = {
        "iterations_first": int(iterations[0]) if iterations else None,
        "iterations_median": float(np.median(after)) if after else None,
        "iterations_mean": float(np.mean(after)) if after else None,
        "iterations_total": int(sum(iterations)),
    }
    if cold is not None:
        cold_after = [float(i) for i in cold[1:]]
        out["cold_iterations_median"] = float(np.median(cold_after)) if cold_after else None
        out["cold_iterations_total"] = int(sum(cold))
        if out["iterations_median"] is not None and out["cold_iterations_median"]:
            out["median_ratio"] = out["iterations_median"] / out["cold_iterations_median"]
    return out


def day_summary(rows: Sequence[Any], *, settings: Mapping[str, Any], cold_iterations: Sequence[int] | None = None,
                corrections: Sequence[float] = ()) -> dict[str, Any]:
    """The day's part of operation_summary.json (everything periods.csv adds up to)."""
    iterations = [int(r.iterations) for r in rows]
    gaps = _finite((r.objective - r.centralized_objective) / abs(r.centralized_objective)
                   for r in rows if r.converged and math.isfinite(r.objective)
                   and math.isfinite(r.centralized_objective) and r.centralized_objective != 0)
    strategies = {name: strategy_metrics(rows, name) for name in STRATEGIES
                  if any(name in r.strategies for r in rows)}
    out: dict[str, Any] = {
        **settings,
        "periods_run": len(rows),
        "converged_periods": sum(1 for r in rows if r.converged),
        "fallback_periods": {k: sum(1 for r in rows if r.fallback_used == k) for k in ("hold", "volt-var")},
        "periods_with_missing_areas": sum(1 for r in rows if r.missing_areas),
        "total_time_s": float(sum(r.total_time_s for r in rows)),
        "objective_gap_rel_median": float(np.median(gaps)) if gaps else None,
        "objective_gap_rel_max": float(max(gaps, key=abs)) if gaps else None,
        "strategies": strategies,
        "warm_start": {"enabled": bool(settings.get("warm_start", True)), **warm_start_stats(iterations,
                                                                                             cold_iterations)},
    }
    if corrections:
        out["ac_correction_max_offset"] = {"first": float(corrections[0]), "last": float(corrections[-1])}
    dopf, vv = strategies.get("dopf"), strategies.get("volt-var")
    if dopf and vv and dopf["objective"] is not None and vv["objective"] is not None:
        out["dopf_vs_volt_var"] = {
            "node_periods_outside": [dopf["node_periods_outside"], vv["node_periods_outside"]],
            "objective": [dopf["objective"], vv["objective"]],
            "fewer_outside": dopf["node_periods_outside"] < vv["node_periods_outside"],
            "lower_objective": dopf["objective"] < vv["objective"],
        }
    return out
