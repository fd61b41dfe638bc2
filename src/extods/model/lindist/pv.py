"""PV outputs of a power flow: as OpenDSS runs each unit (``model``), at unity power factor, or off.

``model`` follows OpenDSS's PVSystem at a fixed power factor with its default reactive priority: the unit's
reactive power is ``P_avail tan(acos |pf|)`` (absorbed where pf < 0), capped at its kVA rating, and the active
power is what the rating leaves, ``min(P_avail, sqrt(kVA^2 - Q^2))``, with ``P_avail`` its available power
(Pmpp times irradiance, as imported). A unit without a pf runs at 1. Each phase carries an equal share.
Like OpenDSS's constant-power PVSystem (its default ``model=1``), a unit whose voltage leaves
``[PV_VMIN_PU, PV_VMAX_PU]`` (OpenDSS's defaults, 0.9 and 1.1; the feeder file does not carry other values)
becomes the constant impedance it has at the limit: its output scales with ``(V / limit)^2``, so the power
flow is solved again at the new outputs until they settle. ``unity`` is every unit at its available power,
unity pf, uncapped (the loss terms' base case).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Literal

import numpy as np

from extods.feeder.model import Feeder, PVUnit
from extods.model.lindist.build import loss_terms
from extods.model.lindist.layout import LinDistModel
from extods.model.lindist.losses import LossSolution
from extods.model.lindist.powerflow import iterated_powerflow, powerflow_state
from extods.model.lindist.terms import LossTerms, Node
from extods.model.lindist.validity import ModelRangeError

PVMode = Literal["model", "unity", "off"]
PV_MODES: tuple[str, ...] = ("model", "unity", "off")
#: OpenDSS's PVSystem defaults: outside these (pu of the unit's voltage) it runs as a constant impedance
PV_VMIN_PU, PV_VMAX_PU = 0.9, 1.1
#: the voltage-dependent outputs have settled when no unit's output moves by more than this (kW, kvar)
SETTLE_KW = 1e-6
SETTLE_MAX = 50


def unit_output_kw(pv: PVUnit) -> tuple[float, float]:
    """(p_kw, q_kvar) of the whole unit as OpenDSS runs it (q > 0 injects)."""
    pf = 1.0 if pv.pf is None else pv.pf
    p_avail = pv.kw_available
    q = math.copysign(p_avail * math.sqrt(max(1.0 / pf**2 - 1.0, 0.0)), pf)
    q = max(-pv.kva_rating, min(pv.kva_rating, q))
    p = min(p_avail, math.sqrt(max(pv.kva_rating**2 - q**2, 0.0)))
    return p, q


def voltage_factor(v_pu: float) -> float:
    """The output scale of a constant-power unit at ``v_pu``: 1 inside its limits, ``(V / limit)^2`` outside."""
    if v_pu > PV_VMAX_PU:
        return (v_pu / PV_VMAX_PU) ** 2
    if v_pu < PV_VMIN_PU:
        return (v_pu / PV_VMIN_PU) ** 2
    return 1.0


def pv_outputs(
    feeder: Feeder, mode: PVMode, voltages: Mapping[Node, float] | None = None
) -> dict[tuple[str, str], tuple[float, float]] | None:
    """Per (pv, phase) the (p_kw, q_kvar) of ``mode``; None for ``unity`` and ``off`` (``pv_vector``'s
    own conventions: ``use_pv`` tells them apart). ``voltages``: the node voltages the units see (the mean
    over a unit's phases is its voltage); without them every unit is inside its limits."""
    if mode != "model":
        return None
    out: dict[tuple[str, str], tuple[float, float]] = {}
    for pv in feeder.pvs:
        p, q = unit_output_kw(pv)
        if voltages is not None:
            v = [voltages[(pv.bus, ph)] for ph in pv.phases if (pv.bus, ph) in voltages]
            k = voltage_factor(sum(v) / len(v)) if v else 1.0
            p, q = p * k, q * k
        n = len(pv.phases)
        for phase in pv.phases:
            out[(pv.name, phase)] = (p / n, q / n)
    return out


def mode_powerflow(
    feeder: Feeder, mode: PVMode, *, losses: LossTerms | str | None = "auto", iterate: bool = False
) -> tuple[LinDistModel, np.ndarray, LossSolution | None]:
    """The power flow with the PV units of ``mode`` (``iterate``: loss terms at its own operating point,
    ``iterated_powerflow``; else ``losses`` as ``build_model``). Returns the model, x and, when iterated,
    the loss terms' fixed point."""
    use_pv = mode != "off"
    if losses == "auto" and not iterate:
        losses = loss_terms(feeder)  # once, for every re-solve below

    def solve(outputs: Mapping[tuple[str, str], tuple[float, float]] | None):
        if iterate:
            return iterated_powerflow(feeder, outputs, use_pv=use_pv)
        model, x = powerflow_state(feeder, outputs, use_pv=use_pv, losses=losses)
        return model, x, None

    outputs = pv_outputs(feeder, mode)
    model, x, solution = solve(outputs)
    if outputs is None:
        return model, x, solution
    for _ in range(SETTLE_MAX):
        new = pv_outputs(feeder, mode, model.voltages_pu(x))
        assert new is not None
        moved = max((abs(a - b) for k in new for a, b in zip(new[k], outputs[k], strict=True)), default=0.0)
        if moved < SETTLE_KW:
            return model, x, solution
        outputs = new
        model, x, solution = solve(outputs)
    raise ModelRangeError(f"feeder {feeder.name!r}: the PV units' voltage-dependent outputs do not settle "
                          f"(still moving by {moved:.3g} kW after {SETTLE_MAX} power flows); refused")
