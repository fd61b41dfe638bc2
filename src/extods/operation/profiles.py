"""Each period's loads and PV availability: from the feeder's load shapes, CSV profiles, or the feeder itself.

A :class:`ProfileSource` answers, for period ``k`` of a run that starts at ``start`` with periods of
``period_s`` seconds, every load's kW/kvar (at 1 pu of its bus base, laid out as ``Load.kw``) and every PV
unit's available kW. Per element, the sources named in ``[operation.profiles] precedence`` are tried in
order (the first that has a value for the element wins); an element none of them covers keeps the
feeder's own value (source ``"feeder"``). ``"agent"`` values are measured by the agents during the run:
:func:`merge_agent_values` lays them over the inputs where ``"agent"`` ranks above the source found here.
docs/operation.md documents the CSV format and the time conventions.
"""

from __future__ import annotations

import bisect
import csv
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime, time, timedelta
from pathlib import Path
from typing import Literal

from extods.case.operation import ProfileConfig
from extods.errors import ExtodsError
from extods.feeder.model import Feeder, LoadShape


class ProfileError(ExtodsError, ValueError):
    """A profile that cannot be used; the message is one line naming file, row/column and value."""


@dataclass(frozen=True)
class PeriodInputs:
    """One period's loads and PV availability (the shared interface of issue 12)."""

    period: int  # 0-based
    t_start: datetime
    period_s: float
    load_kw: dict[str, list[float]]  # per load name, same layout as Load.kw (values at 1 pu)
    load_kvar: dict[str, list[float]]
    pv_kw_available: dict[str, float]  # per PV unit name (total over its phases)
    sources: dict[str, str] = field(default_factory=dict)  # load/PV name -> "loadshapes"/"csv"/"agent"/"feeder"


# --- load shapes ------------------------------------------------------------------------------------


def shape_multiplier(shape: LoadShape, hour: float) -> tuple[float, float]:
    """(P, Q) multiplier of ``shape`` at ``hour`` hours into it, as OpenDSS's Loadshape computes it.

    Fixed interval: point ``round(hour / interval)`` counted from 1, wrapping after the last point, with
    0 meaning the last point (so point ``i``, 0-based, applies at ``(i + 1) * interval``). Variable
    interval (``hour`` list): the hour is wrapped at the last point's hour and the value interpolated
    linearly (before the first point: the first value). No ``qmult``: Q follows ``mult``.
    """
    q_values = shape.qmult if shape.qmult is not None else shape.mult
    n = len(shape.mult)
    if shape.interval_s is not None:
        index = round(hour * 3600.0 / shape.interval_s)
        if index > n:
            index %= n
        if index == 0:
            index = n
        return shape.mult[index - 1], q_values[index - 1]
    hours = shape.hour
    assert hours is not None
    last = hours[-1]
    if hour > last and last > 0:
        hour -= math.floor(hour / last) * last
    return _interp(hours, shape.mult, hour), _interp(hours, q_values, hour)


def _interp(xs: list[float], ys: list[float], x: float) -> float:
    if x <= xs[0]:
        return ys[0]
    i = bisect.bisect_left(xs, x)
    if i >= len(xs):
        return ys[-1]
    if abs(xs[i] - x) < 1e-5:
        return ys[i]
    x0, x1 = xs[i - 1], xs[i]
    return ys[i - 1] + (x - x0) / (x1 - x0) * (ys[i] - ys[i - 1])


def shape_hour(mode: str, t: datetime, start: datetime) -> float:
    """Hours into a load shape at ``t``: yearly from 1 January 00:00 of t's year, daily from t's
    midnight, duty from the run's ``start``."""
    if mode == "yearly":
        origin = t.replace(month=1, day=1, hour=0, minute=0, second=0, microsecond=0)
    elif mode == "daily":
        origin = t.replace(hour=0, minute=0, second=0, microsecond=0)
    else:
        origin = start
    return (t - origin).total_seconds() / 3600.0


def _shape_name(el: object, mode: str) -> str | None:
    """The shape an element follows in ``mode`` (OpenDSS: yearly and duty fall back to daily)."""
    own = getattr(el, mode, None)
    if own is None and mode in ("yearly", "duty"):
        own = getattr(el, "daily", None)
    return own


