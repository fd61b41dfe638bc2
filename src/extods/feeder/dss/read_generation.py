"""Readers of generation: PV systems, generators and storage.

PVSystems, and Generators of the models dispatched like them (constant kW/kvar, current-limited
inverter), become PV units the OPF dispatches; other generator models and storage keep the output
OpenDSS solved, as a fixed (negative, constant-power) load named ``<class>_<name>``.
"""

from __future__ import annotations

import numpy as np

from extods.feeder.dss.engine import element_buses, sig, terminals
from extods.feeder.dss.raw import ReadContext
from extods.feeder.dss.read_loadshapes import read_shapes
from extods.feeder.model import PHASE_INDEX, PHASES, Load, PVUnit

#: OpenDSS Generator models dispatched like PV units: constant kW/kvar (1), current-limited inverter (7)
DISPATCHABLE_GENERATOR_MODELS = {1, 7}


def read_pvsystem(ctx: ReadContext, elem: str) -> None:
    """A PVSystem: a PV unit with its kVA rating and Pmpp x irradiance available."""
    dss = ctx.dss
    dss.PVsystems.Name(elem)
    kva = float(dss.PVsystems.kVARated())
    kw_avail = float(dss.PVsystems.Pmpp()) * float(dss.PVsystems.Irradiance())
    pf = float(dss.PVsystems.pf())  # what `extods powerflow --pv model` runs it at
    shapes = read_shapes(ctx, f"pvsystem.{elem}", dss.PVsystems.daily(), dss.PVsystems.yearly(), dss.PVsystems.duty())
    _add_pv_unit(ctx, f"pvsystem.{elem}", elem, kva, kw_avail, shapes, pf=pf)


def read_generator(ctx: ReadContext, elem: str) -> None:
    """Constant-PQ (model 1) and current-limited inverter (model 7) units are dispatchable PV-like units;
    other models (voltage-regulating, constant impedance, ...) keep their solved output as a fixed injection.
    """
    dss = ctx.dss
    dss.Generators.Name(elem)
    model = int(dss.Generators.Model())
    kw = float(dss.Generators.kW()) * float(dss.Solution.GenMult())
    element = f"generator.{elem}"
    if model == 6:
        raise ctx.error(element, "model 6 is a user-written model (DLL): its behaviour cannot be represented")
    if kw <= 0:
        ctx.warn(element, "produces 0 kW in the snapshot: left out (no PV unit, no injection)")
        return
    if model in DISPATCHABLE_GENERATOR_MODELS:
        dss.Generators.Name(elem)
        kva = float(dss.Generators.kVARated())
        kw_avail = float(dss.Generators.kW()) * float(dss.Solution.GenMult())
        shapes = read_shapes(ctx, element, dss.Generators.daily(), dss.Generators.Yearly(), dss.Generators.duty())
        _add_pv_unit(ctx, element, elem, kva, kw_avail, shapes)
        ctx.warn(element, f"generator model {model} imported as a dispatchable PV-like unit ({kw:g} kW available)")
        return
    _fixed_injection(ctx, "generator", elem, f"generator model {model} cannot be dispatched like a PV unit")


def read_storage(ctx: ReadContext, elem: str) -> None:
    """A storage unit: its solved output as a fixed injection (the OPF does not dispatch storage)."""
    _fixed_injection(ctx, "storage", elem, "storage is not dispatched by the OPF")


def _add_pv_unit(ctx: ReadContext, element: str, elem: str, kva: float, kw_avail: float,
                 shapes: dict[str, str | None], *, pf: float = 1.0) -> None:
    """The active PV-like element as a PVUnit (phase to phase: split equally over both phases)."""
    dss = ctx.dss
    nph = dss.CktElement.NumPhases()
    nodes = terminals(dss)[0]
    conductors = nodes[:nph]
    if len(nodes) > nph and nodes[nph] != 0:
        if 1 <= nodes[nph] <= 3 and nph == 1:
            conductors = nodes[:2]
            ctx.warn(element, "connected phase to phase; imported as split equally over both phases")
        else:
            raise ctx.error(element, f"neutral on node {nodes[nph]}, not grounded")
    phases = sorted(ctx.phase_nodes(element, conductors), key=PHASE_INDEX.__getitem__)
    if kva <= 0:
        raise ctx.error(element, f"kVA rating {kva} must be positive")
    ctx.raw.pvs.append(
        PVUnit(
            name=elem,
            bus=element_buses(dss)[0],
            phases=phases,
            kva_rating=sig(kva),
            kw_available=sig(max(kw_avail, 0.0)),
            pf=None if pf == 1.0 else sig(pf),
            **shapes,
        )
    )


def _fixed_injection(ctx: ReadContext, cls: str, elem: str, why: str) -> None:
    """The element's solved output per phase as a constant-power (negative) load named ``<cls>_<elem>``."""
    dss = ctx.dss
    element = f"{cls}.{elem}"
    dss.Circuit.SetActiveElement(element)
    nc = dss.CktElement.NumConductors()
    nodes = terminals(dss)[0]
    powers = np.asarray(dss.CktElement.Powers(), dtype=float)[: 2 * nc]
    by_phase: dict[str, complex] = {}
    for k, node in enumerate(nodes):
        if 1 <= node <= 3:
            p = PHASES[node - 1]
            by_phase[p] = by_phase.get(p, 0j) + complex(powers[2 * k], powers[2 * k + 1])
    phases = sorted(by_phase, key=PHASE_INDEX.__getitem__)
    if not phases:
        raise ctx.error(element, f"connects to nodes {nodes}: no phase node")
    total = sum(by_phase.values())
    ctx.warn(element, f"{why}: imported as a fixed injection of {-total.real:.6g} kW, {-total.imag:.6g} kvar")
    if abs(total) == 0:
        return
    ctx.raw.loads.append(
        Load(
            name=f"{cls}_{elem}",
            bus=element_buses(dss)[0],
            phases=phases,  # type: ignore[arg-type]
            connection="wye",
            kw=[sig(by_phase[p].real) + 0.0 for p in phases],
            kvar=[sig(by_phase[p].imag) + 0.0 for p in phases],
            model="constant_power",
            vmin_pu=0.5,
            vmax_pu=1.5,
        )
    )
