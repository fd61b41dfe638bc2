"""The reader of the source: OpenDSS's Vsource (the circuit's own, ``New Circuit``) becomes the feeder's source.

A source whose own voltage does not match the base its bus got from ``Set VoltageBases`` (a one-phase
``basekv=7.2 phases=1`` is 7.2 kV across its phase; ``voltagebases=[7.2]`` makes the bus's base 7.2 kV line
to line, 4.16 kV line to neutral, so the source sits at 1.73 pu) is imported with the source's own voltage
as the base of its voltage zone (the buses reached from it through lines, switches and reactors, up to the
first transformer, that share its base), announced with a DssImportWarning. A source still outside the
format's range after that (``pu=1.6``) is refused in one line naming the source and its base.
"""

from __future__ import annotations

import math
from typing import Any

from extods.feeder.dss.engine import element_buses, sig, terminals
from extods.feeder.dss.raw import ReadContext
from extods.feeder.model import PHASE_INDEX, SOURCE_V_PU_RANGE

SQRT3 = math.sqrt(3.0)


def read_vsource(ctx: ReadContext, elem: str) -> None:
    """The source bus and its voltage in pu of the bus base; one source only, its second terminal grounded.

    A one- or two-phase source's BasekV is the voltage across one phase (OpenDSS's convention); only its
    phases live at the source bus.
    """
    dss, raw = ctx.dss, ctx.raw
    element = f"vsource.{elem}"
    if raw.source_bus:
        raise ctx.error(element, f"a second source (after the one at {raw.source_bus!r})")
    dss.Vsources.Name(elem)
    nph = dss.Vsources.Phases()
    terms = terminals(dss)
    if len(terms) > 1 and any(terms[1]):
        raise ctx.error(element, "its second terminal is not grounded")
    bus = element_buses(dss)[0]
    kv_ln = raw.bus_kv_ln.get(bus, 0.0)
    if kv_ln <= 0:
        raise ctx.error(element, f"bus {bus!r} has no base voltage (Set VoltageBases / CalcVoltageBases)")
    raw.source_bus = bus
    if nph == 3:
        kv_own_ln = dss.Vsources.BasekV() / SQRT3
        raw.source_v_pu = sig(dss.Vsources.PU() * dss.Vsources.BasekV() / (kv_ln * SQRT3))
    else:
        conductors = ctx.phase_nodes(element, terms[0][:nph])
        raw.bus_phases[bus] = sorted(conductors, key=PHASE_INDEX.__getitem__)
        kv_own_ln = dss.Vsources.BasekV() if nph == 1 else dss.Vsources.BasekV() / SQRT3
        raw.source_v_pu = sig(dss.Vsources.PU() * kv_own_ln / kv_ln)
        ctx.warn(element, f"a {nph}-phase source: bus {bus!r} has phases {raw.bus_phases[bus]} only")
    if not SOURCE_V_PU_RANGE[0] < raw.source_v_pu < SOURCE_V_PU_RANGE[1]:
        _rebase_source_zone(ctx, element, nph, kv_ln, kv_own_ln)


def _rebase_source_zone(ctx: ReadContext, element: str, nph: int, kv_ln: float, kv_own_ln: float) -> None:
    """Give the source's voltage zone the source's own voltage as its base (module docstring), or refuse."""
    dss, raw = ctx.dss, ctx.raw
    v_pu, pu = raw.source_v_pu, float(dss.Vsources.PU())
    basekv = float(dss.Vsources.BasekV())
    where = f"its basekv={basekv:g} kV ({'across its phase' if nph == 1 else 'line to line'}) at pu={pu:g}"
    base = f"bus {raw.source_bus!r} has the base {kv_ln:.4g} kV line to neutral ({kv_ln * SQRT3:.4g} kV line to line)"
    if not SOURCE_V_PU_RANGE[0] < pu < SOURCE_V_PU_RANGE[1]:
        raise ctx.error(element, f"{where} is {v_pu:.4g} pu: {base}; the feeder format holds a source between "
                        f"{SOURCE_V_PU_RANGE[0]:g} and {SOURCE_V_PU_RANGE[1]:g} pu")
    zone = _voltage_zone(dss, raw.source_bus, raw.bus_kv_ln)
    for b in zone:
        raw.bus_kv_ln[b] = kv_own_ln
    raw.source_v_pu = sig(pu)
    ctx.warn(element, f"{where} would be {v_pu:.4g} pu, as {base} (Set VoltageBases): the {len(zone)} bus(es) "
             f"of its voltage zone are imported with the source's own base, {kv_own_ln:.4g} kV line to neutral "
             f"({kv_own_ln * SQRT3:.4g} kV line to line)")


def _voltage_zone(dss: Any, source_bus: str, bus_kv_ln: dict[str, float]) -> list[str]:
    """The buses reached from ``source_bus`` through power-delivery elements other than transformers
    (lines, switches, series reactors and capacitors) that have the source bus's base voltage."""
    neighbours: dict[str, set[str]] = {}
    more = dss.PDElements.First()
    while more:
        if not dss.CktElement.Name().lower().startswith("transformer."):
            buses = element_buses(dss)
            for a in buses:
                for b in buses:
                    if a != b:
                        neighbours.setdefault(a, set()).add(b)
        more = dss.PDElements.Next()
    base = bus_kv_ln[source_bus]
    zone, stack = {source_bus}, [source_bus]
    while stack:
        for b in neighbours.get(stack.pop(), ()):
            if b not in zone and math.isclose(bus_kv_ln.get(b, 0.0), base, rel_tol=1e-6):
                zone.add(b)
                stack.append(b)
    return sorted(zone)
