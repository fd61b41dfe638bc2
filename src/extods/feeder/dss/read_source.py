"""The reader of the source: OpenDSS's Vsource (the circuit's own, ``New Circuit``) becomes the feeder's source."""

from __future__ import annotations

import math

from extods.feeder.dss.engine import element_buses, sig, terminals
from extods.feeder.dss.raw import ReadContext
from extods.feeder.model import PHASE_INDEX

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
        raw.source_v_pu = sig(dss.Vsources.PU() * dss.Vsources.BasekV() / (kv_ln * SQRT3))
        return
    conductors = ctx.phase_nodes(element, terms[0][:nph])
    raw.bus_phases[bus] = sorted(conductors, key=PHASE_INDEX.__getitem__)
    kv_phase = dss.Vsources.BasekV() if nph == 1 else dss.Vsources.BasekV() / SQRT3
    raw.source_v_pu = sig(dss.Vsources.PU() * kv_phase / kv_ln)
    ctx.warn(element, f"a {nph}-phase source: bus {bus!r} has phases {raw.bus_phases[bus]} only")
