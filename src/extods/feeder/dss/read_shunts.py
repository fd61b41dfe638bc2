"""Readers of shunt elements: capacitors and reactors (a reactor between two buses is a series branch).

A shunt's power per phase is taken at balanced base voltages from its primitive admittance: exact for
wye banks; a delta capacitor becomes the wye bank with the same kvar (announced).
"""

from __future__ import annotations

import math

import numpy as np

from extods.feeder.dss.engine import element_buses, sig, terminals, yprim
from extods.feeder.dss.raw import ReadContext
from extods.feeder.dss.read_branches import read_series_reactor
from extods.feeder.model import PHASE_INDEX, Capacitor, Reactor

#: nominal phase angles of a three-phase bus, for a shunt's power at balanced base voltages
_ANGLE = {"a": 0.0, "b": -2 * math.pi / 3, "c": 2 * math.pi / 3}


def _balanced_power_va(ctx: ReadContext, v_ln: float, conductors: list[str], nph: int) -> np.ndarray:
    """Complex power (VA) drawn per conductor by the active shunt at balanced base voltages ``v_ln`` (V)."""
    y11 = yprim(ctx.dss)[:nph, :nph]
    v = np.array([v_ln * np.exp(1j * _ANGLE[p]) for p in conductors])
    return v * np.conj(y11 @ v)


def read_capacitor(ctx: ReadContext, elem: str) -> None:
    """A shunt capacitor bank (bus2 grounded); series capacitors are refused."""
    dss = ctx.dss
    element = f"capacitor.{elem}"
    dss.Capacitors.Name(elem)
    nph = dss.CktElement.NumPhases()
    terms = terminals(dss)
    t1 = terms[0]
    t2 = terms[1] if len(terms) > 1 else [0] * len(t1)  # a delta bank has one terminal
    delta = bool(dss.Capacitors.IsDelta())
    if not delta and any(t2[:nph]):
        raise ctx.error(element, f"bus2 is not ground (nodes {t2[:nph]}): series capacitors are not supported")
    conductors = ctx.phase_nodes(element, t1[:nph])
    bus = element_buses(dss)[0]
    v_ln = ctx.base_kv_ln(element, bus) * 1e3
    if delta:
        ctx.warn(element, "delta capacitor imported as the wye bank with the same kvar at balanced voltage")
    s = _balanced_power_va(ctx, v_ln, conductors, nph)
    kvar_by_phase = {p: sig(-float(s[i].imag) / 1e3) for i, p in enumerate(conductors)}
    phases = sorted(conductors, key=PHASE_INDEX.__getitem__)
    control = ctx.raw.cap_controls.get(elem)
    if control is not None:  # the bank's rating with every step in service, per phase at the bus base
        kv_ln = float(dss.Capacitors.kV()) / (math.sqrt(3.0) if nph > 1 and not delta else 1.0)
        per_phase = float(dss.Capacitors.kvar()) / nph * (v_ln / 1e3 / kv_ln) ** 2 if kv_ln > 0 else 0.0
        control["kvar_rated"] = [sig(per_phase)] * len(phases)
    ctx.raw.capacitors.append(Capacitor(name=elem, bus=bus, phases=phases, kvar=[kvar_by_phase[p] for p in phases]))


def read_reactor(ctx: ReadContext, elem: str) -> None:
    """A series reactor (two buses) is a branch of kind reactor; a shunt one (bus2 ground) a Reactor."""
    dss = ctx.dss
    element = f"reactor.{elem}"
    nph = dss.CktElement.NumPhases()
    terms = terminals(dss)
    t1 = terms[0]
    t2 = terms[1] if len(terms) > 1 else [0] * len(t1)
    buses = element_buses(dss)
    dss.Reactors.Name(elem)
    if dss.Reactors.IsDelta():
        raise ctx.error(element, "a shunt reactor connected phase to phase (delta) is not supported")
    if any(t2[:nph]):
        read_series_reactor(ctx, elem, t1, t2, buses)
        return
    bus = buses[0]
    v_ln = ctx.base_kv_ln(element, bus) * 1e3
    if any(t1[nph:]) or len(set(t1[:nph])) != nph:
        raise ctx.error(element, "a shunt reactor connected phase to phase (delta) is not supported")
    conductors = ctx.phase_nodes(element, t1[:nph])
    s = _balanced_power_va(ctx, v_ln, conductors, nph) / 1e3  # kVA drawn per phase at balanced base voltage
    by_phase = {p: s[i] for i, p in enumerate(conductors)}
    phases = sorted(conductors, key=PHASE_INDEX.__getitem__)
    ctx.raw.reactors.append(
        Reactor(
            name=elem,
            bus=bus,
            phases=phases,
            kw=[sig(float(by_phase[p].real)) + 0.0 for p in phases],
            kvar=[sig(float(by_phase[p].imag)) + 0.0 for p in phases],
        )
    )
