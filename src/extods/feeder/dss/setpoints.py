"""PV setpoints of an export: the CSV file a person writes (``pv,bus,phase,p_kw,q_kvar``) and the checks
``export_dss`` applies to any setpoints it is given."""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from pathlib import Path

from extods.errors import ExtodsError
from extods.feeder.model import PHASE_INDEX, Feeder

SETPOINT_COLUMNS = ("pv", "bus", "phase", "p_kw", "q_kvar")

Setpoints = dict[tuple[str, str], tuple[float, float]]


class DssExportError(ExtodsError, ValueError):
    """A feeder or setpoint that cannot be written as OpenDSS; the message is one line."""


def check_setpoints(feeder: Feeder, setpoints: Mapping[tuple[str, str], tuple[float, float]]) -> None:
    """Every setpoint names a PV unit of ``feeder`` and one of its phases, with finite values."""
    pvs = {pv.name: pv for pv in feeder.pvs}
    for key, value in setpoints.items():
        pv_name, phase = key
        if pv_name not in pvs:
            raise DssExportError(f"setpoints: no PV unit named {pv_name!r} in feeder {feeder.name!r}")
        if phase not in pvs[pv_name].phases:
            raise DssExportError(
                f"setpoints: PV {pv_name!r} has phases {pvs[pv_name].phases}, not phase {phase!r}"
            )
        p_kw, q_kvar = value
        if not (math.isfinite(p_kw) and math.isfinite(q_kvar)):
            raise DssExportError(f"setpoints: ({pv_name!r}, {phase!r}) is not finite (value {value!r})")


def read_setpoints_csv(path: str | Path, feeder: Feeder | None = None) -> Setpoints:
    """Read PV setpoints from CSV with columns ``pv,bus,phase,p_kw,q_kvar`` (header line required).

    Returns {(pv, phase): (p_kw, q_kvar)}. With ``feeder`` given, PV names, buses and phases are checked
    against it. Any problem raises DssExportError naming the file, line and field.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise DssExportError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise DssExportError(f"{path}: not UTF-8 text") from None
    rows = csv.reader(text.splitlines())
    header = next(rows, None)
    if header is None:
        raise DssExportError(f"{path}: empty; expected a header line {','.join(SETPOINT_COLUMNS)}")
    header = [h.strip().lower() for h in header]
    missing = [c for c in SETPOINT_COLUMNS if c not in header]
    if missing:
        raise DssExportError(f"{path}: line 1: header lacks column(s) {', '.join(missing)} (value {header!r})")
    col = {c: header.index(c) for c in SETPOINT_COLUMNS}
    pvs = {pv.name: pv for pv in feeder.pvs} if feeder is not None else None
    out: Setpoints = {}
    for lineno, row in enumerate(rows, start=2):
        if not row or all(not cell.strip() for cell in row):
            continue
        if len(row) != len(header):
            raise DssExportError(f"{path}: line {lineno}: has {len(row)} fields, the header has {len(header)}")
        cell = {c: row[i].strip() for c, i in col.items()}
        where = f"{path}: line {lineno}"
        if cell["phase"] not in PHASE_INDEX:
            raise DssExportError(f"{where}: field phase: must be a, b or c (value {cell['phase']!r})")
        values = []
        for fld in ("p_kw", "q_kvar"):
            try:
                v = float(cell[fld])
            except ValueError:
                raise DssExportError(f"{where}: field {fld}: not a number (value {cell[fld]!r})") from None
            if not math.isfinite(v):
                raise DssExportError(f"{where}: field {fld}: not finite (value {cell[fld]!r})")
            values.append(v)
        if pvs is not None:
            pv = pvs.get(cell["pv"])
            if pv is None:
                raise DssExportError(f"{where}: field pv: no PV unit of that name in the feeder (value {cell['pv']!r})")
            if cell["bus"] != pv.bus:
                raise DssExportError(f"{where}: field bus: PV {pv.name!r} is at bus {pv.bus!r} (value {cell['bus']!r})")
            if cell["phase"] not in pv.phases:
                raise DssExportError(
                    f"{where}: field phase: PV {pv.name!r} has phases {pv.phases} (value {cell['phase']!r})"
                )
        key = (cell["pv"], cell["phase"])
        if key in out:
            raise DssExportError(f"{where}: field phase: a second setpoint for PV {key[0]!r} phase {key[1]!r}")
        out[key] = (values[0], values[1])
    return out
