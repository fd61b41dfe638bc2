"""The data of one operating period for one area (``extods operate``): its wire form, with no model code.

A new period changes only the right-hand sides of an area's QP (docs/protocol.md section 9.4): the
loads, the base-case loss constants and the AC correction live in ``b_eq``, the PV availability in
the upper bounds of the PV active powers (and in an objective's curtailment rows of ``b_eq``).
``PeriodData`` lists the entries that differ from the area's configuration (sparse: index and value);
an agent applies them to the configuration's own arrays, not to the previous period's, so a lost or
repeated period changes nothing and a re-registered agent needs only the current period. The payload
is a msgpack map that travels in PeriodChunks (split like the configuration) and is acknowledged with
PeriodAck.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from extods.protocol.area_qp import StandardQP
from extods.protocol.packing import F8, U4, pack_f8, pack_u4, unpack_array, unpack_versioned_map

PERIOD_VERSION = 1


def _index(values: Any) -> np.ndarray:
    arr = np.asarray(values, dtype=np.int64).reshape(-1)
    arr.setflags(write=False)
    return arr


def _values(values: Any) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class PeriodData:
    """Period ``period`` (0-based, starting ``t_start_unix`` for ``period_s`` seconds) of one area: the
    entries of b_eq, lb and ub that differ from the configuration's standard QP (indices ascending)."""

    period: int
    t_start_unix: float
    period_s: float
    b_index: np.ndarray
    b_value: np.ndarray
    ub_index: np.ndarray
    ub_value: np.ndarray
    lb_index: np.ndarray
    lb_value: np.ndarray

    def __post_init__(self) -> None:
        for name in ("b_index", "ub_index", "lb_index"):
            object.__setattr__(self, name, _index(getattr(self, name)))
        for name in ("b_value", "ub_value", "lb_value"):
            object.__setattr__(self, name, _values(getattr(self, name)))
        for what in ("b", "ub", "lb"):
            if len(getattr(self, f"{what}_index")) != len(getattr(self, f"{what}_value")):
                raise ValueError(f"PeriodData.{what}: index and value differ in length")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PeriodData):
            return NotImplemented
        same = (self.period, self.t_start_unix, self.period_s) == (other.period, other.t_start_unix, other.period_s)
        return same and all(np.array_equal(getattr(self, n), getattr(other, n)) for n in
                            ("b_index", "b_value", "ub_index", "ub_value", "lb_index", "lb_value"))

    __hash__ = None  # type: ignore[assignment]

    @property
    def changes(self) -> int:
        return len(self.b_index) + len(self.ub_index) + len(self.lb_index)

    def apply(self, qp: StandardQP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(b_eq, lb, ub) of the configuration's QP with this period's entries put in; ValueError (one line)
        if an index is outside the QP or a value is not allowed (NaN, an infinite b_eq value)."""
        b, lb, ub = qp.b_eq.copy(), qp.lb.copy(), qp.ub.copy()
        for name, target, index, value in (("b_eq", b, self.b_index, self.b_value),
                                           ("lb", lb, self.lb_index, self.lb_value),
                                           ("ub", ub, self.ub_index, self.ub_value)):
            if len(index) and (index.min() < 0 or index.max() >= len(target)):
                raise ValueError(f"period {self.period}: {name} index outside 0..{len(target) - 1}")
            if np.isnan(value).any() or (name == "b_eq" and not np.all(np.isfinite(value))):
                raise ValueError(f"period {self.period}: {name} value NaN or infinite")
            target[index] = value
        return b, lb, ub


def diff_period(period: int, t_start_unix: float, period_s: float, base: StandardQP, *, b_eq: np.ndarray,
                lb: np.ndarray, ub: np.ndarray, atol: float = 0.0) -> PeriodData:
    """The PeriodData that turns the configuration's QP ``base`` into one with these b_eq, lb and ub."""

    def changed(old: np.ndarray, new: np.ndarray) -> np.ndarray:
        new = np.asarray(new, dtype=float)
        if new.shape != old.shape:
            raise ValueError(f"period {period}: new data of shape {new.shape}, the configuration's {old.shape}")
        with np.errstate(invalid="ignore"):  # inf - inf: equal infinities are caught by ==
            same = (old == new) | (np.abs(old - new) <= atol)
        return np.flatnonzero(~same)

    ib, il, iu = changed(base.b_eq, b_eq), changed(base.lb, lb), changed(base.ub, ub)
    return PeriodData(period, float(t_start_unix), float(period_s), ib, np.asarray(b_eq, float)[ib],
                      iu, np.asarray(ub, float)[iu], il, np.asarray(lb, float)[il])


def encode_period(data: PeriodData) -> bytes:
    """The msgpack payload of a PeriodData (docs/protocol.md section 9.4)."""
    return msgpack.packb({
        "period_version": PERIOD_VERSION,
        "period": int(data.period),
        "t_start": float(data.t_start_unix),
        "period_s": float(data.period_s),
        "b_eq": {"index": pack_u4(data.b_index), "value": pack_f8(data.b_value)},
        "ub": {"index": pack_u4(data.ub_index), "value": pack_f8(data.ub_value)},
        "lb": {"index": pack_u4(data.lb_index), "value": pack_f8(data.lb_value)},
    }, use_bin_type=True)


def _arr(value: Any, dtype: np.dtype, name: str) -> np.ndarray:
    return unpack_array(value, dtype, f"period data {name}")


def decode_period(payload: bytes) -> PeriodData:
    """The PeriodData of a payload; ValueError with one line naming the field on anything unexpected."""
    body = unpack_versioned_map(payload, "period data", "period_version", PERIOD_VERSION)
    try:
        period = body["period"]
        if type(period) is not int or period < 0:
            raise ValueError(f"period {period!r} is not a non-negative integer")
        for name in ("t_start", "period_s"):
            if type(body[name]) not in (int, float):  # float() would take a str, bytes or bool
                raise ValueError(f"period data {name} {body[name]!r} is not a number")
        t_start, period_s = float(body["t_start"]), float(body["period_s"])
        if not (math.isfinite(t_start) and math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"t_start {t_start!r} / period_s {period_s!r} not finite and positive")
        parts = {}
        for name in ("b_eq", "ub", "lb"):
            section = body[name]
            index = _arr(section["index"], U4, f"{name}.index")
            value = _arr(section["value"], F8, f"{name}.value")
            if len(index) != len(value):
                raise ValueError(f"period data {name}: {len(index)} indices, {len(value)} values")
            parts[name] = (index, value)
    except (KeyError, TypeError) as exc:
        raise ValueError(f"period data field {exc} is missing or malformed") from None
    return PeriodData(period, t_start, period_s, *parts["b_eq"], *parts["ub"], *parts["lb"])
