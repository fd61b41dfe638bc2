"""Result files of continuous operation (``extods operate``; docs/results.md, "Operation"); the day's numbers
they report come from ``extods.operation.metrics``.

periods.csv is written and flushed row by row (an interrupted day keeps every finished period), and beside it
strategies.csv, one row per period and strategy (every baseline and the DOPF) with the metrics of
``extods.operation.metrics``;
operation_summary.json is written atomically at the end, also when a day is cut short by a signal (status
``interrupted``; docs/results.md).
"""

from __future__ import annotations

import contextlib
import csv
import math
from pathlib import Path
from typing import Any

#: the columns the issue names, in order (a contract), then more
PERIOD_COLUMNS = ("period", "t_start", "converged", "iterations", "total_time_s", "objective",
                  "centralized_objective", "ac_v_min_pu", "ac_v_max_pu", "ac_nodes_outside", "curtailed_kwh",
                  "fallback_used")
EXTRA_COLUMNS = ("status", "k_first", "ready_s", "missing_areas", "ac_objective", "reactive_kvarh",
                 "linear_v_min_pu", "linear_v_max_pu", "data_changes", "measured_areas",
                 "nocontrol_v_min_pu", "nocontrol_v_max_pu", "nocontrol_nodes_outside", "nocontrol_objective",
                 "voltvar_v_min_pu", "voltvar_v_max_pu", "voltvar_nodes_outside", "voltvar_objective",
                 "bad_measurements", "band_violation_pu", "tap_operations", "capacitor_operations")


#: strategies.csv: one row per (period, strategy), the strategy's AC metrics in that period (docs/results.md)
STRATEGY_COLUMNS = ("period", "t_start", "strategy", "ok", "v_min_pu", "v_max_pu", "nodes_outside",
                    "worst_violation_pu", "objective", "available_pv_kwh", "curtailed_kwh", "reactive_kvarh",
                    "losses_kwh", "tap_operations")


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
    values.append(getattr(row, "band_violation_pu", math.nan))
    values += [getattr(row, "tap_operations", 0), getattr(row, "capacitor_operations", 0)]  # operation/devices.py
    return [_fmt(v) for v in values]


def strategy_rows(row: Any) -> list[list[str]]:
    """A PeriodRow's strategies as rows of strategies.csv (an AC solve that failed: ok 0, the numbers empty)."""
    out = []
    for name, s in row.strategies.items():
        numbers = [s.v_min_pu, s.v_max_pu, s.nodes_outside, s.worst_violation_pu, s.objective, s.available_kwh,
                   s.curtailed_kwh, s.reactive_kvarh, s.losses_kwh, s.tap_operations]
        if not s.ok:
            numbers = [math.nan] * len(numbers)
        out.append([_fmt(v) for v in (row.period, row.t_start, name, bool(s.ok), *numbers)])
    return out


class PeriodsWriter:
    """periods.csv and strategies.csv beside it, flushed at every finished period. Opened at once (an
    unwritable folder is found before the day starts); a day that ends before its first period finished leaves
    neither (``close``)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.strategies_path = self.path.with_name("strategies.csv")
        self._file = open(self.path, "w", newline="", encoding="utf-8")  # noqa: SIM115
        self._csv = csv.writer(self._file)
        self._csv.writerow((*PERIOD_COLUMNS, *EXTRA_COLUMNS))
        self._file.flush()
        self._s_file = open(self.strategies_path, "w", newline="", encoding="utf-8")  # noqa: SIM115
        self._s_csv = csv.writer(self._s_file)
        self._s_csv.writerow(STRATEGY_COLUMNS)
        self._s_file.flush()
        self.rows = 0
        self.strategy_rows = 0

    def write(self, row: Any) -> None:
        self._csv.writerow(row_values(row))
        self._file.flush()
        self.rows += 1
        cells = strategy_rows(row)
        if cells:
            self._s_csv.writerows(cells)
            self._s_file.flush()
            self.strategy_rows += len(cells)

    def close(self) -> None:
        """Close the files; remove each that holds no row (a header-only CSV is no result)."""
        for fh, path, rows in ((self._file, self.path, self.rows),
                               (self._s_file, self.strategies_path, self.strategy_rows)):
            if fh.closed:
                continue
            fh.close()
            if not rows:
                with contextlib.suppress(OSError):
                    path.unlink()


def read_periods_csv(path: str | Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))