# --- CSV profiles -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProfileTable:
    """A CSV profile as read: one key per row (period, time or time of day) and the named columns.

    ``keys`` are period numbers (``kind == "period"``), POSIX seconds (``"datetime"``, UTC for naive times)
    or seconds after midnight (``"time_of_day"``, repeating every day); empty cells are NaN.
    """

    path: Path
    kind: Literal["period", "datetime", "time_of_day"]
    keys: tuple[float, ...]
    columns: dict[str, tuple[float, ...]]
    lines: tuple[int, ...] = ()  # the file's line number of each row (for messages)

    def line(self, index: int) -> int:
        """The file's line number of row ``index`` (0-based data row)."""
        return self.lines[index] if index < len(self.lines) else index + 2

    def row_index(self, period: int, t: datetime) -> int:
        """The row that holds ``period`` (starting at ``t``): the row of that number, or the last row whose
        time is at or before ``t`` (time of day: wrapping to the previous day's last row)."""
        if self.kind == "period":
            try:
                return self.keys.index(float(period))
            except ValueError:
                raise ProfileError(f"{self.path}: no row for period {period} (column period)") from None
        if self.kind == "datetime":
            key = _posix(t)
            i = bisect.bisect_right(self.keys, key) - 1
            if i < 0:
                raise ProfileError(f"{self.path}: period {period} starts at {t.isoformat()}, before the first row")
            return i
        key = t.hour * 3600.0 + t.minute * 60.0 + t.second + t.microsecond / 1e6
        i = bisect.bisect_right(self.keys, key) - 1
        return i if i >= 0 else len(self.keys) - 1

    def values(self, period: int, t: datetime) -> dict[str, float]:
        """Column -> value of the period's row (empty cells left out)."""
        i = self.row_index(period, t)
        return {name: col[i] for name, col in self.columns.items() if not math.isnan(col[i])}


def _posix(t: datetime) -> float:
    if t.tzinfo is None:
        t = t.replace(tzinfo=UTC)
    return t.timestamp()


def _parse_time(text: str) -> tuple[str, float]:
    """``("datetime", posix)`` for an ISO date-time, ``("time_of_day", seconds)`` for ``HH:MM[:SS]``."""
    text = text.strip()
    try:
        if len(text) <= 8 and ":" in text:
            tod = time.fromisoformat(text)
            return "time_of_day", tod.hour * 3600.0 + tod.minute * 60.0 + tod.second + tod.microsecond / 1e6
        return "datetime", _posix(datetime.fromisoformat(text))
    except ValueError:
        raise ValueError("not an ISO date-time or HH:MM[:SS]") from None


