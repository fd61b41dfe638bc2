"""Result files of a run, the same for simulated and live runs (docs/results.md lists every column).

The CSVs are appended and flushed row by row, so a crash loses at most the iteration in progress; a
run that ends without a single row leaves no header-only CSV; summary.json is written atomically
(temporary file, then rename) so a reader never sees half of it.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from extods.protocol.events import AreaIterationRecord, IterationRecord
from extods.wire.messages import RADIO_KPI_FIELDS

ITERATION_COLUMNS = ("k", "threshold_s", "d_k_s", "t_cc_s", "t_k_s", "primal_residual", "dual_residual", "objective")
KPI_COLUMNS = tuple(RADIO_KPI_FIELDS)  # rsrp_dbm, rsrq_db, sinr_db, rssi_dbm, rat, cell_id
AREA_COLUMNS = ("k", "area", "dd_s", "du_s", "rtt_s", "t_lo_s", "d_s", "on_time", "outcome", "retransmitted",
                "send_lag_s", *KPI_COLUMNS)
SETPOINT_COLUMNS = ("pv", "bus", "phase", "p_kw", "q_kvar")
VOLTAGE_COLUMNS = ("bus", "phase", "v_pu")


def _fmt(value: float) -> str:
    return "" if isinstance(value, float) and math.isnan(value) else f"{value:.9g}"


def _kpi_cells(kpi: tuple[tuple[str, float | str], ...]) -> list[str]:
    """The KPI columns of one row: empty where the update carried none (not measured)."""
    values = dict(kpi)
    return [("" if name not in values else _fmt(values[name]) if isinstance(values[name], float) else
             str(values[name])) for name in KPI_COLUMNS]


class TraceWriter:
    """iterations.csv and area_iterations.csv, written as the records come. Opened at once (a folder that
    cannot be written is found before the run starts); a run that ends without one row leaves neither file
    (``close``): a header-only CSV would pose as the result of a run that produced none."""

    def __init__(self, out_dir: str | Path) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._paths = (self.out_dir / "iterations.csv", self.out_dir / "area_iterations.csv")
        self._it_file = open(self._paths[0], "w", newline="", encoding="utf-8")  # noqa: SIM115
        try:
            self._ar_file = open(self._paths[1], "w", newline="", encoding="utf-8")  # noqa: SIM115
        except OSError:
            self._it_file.close()
            remove_quietly(self._paths[0])
            raise
        self._it = csv.writer(self._it_file)
        self._ar = csv.writer(self._ar_file)
        self._it.writerow(ITERATION_COLUMNS)
        self._ar.writerow(AREA_COLUMNS)
        self.wrote = False  # any row at all

    def write(self, iterations: Iterable[IterationRecord], areas: Iterable[AreaIterationRecord]) -> None:
        wrote = False
        for r in iterations:
            self._it.writerow([r.k, _fmt(r.threshold_s), _fmt(r.d_k_s), _fmt(r.t_cc_s), _fmt(r.t_k_s),
                               _fmt(r.primal_residual), _fmt(r.dual_residual), _fmt(r.objective)])
            wrote = True
        for a in areas:
            self._ar.writerow([a.k, a.area, _fmt(a.dd_s), _fmt(a.du_s), _fmt(a.rtt_s), _fmt(a.t_lo_s), _fmt(a.d_s),
                               int(a.on_time), a.outcome, int(a.retransmitted), _fmt(a.send_lag_s),
                               *_kpi_cells(a.kpi)])
            wrote = True
        if wrote:
            self.wrote = True
            self._it_file.flush()
            self._ar_file.flush()

    def close(self) -> None:
        """Close both files; remove them when no row was ever written."""
        if self._it_file.closed:
            return
        self._it_file.close()
        self._ar_file.close()
        if not self.wrote:
            for path in self._paths:
                remove_quietly(path)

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


def remove_quietly(path: Path) -> None:
    """Remove a file this process made, if it is still there (a failure to do so changes nothing)."""
    with contextlib.suppress(OSError):
        path.unlink()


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


def write_csv_atomically(path: str | Path, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
    """A whole CSV through a ``.tmp`` beside it: a failure part-way (the disk, an error in ``rows``) leaves
    neither half a file nor the ``.tmp``."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(header)
            w.writerows(rows)
        os.replace(tmp, path)
    except BaseException:
        remove_quietly(tmp)
        raise


def write_setpoints_csv(path: str | Path, rows: Iterable[tuple[str, str, str, float, float]]) -> None:
    """setpoints.csv: one row per PV phase (pv, bus, phase, p_kw, q_kvar)."""
    write_csv_atomically(path, SETPOINT_COLUMNS,
                         ([pv, bus, phase, f"{p:.6f}", f"{q:.6f}"] for pv, bus, phase, p, q in rows))


def write_voltages_csv(path: str | Path, voltages: Mapping[tuple[str, str], float]) -> None:
    """voltages.csv / pf.csv: bus, phase, v_pu."""
    write_csv_atomically(path, VOLTAGE_COLUMNS, ([bus, phase, f"{v:.6f}"] for (bus, phase), v in voltages.items()))
