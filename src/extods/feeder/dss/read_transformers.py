"""The reader of transformers: plain two-winding units by nameplate, all others as coupled admittances.

A plain unit (wye-wye, neutrals grounded, the same phase nodes: ``coupled.is_plain``) keeps its nameplate;
one a RegControl drives becomes a regulator with the per-phase ratio the control settled to in the solved
base case (a disabled RegControl also marks a regulator, at its fixed tap: that is how the export writes
regulators). Every other unit is read by ``coupled.read_unit``. Each unit's no-load loss and magnetizing
current become a shunt Reactor ``<name>_mag`` at its second winding.
"""

from __future__ import annotations

import math

from extods.feeder.dss.coupled import is_plain, read_unit
from extods.feeder.dss.engine import any_terminal_open, element_buses, query, sig, terminals
from extods.feeder.dss.raw import RawBranch, ReadContext, Winding
from extods.feeder.model import PHASE_INDEX, Reactor

SQRT3 = math.sqrt(3.0)


def read_transformer(ctx: ReadContext, elem: str) -> None:
    """A transformer (a regulator if a RegControl names it) and its magnetizing branch."""
    dss = ctx.dss
    element = f"transformer.{elem}"
    regulated = elem in ctx.regulated
    dss.Transformers.Name(elem)
    if is_plain(dss, terminals(dss)):
        _read_plain(ctx, elem, regulated)
    elif regulated:
        raise ctx.error(element, "a RegControl on a transformer other than wye-wye is not supported")
    else:
        ctx.raw.coupled.append(read_unit(dss, elem, lambda msg: ctx.error(element, msg)))
    _read_magnetizing(ctx, elem)


def _windings(ctx: ReadContext, element: str, terms: list[list[int]], nph: int) -> list[Winding]:
    dss = ctx.dss
    windings = []
    for w, nodes in zip((1, 2), terms, strict=True):
        dss.Transformers.Wdg(w)
        delta = bool(dss.Transformers.IsDelta())
        if delta and nph == 1:
            raise ctx.error(element, "a single-phase winding connected phase to phase is not supported")
        if not delta and len(nodes) > nph and nodes[nph] != 0:
            raise ctx.error(element, f"winding {w} has its neutral on node {nodes[nph]}, not grounded")
        windings.append(
            Winding(
                kv=float(dss.Transformers.kV()),
                kva=float(dss.Transformers.kVA()),
                r_percent=float(dss.Transformers.R()),
                delta=delta,
                tap=float(dss.Transformers.Tap()),
            )
        )
    return windings


def _read_plain(ctx: ReadContext, elem: str, regulated: bool) -> None:
    dss = ctx.dss
    element = f"transformer.{elem}"
    nw = dss.Transformers.NumWindings()
    if nw != 2:
        raise ctx.error(element, f"has {nw} windings; only two-winding transformers are supported")
    nph = dss.CktElement.NumPhases()
    terms = terminals(dss)
    w1, w2 = _windings(ctx, element, terms, nph)
    n1, n2 = terms[0][:nph], terms[1][:nph]
    if n1 != n2:
        raise ctx.error(element, f"connects nodes {n1} to different nodes {n2}")
    if any_terminal_open(dss):
        raise ctx.error(element, "has an open terminal")
    conductors = ctx.phase_nodes(element, n1)
    ratio = w2.tap / w1.tap
    buses = element_buses(dss)
    ctx.raw.branches.append(
        RawBranch(
            name=elem,
            bus1=buses[0],
            bus2=buses[1],
            phases=sorted(conductors, key=PHASE_INDEX.__getitem__),
            kind="regulator" if regulated else "transformer",
            w1=w1,
            w2=w2,
            x_percent=float(dss.Transformers.Xhl()),
            unit_phases=nph,
            taps={p: ratio for p in conductors},
            members=[elem],
            controls=[{**control, "phases": sorted(conductors, key=PHASE_INDEX.__getitem__)}]
            if (control := ctx.reg_controls.get(elem)) is not None and regulated else [],
        )
    )


def _read_magnetizing(ctx: ReadContext, elem: str) -> None:
    """A transformer's no-load loss and magnetizing current: a shunt Reactor ``<name>_mag`` at winding 2.

    OpenDSS connects this shunt at the second winding's terminals (the tests pin that down against the
    engine); the transformer itself is then written with ``%noloadloss=0 %imag=0``. A phase-to-phase
    (delta) winding's shunt is taken as its wye equivalent at balanced voltages.
    """
    dss = ctx.dss
    element = f"transformer.{elem}"
    try:
        imag = float(query(dss, f"{element}.%imag"))
        nll = float(query(dss, f"{element}.%noloadloss"))
    except ValueError:
        return
    if imag <= 0 and nll <= 0:
        return
    dss.Circuit.SetActiveElement(element)
    dss.Transformers.Name(elem)
    dss.Transformers.Wdg(1)
    kva = float(dss.Transformers.kVA())
    dss.Transformers.Wdg(2)
    kv = float(dss.Transformers.kV())
    delta = bool(dss.Transformers.IsDelta())
    nph = dss.CktElement.NumPhases()
    nodes = terminals(dss)[1]
    between_phases = delta or (nph == 1 and len(nodes) > 1 and 1 <= nodes[1] <= 3)
    phase_nodes = nodes[:2] if (nph == 1 and between_phases) else nodes[:nph]
    if any(not 1 <= n <= 3 for n in phase_nodes):
        ctx.warn(element, f"its magnetizing branch on nodes {phase_nodes} is left out")
        return
    bus = element_buses(dss)[1]
    kv_ln = ctx.raw.bus_kv_ln.get(bus, 0.0)
    if kv_ln <= 0:
        return
    v_rated = kv if (nph == 1 or between_phases) else kv / SQRT3
    v_base = kv_ln * (SQRT3 if between_phases else 1.0)
    s_phase = complex(nll, imag) / 100.0 * kva / len(phase_nodes) * (v_base / v_rated) ** 2
    phases = sorted(ctx.phase_nodes(element, phase_nodes), key=PHASE_INDEX.__getitem__)
    ctx.raw.reactors.append(
        Reactor(
            name=f"{elem}_mag",
            bus=bus,
            phases=phases,
            kw=[sig(s_phase.real)] * len(phases),
            kvar=[sig(s_phase.imag)] * len(phases),
        )
    )