def read_profile_csv(path: str | Path) -> ProfileTable:
    """Read a CSV profile: a ``period`` or ``time`` column, then one column per load / PV / class.

    Values are multipliers of the feeder's values (loads: kW and kvar at 1 pu; PV: ``kw_available``),
    except where docs/operation.md says otherwise. Column names are checked against a feeder by
    :class:`ProfileSource`. Any problem raises ProfileError naming the file, row, column and value.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ProfileError(f"{path}: not UTF-8 text (byte {exc.start}: {exc.object[exc.start:exc.start + 1]!r})"
                           ) from None
    # (line number in the file, cells): the messages name the file's own line numbers as rows
    numbered = [(n, next(csv.reader([line]), [])) for n, line in enumerate(text.splitlines(), start=1)
                if not line.lstrip().startswith("#")]
    numbered = [(n, r) for n, r in numbered if any(c.strip() for c in r)]
    rows = [r for _, r in numbered]
    if not rows:
        raise ProfileError(f"{path}: empty (needs a header row: period or time, then columns)")
    header = [h.strip() for h in rows[0]]
    head = numbered[0][0]
    first = header[0].lower() if header else ""
    if first not in ("period", "time"):
        raise ProfileError(f"{path}: row {head}, column 1: must be 'period' or 'time' (value {header[0]!r})")
    if len(header) < 2:
        raise ProfileError(f"{path}: row {head}: no profile columns after {header[0]!r}")
    for j, h in enumerate(header[1:], start=2):
        if not h:
            raise ProfileError(f"{path}: row {head}, column {j}: empty column name")
    dup = next((h for h in header if header.count(h) > 1), None)
    if dup is not None:
        raise ProfileError(f"{path}: row {head}: column {dup!r} repeats")
    kind: str | None = "period" if first == "period" else None
    keys: list[float] = []
    lines: list[int] = []
    cols: list[list[float]] = [[] for _ in header[1:]]
    for r, row in numbered[1:]:
        if len(row) != len(header):
            raise ProfileError(f"{path}: row {r}: {len(row)} fields, the header has {len(header)}")
        cell = row[0].strip()
        if first == "period":
            try:
                key = float(int(cell))
            except ValueError:
                raise ProfileError(f"{path}: row {r}, column period: not an integer (value {cell!r})") from None
            if key < 0:
                raise ProfileError(f"{path}: row {r}, column period: negative (value {cell!r})")
        else:
            try:
                row_kind, key = _parse_time(cell)
            except ValueError as exc:
                raise ProfileError(f"{path}: row {r}, column time: {exc} (value {cell!r})") from None
            if kind is None:
                kind = row_kind
            elif row_kind != kind:
                raise ProfileError(f"{path}: row {r}, column time: mixes date-times and times of day "
                                   f"(value {cell!r})")
        if keys and key <= keys[-1]:
            raise ProfileError(f"{path}: row {r}, column {header[0]}: not after the previous row (value {cell!r})")
        keys.append(key)
        lines.append(r)
        for j, (name, raw) in enumerate(zip(header[1:], row[1:], strict=True)):
            raw = raw.strip()
            if not raw:
                cols[j].append(math.nan)
                continue
            try:
                value = float(raw)
            except ValueError:
                raise ProfileError(f"{path}: row {r}, column {name!r}: not a number (value {raw!r})") from None
            if not math.isfinite(value):
                raise ProfileError(f"{path}: row {r}, column {name!r}: not finite (value {raw!r})")
            cols[j].append(value)
    if not keys:
        raise ProfileError(f"{path}: no data rows")
    assert kind is not None
    return ProfileTable(path=path, kind=kind,  # type: ignore[arg-type]
                        keys=tuple(keys), columns={h: tuple(c) for h, c in zip(header[1:], cols, strict=True)},
                        lines=tuple(lines))


#: class columns of a CSV profile: every load's P (and Q) multiplier, every PV unit's availability multiplier
CLASS_COLUMNS = ("loads", "loads_q", "pvs")


@dataclass(frozen=True)
class _CsvMap:
    load_p: dict[str, list[str]]  # load name -> columns of its P multiplier, own column first
    load_q: dict[str, str]  # load name -> its own Q column
    pv: dict[str, list[str]]


def _map_columns(table: ProfileTable, feeder: Feeder) -> _CsvMap:
    loads = {ld.name for ld in feeder.loads}
    pvs = {pv.name for pv in feeder.pvs}
    own_p: dict[str, str] = {}
    own_q: dict[str, str] = {}
    own_pv: dict[str, str] = {}
    for col in table.columns:
        if col in CLASS_COLUMNS:
            continue
        prefix, sep, name = col.partition(":")
        if sep:
            target = {"load": (loads, own_p), "load_q": (loads, own_q), "pv": (pvs, own_pv)}.get(prefix)
            if target is None:
                raise ProfileError(f"{table.path}: column {col!r}: prefix must be load:, load_q: or pv: "
                                   f"(value {prefix!r})")
            names, out = target
            if name not in names:
                raise ProfileError(f"{table.path}: column {col!r}: feeder {feeder.name} has no "
                                   f"{'PV unit' if prefix == 'pv' else 'load'} {name!r}")
            if name in out:
                raise ProfileError(f"{table.path}: column {col!r}: {name!r} has two columns ({out[name]!r})")
            out[name] = col
        elif col in loads and col in pvs:
            raise ProfileError(f"{table.path}: column {col!r}: both a load and a PV unit have that name; "
                               f"write load:{col} or pv:{col}")
        elif col in loads or col in pvs:
            out = own_p if col in loads else own_pv
            if col in out:
                raise ProfileError(f"{table.path}: column {col!r}: {col!r} has two columns ({out[col]!r})")
            out[col] = col
        else:
            raise ProfileError(f"{table.path}: column {col!r}: feeder {feeder.name} has no load or PV unit of "
                               f"that name (class columns: {', '.join(CLASS_COLUMNS)})")
    # the element's own column first, then the class column (an empty own cell falls back to it)
    has_loads, has_pvs = "loads" in table.columns, "pvs" in table.columns
    load_p = {n: [c for c in (own_p.get(n), "loads" if has_loads else None) if c] for n in loads}
    pv = {n: [c for c in (own_pv.get(n), "pvs" if has_pvs else None) if c] for n in pvs}
    return _CsvMap(load_p=load_p, load_q=own_q, pv=pv)


def _csv_load(m: _CsvMap, row: Mapping[str, float], name: str) -> tuple[float, float] | None:
    """(P, Q) multipliers of a load from a CSV row, or None. Q: the load's own ``load_q:`` column; else,
    for a load that follows the class column ``loads``, ``loads_q``; else its P multiplier."""
    col = next((c for c in m.load_p.get(name, ()) if c in row), None)
    if col is None:
        return None
    p = row[col]
    qcol = m.load_q.get(name)
    if qcol is not None and qcol in row:
        return p, row[qcol]
    if col == "loads" and "loads_q" in row:
        return p, row["loads_q"]
    return p, p


# --- the source -------------------------------------------------------------------------------------


class ProfileSource:
    """Every period's inputs for one feeder, from its load shapes and / or a CSV profile."""

    def __init__(self, feeder: Feeder, config: ProfileConfig, *, base_dir: Path, start: datetime,
                 period_s: float) -> None:
        if not period_s > 0:
            raise ProfileError(f"period_s must be positive (value {period_s!r})")
        self.feeder = feeder
        self.config = config
        self.start = start
        self.period_s = float(period_s)
        self.table: ProfileTable | None = None
        self._csv: _CsvMap | None = None
        if config.csv is not None and "csv" in config.precedence:
            path = config.csv if config.csv.is_absolute() else Path(base_dir) / config.csv
            self.table = read_profile_csv(path)
            self._csv = _map_columns(self.table, feeder)
        self._shapes = {s.name: s for s in feeder.loadshapes}

    def t_start(self, period: int) -> datetime:
        return self.start + timedelta(seconds=period * self.period_s)

    def check(self, periods: int) -> None:
        """Every period a day of ``periods`` will ask for, computed once at start-up: a missing row, a period
        before the first row, a negative PV multiplier raise ProfileError (file, row, column and value) before
        period 0, instead of ending the day at the period that meets them."""
        for period in range(periods):
            self.inputs(period)

    def inputs(self, period: int) -> PeriodInputs:
        """The loads and PV availability of ``period`` (0-based)."""
        if period < 0:
            raise ProfileError(f"period must be >= 0 (value {period})")
        t = self.t_start(period)
        mode = self.config.loadshape_mode
        hour = shape_hour(mode, t, self.start)
        row = self.table.values(period, t) if self.table is not None else {}
        load_kw: dict[str, list[float]] = {}
        load_kvar: dict[str, list[float]] = {}
        pv_kw: dict[str, float] = {}
        sources: dict[str, str] = {}
        for ld in self.feeder.loads:
            kw, kvar, src = list(ld.kw), list(ld.kvar), "feeder"
            for name in self.config.precedence:
                if name == "loadshapes":
                    shape = self._shapes.get(_shape_name(ld, mode) or "")
                    if shape is None:
                        continue
                    p, q = shape_multiplier(shape, hour)
                    if shape.use_actual:  # the shape holds the load's total kW / kvar: shared as the legs are
                        kw = _share(ld.kw, p)
                        if shape.qmult is not None:
                            kvar = _share(ld.kvar, q)
                        else:  # no kvar values: the load keeps its power factor (OpenDSS with pf= given)
                            total_kw = sum(ld.kw)
                            kvar = [x * p / total_kw if total_kw else 0.0 for x in ld.kvar]
                    else:
                        kw, kvar = [x * p for x in ld.kw], [x * q for x in ld.kvar]
                elif name == "csv" and self._csv is not None:
                    pq = _csv_load(self._csv, row, ld.name)
                    if pq is None:
                        continue
                    kw, kvar = [x * pq[0] for x in ld.kw], [x * pq[1] for x in ld.kvar]
                else:
                    continue
                src = name
                break
            load_kw[ld.name], load_kvar[ld.name], sources[ld.name] = kw, kvar, src
        for pv in self.feeder.pvs:
            avail, src = pv.kw_available, "feeder"
            for name in self.config.precedence:
                if name == "loadshapes":
                    shape = self._shapes.get(_shape_name(pv, mode) or "")
                    if shape is None:
                        continue
                    p, _ = shape_multiplier(shape, hour)
                    avail = p if shape.use_actual else pv.kw_available * p
                elif name == "csv" and self._csv is not None:
                    col = next((c for c in self._csv.pv.get(pv.name, ()) if c in row), None)
                    if col is None:
                        continue
                    value = row[col]
                    if value < 0:
                        assert self.table is not None
                        line = self.table.line(self.table.row_index(period, t))
                        raise ProfileError(f"{self.table.path}: row {line}, "
                                           f"column {col!r}: a PV multiplier must be >= 0 (value {value!r})")
                    avail = pv.kw_available * value
                else:
                    continue
                src = name
                break
            pv_kw[pv.name], sources[pv.name] = max(avail, 0.0), src
        return PeriodInputs(period=period, t_start=t, period_s=self.period_s, load_kw=load_kw,
                            load_kvar=load_kvar, pv_kw_available=pv_kw, sources=sources)


