"""Glue between a finished run's ``RunStatistics`` (``CoordinatorMachine.statistics()``) and the result
files, shared by the simulator, the live commands and the bench."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from extods.case.prepared import PreparedCase
from extods.protocol.recorder import RunStatistics


def area_sizes(case: PreparedCase) -> dict[int, tuple[int, int]]:
    """``{area: (buses, pvs)}`` of the case's partition, as ``build_summary`` wants it."""
    return {a.area: (len(a.buses), len(a.pvs)) for a in case.partition.areas}


def setpoint_rows(case: PreparedCase, stats: RunStatistics) -> list[tuple[str, str, str, float, float]]:
    """The final setpoints of every area as setpoints.csv rows (pv, bus, phase, p_kw, q_kvar)."""
    bus_of = {pv.name: pv.bus for pv in case.feeder.pvs}
    rows = []
    for s in sorted(stats.areas, key=lambda x: x.area):
        for pv, phase, p, q in s.setpoints:
            rows.append((pv, bus_of.get(pv, ""), phase, p, q))
    return rows


def centralized_objective(case: PreparedCase) -> float | None:
    """The centralized optimum (the accuracy benchmark), None when it is not solved to optimality."""
    central = case.centralized
    return central.objective if central.ok else None


def setpoint_gaps(case: PreparedCase, stats: RunStatistics) -> dict[str, float | None]:
    """The distributed setpoints against the centralized OPF's: ``setpoint_gap_kw``, the largest |p - p*| or
    |q - q*| over PV phases (kW / kvar), and ``setpoint_gap_rating_rel``, the largest such gap divided by the
    phase's rating (a unit's kVA / its phases). None when the centralized OPF did not solve or an area's
    setpoints are missing."""
    central = case.centralized
    if not central.ok:
        return {"setpoint_gap_kw": None, "setpoint_gap_rating_rel": None}
    ref = {(pv, ph): (p, q) for pv, _bus, ph, p, q in central.setpoints}
    rating = {pv.name: pv.kva_rating / len(pv.phases) for pv in case.feeder.pvs}
    gap_kw = gap_rel = 0.0
    for s in stats.areas:
        got = s.setpoints
        if len(got) != s.pv_count:
            return {"setpoint_gap_kw": None, "setpoint_gap_rating_rel": None}  # an area never reported its PV
        for pv, ph, p, q in got:
            p0, q0 = ref[(pv, ph)]
            g = max(abs(p - p0), abs(q - q0))
            gap_kw = max(gap_kw, g)
            gap_rel = max(gap_rel, g / rating[pv])
    return {"setpoint_gap_kw": gap_kw, "setpoint_gap_rating_rel": gap_rel}


class SizeRange:
    """Running min/max of datagram sizes (bytes)."""

    __slots__ = ("count", "max_bytes", "min_bytes")

    def __init__(self) -> None:
        self.count = 0
        self.min_bytes = 0
        self.max_bytes = 0

    def add(self, size: int) -> None:
        if self.count == 0 or size < self.min_bytes:
            self.min_bytes = size
        if size > self.max_bytes:
            self.max_bytes = size
        self.count += 1

    def as_dict(self) -> dict[str, int]:
        return {"min_bytes": self.min_bytes, "max_bytes": self.max_bytes, "count": self.count}


def merged_range(ranges: Iterable[SizeRange]) -> dict[str, int] | None:
    """One min/max over several ranges (None when none saw a datagram)."""
    seen = [r for r in ranges if r.count]
    if not seen:
        return None
    return {"min_bytes": min(r.min_bytes for r in seen), "max_bytes": max(r.max_bytes for r in seen),
            "count": sum(r.count for r in seen)}


def counter_dict(counter: Mapping[str, int]) -> dict[str, int]:
    """A plain dict of the non-zero counts, sorted by name."""
    return {k: int(v) for k, v in sorted(counter.items()) if v}
