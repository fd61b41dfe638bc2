"""Result files of a run, the same for simulated and live runs (docs/results.md lists every column).

The CSVs are appended and flushed row by row, so a crash loses at most the iteration in progress;
summary.json is written atomically (temporary file, then rename) so a reader never sees half of it.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from extods.protocol.events import AreaIterationRecord, IterationRecord

ITERATION_COLUMNS = ("k", "threshold_s", "d_k_s", "t_cc_s", "t_k_s", "primal_residual", "dual_residual", "objective")
AREA_COLUMNS = ("k", "area", "dd_s", "du_s", "rtt_s", "t_lo_s", "d_s", "on_time", "outcome", "retransmitted")
SETPOINT_COLUMNS = ("pv", "bus", "phase", "p_kw", "q_kvar")
VOLTAGE_COLUMNS = ("bus", "phase", "v_pu")


def _fmt(value: float) -> str:
    return "" if isinstance(value, float) and math.isnan(value) else f"{value:.9g}"


class TraceWriter:
    """iterations.csv and area_iterations.csv, written as the records come."""

    def __init__(self, out_dir: str | Path) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._it_file = open(self.out_dir / "iterations.csv", "w", newline="", encoding="utf-8")  # noqa: SIM115
        self._ar_file = open(self.out_dir / "area_iterations.csv", "w", newline="", encoding="utf-8")  # noqa: SIM115
        self._it = csv.writer(self._it_file)
        self._ar = csv.writer(self._ar_file)
        self._it.writerow(ITERATION_COLUMNS)
        self._ar.writerow(AREA_COLUMNS)

    def write(self, iterations: Iterable[IterationRecord], areas: Iterable[AreaIterationRecord]) -> None:
        wrote = False
        for r in iterations:
            self._it.writerow([r.k, _fmt(r.threshold_s), _fmt(r.d_k_s), _fmt(r.t_cc_s), _fmt(r.t_k_s),
                               _fmt(r.primal_residual), _fmt(r.dual_residual), _fmt(r.objective)])
            wrote = True
        for a in areas:
            self._ar.writerow([a.k, a.area, _fmt(a.dd_s), _fmt(a.du_s), _fmt(a.rtt_s), _fmt(a.t_lo_s), _fmt(a.d_s),
                               int(a.on_time), a.outcome, int(a.retransmitted)])
            wrote = True
        if wrote:
            self._it_file.flush()
            self._ar_file.flush()

    def close(self) -> None:
        self._it_file.close()
        self._ar_file.close()

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalars
        return _json_safe(obj.item())
    return obj


def write_json(path: str | Path, data: Mapping[str, Any]) -> None:
    """Write JSON atomically (NaN and infinities become null); on any failure no ``.tmp`` is left behind."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    text = json.dumps(_json_safe(data), indent=2) + "\n"
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_setpoints_csv(path: str | Path, rows: Iterable[tuple[str, str, str, float, float]]) -> None:
    """setpoints.csv: one row per PV phase (pv, bus, phase, p_kw, q_kvar)."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(SETPOINT_COLUMNS)
        for pv, bus, phase, p, q in rows:
            w.writerow([pv, bus, phase, f"{p:.6f}", f"{q:.6f}"])


def write_voltages_csv(path: str | Path, voltages: Mapping[tuple[str, str], float]) -> None:
    """voltages.csv / pf.csv: bus, phase, v_pu."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(VOLTAGE_COLUMNS)
        for (bus, phase), v in voltages.items():
            w.writerow([bus, phase, f"{v:.6f}"])