def _share(base: list[float], total: float) -> list[float]:
    s = sum(base)
    if s == 0:
        return [total / len(base)] * len(base)
    return [total * x / s for x in base]


def feeder_inputs(feeder: Feeder, *, period: int = 0, t_start: datetime | None = None,
                  period_s: float = 900.0) -> PeriodInputs:
    """The feeder's own values as one period's inputs (multipliers 1)."""
    return PeriodInputs(
        period=period,
        t_start=t_start or datetime(2000, 1, 1),
        period_s=period_s,
        load_kw={ld.name: list(ld.kw) for ld in feeder.loads},
        load_kvar={ld.name: list(ld.kvar) for ld in feeder.loads},
        pv_kw_available={pv.name: pv.kw_available for pv in feeder.pvs},
        sources={**{ld.name: "feeder" for ld in feeder.loads}, **{pv.name: "feeder" for pv in feeder.pvs}},
    )


def merge_agent_values(inputs: PeriodInputs, config: ProfileConfig, *,
                       load_kw: Mapping[str, list[float]] | None = None,
                       load_kvar: Mapping[str, list[float]] | None = None,
                       pv_kw_available: Mapping[str, float] | None = None) -> PeriodInputs:
    """``inputs`` with the agents' measured values where ``"agent"`` ranks above the source used so far.

    A measured load without kvar keeps the kvar found so far scaled like its kW.
    """
    if "agent" not in config.precedence:
        return inputs
    rank = {name: i for i, name in enumerate(config.precedence)}
    mine = rank["agent"]

    def wins(name: str) -> bool:
        return mine < rank.get(inputs.sources.get(name, "feeder"), len(rank))

    kw, kvar, pv, sources = dict(inputs.load_kw), dict(inputs.load_kvar), dict(inputs.pv_kw_available), \
        dict(inputs.sources)
    for name, values in (load_kw or {}).items():
        if name in kw and wins(name):
            old, old_q = kw[name], kvar[name]
            kw[name] = list(values)
            if load_kvar and name in load_kvar:
                kvar[name] = list(load_kvar[name])
            else:
                kvar[name] = [q * (p_new / p_old) if p_old else q for q, p_new, p_old in zip(old_q, values, old,
                                                                                              strict=True)]
            sources[name] = "agent"
    for name, value in (pv_kw_available or {}).items():
        if name in pv and wins(name):
            pv[name] = max(float(value), 0.0)
            sources[name] = "agent"
    return replace(inputs, load_kw=kw, load_kvar=kvar, pv_kw_available=pv, sources=sources)


def apply_inputs(feeder: Feeder, inputs: PeriodInputs) -> Feeder:
    """A copy of ``feeder`` with that period's loads and PV availability (everything else shared)."""
    loads = [
        ld.model_copy(update={"kw": list(inputs.load_kw[ld.name]), "kvar": list(inputs.load_kvar[ld.name])})
        if ld.name in inputs.load_kw else ld
        for ld in feeder.loads
    ]
    pvs = [
        pv.model_copy(update={"kw_available": float(inputs.pv_kw_available[pv.name])})
        if pv.name in inputs.pv_kw_available else pv
        for pv in feeder.pvs
    ]
    return feeder.model_copy(update={"loads": loads, "pvs": pvs})
