"""The coordinator's check of the agents' measurements: only their own elements, within physical bounds.

An agent holds its area's key, not the feeder's: a Measurement may name only loads and PV units of the
sender's own area (the coordinator knows the partition), and every value must be finite and within
bounds of the element's nominal rating (docs/operation.md, "Measurements"):

- a load's kW, per leg: 0 .. k x the load's nominal apparent power (all its legs; -k x .. k x if the
  feeder gives the load a negative leg); its kvar, per leg, within +-k x the same; ``k`` is
  ``[verify] measured_load_max_ratio`` (3 by default); the leg count must be the feeder's;
- a PV unit's available power: 0 .. its kVA rating.

Anything else is dropped (the profile's value stands for that period) and counted for the sender:
``bad_measurements`` per area, one per dropped entry (a load's kW list, its kvar list, a PV unit's
value) and one for an answer that does not decode at all.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from extods.feeder.model import Feeder
from extods.operation.measure import decode_measurement


@dataclass(frozen=True)
class LoadBound:
    area: int
    legs: int
    kw_lo: float
    kw_hi: float
    kvar_abs: float


@dataclass(frozen=True)
class MeasurementBounds:
    """Who owns which element and what it can measure (``of_feeder``)."""

    loads: Mapping[str, LoadBound]
    pvs: Mapping[str, tuple[int, float]]  # PV name -> (area, kVA rating)

    @classmethod
    def of_feeder(cls, feeder: Feeder, bus_area: Mapping[str, int], load_max_ratio: float) -> MeasurementBounds:
        """The bounds of ``feeder``'s nominal loads and PV ratings, each element owned by its bus's area."""
        loads = {}
        for ld in feeder.loads:
            s = sum(abs(complex(p, q)) for p, q in zip(ld.kw, ld.kvar, strict=True))
            hi = load_max_ratio * s
            lo = -hi if any(p < 0 for p in ld.kw) else 0.0
            loads[ld.name] = LoadBound(bus_area[ld.bus], len(ld.kw), lo, hi, hi)
        pvs = {pv.name: (bus_area[pv.bus], float(pv.kva_rating)) for pv in feeder.pvs}
        return cls(loads, pvs)


@dataclass
class CheckedMeasurements:
    """The usable values of every area's answer (``merge_agent_values`` keywords) and what was dropped."""

    values: dict[str, dict[str, Any]] = field(
        default_factory=lambda: {"load_kw": {}, "load_kvar": {}, "pv_kw_available": {}})
    bad: dict[int, int] = field(default_factory=dict)  # area -> dropped entries
    used_areas: set[int] = field(default_factory=set)  # areas with at least one value used

    @property
    def bad_total(self) -> int:
        return sum(self.bad.values())


def _finite_within(values: list[float], lo: float, hi: float) -> bool:
    return all(math.isfinite(v) and lo <= v <= hi for v in values)


def _load_ok(bound: LoadBound | None, area: int, key: str, values: list[float]) -> bool:
    if bound is None or bound.area != area or len(values) != bound.legs:
        return False
    if key == "load_kw":
        return _finite_within(values, bound.kw_lo, bound.kw_hi)
    return _finite_within(values, -bound.kvar_abs, bound.kvar_abs)


def check_measurements(answers: Mapping[int, bytes], bounds: MeasurementBounds) -> CheckedMeasurements:
    """Every area's answer, each entry kept only if the sender owns the element and its value is in bounds."""
    out = CheckedMeasurements()
    for area, data in sorted(answers.items()):
        try:
            decoded = decode_measurement(data)
        except ValueError:
            out.bad[area] = out.bad.get(area, 0) + 1
            continue
        dropped = 0
        for key in ("load_kw", "load_kvar"):
            for name, values in decoded[key].items():
                if _load_ok(bounds.loads.get(name), area, key, values):
                    out.values[key][name] = values
                    out.used_areas.add(area)
                else:
                    dropped += 1
        for name, value in decoded["pv_kw_available"].items():
            owner = bounds.pvs.get(name)
            if owner is not None and owner[0] == area and _finite_within([value], 0.0, owner[1]):
                out.values["pv_kw_available"][name] = value
                out.used_areas.add(area)
            else:
                dropped += 1
        if dropped:
            out.bad[area] = out.bad.get(area, 0) + dropped
    return out
