"""The reader of loads: each leg as the engine connects it, rated at the bus base voltage.

A leg runs between two nodes; a leg to node 0 is phase to ground. OpenDSS puts kW / phases on each leg
(phase to neutral for wye, phase to next phase for delta, leg voltage rated at kV for one-phase and delta
loads, kV / sqrt3 for multi-phase wye). A leg whose other end is node 0 (a one-phase delta load given one
node, a wye on bus.1.0) is a wye leg; a leg between two phases is a delta leg; wye legs form one Load,
delta legs a delta Load each (all three legs of a bus together: one three-leg delta Load). Legs that ran
as different models in the solved base case (a heavily loaded phase below vminpu runs as an impedance)
are split into one Load per model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from extods.feeder.dss.engine import element_buses, query, sig, terminals
from extods.feeder.dss.raw import ReadContext
from extods.feeder.dss.read_loadshapes import read_shapes
from extods.feeder.model import PHASE_INDEX, Load

SQRT3 = math.sqrt(3.0)
LOAD_MODELS = {1: "constant_power", 2: "constant_impedance", 5: "constant_current"}
LOAD_EXPONENT = {"constant_power": 0, "constant_current": 1, "constant_impedance": 2}
_DELTA_ORDER = [("a", "b"), ("b", "c"), ("c", "a")]

Pair = tuple[int, int]
Limits = tuple[float, float, float]  # vminpu, vmaxpu, vlowpu


@dataclass(frozen=True)
class LegRating:
    """What every leg of one load shares: its model, rated voltage, power and voltage limits, solved voltages."""

    model: str
    v_rated_kv: float
    kw_leg: float
    kvar_leg: float
    limits: Limits
    solved_v: dict[int, complex]  # node -> solved voltage (V), node 0 at 0

    def at_base(self, v_base_kv: float, x: int, y: int) -> tuple[str, Limits, float, float]:
        """(model, limits, kW, kvar) of the leg x-y at the bus base voltage, as OpenDSS ran it when solved.

        OpenDSS runs a constant-power or constant-current leg as the constant impedance it has at vminpu
        (vmaxpu) while the leg's solved voltage is below (above) that share of its rating; inside the
        limits the leg keeps its model and its limits are rescaled from the rating to the bus base, so the
        leg switches at the same voltage in an exported model (whose loads are rated at the bus base).
        """
        vmin, vmax, vlow = self.limits
        ratio = v_base_kv / self.v_rated_kv
        solved = abs(self.solved_v.get(x, 0j) - self.solved_v.get(y, 0j)) / (1000.0 * self.v_rated_kv)
        model = self.model
        # a rating within 1 % of the base (0.277 kV on a 0.2771 kV bus) keeps its limits as written
        rescale = 1.0 if abs(ratio - 1.0) <= 0.01 or model == "constant_impedance" else ratio
        limits = (vmin / rescale, vmax / rescale, vlow / rescale)
        scale = ratio ** LOAD_EXPONENT[model]
        if model != "constant_impedance" and not vmin <= solved <= vmax:
            # below vlowpu OpenDSS uses the rated impedance, else the one the leg has at the limit
            limit = 1.0 if solved <= vlow else vmin if solved < vmin else vmax
            model = "constant_impedance"
            limits = (vmin, vmax, vlow)  # an impedance has no limits: kept as written
            scale = (ratio / limit) ** 2 * limit ** LOAD_EXPONENT[self.model]
        return model, limits, sig(self.kw_leg * scale), sig(self.kvar_leg * scale)


def leg_factor(ctx: ReadContext, bus: str, x: int, y: int) -> float:
    """|V_x - V_y| / |V| of two phase nodes at the angles OpenDSS solved: sqrt3 on a three-phase bus, 2 on
    the two legs of a split-phase (centre-tapped) secondary."""
    dss = ctx.dss
    active = dss.CktElement.Name()
    dss.Circuit.SetActiveBus(bus)
    mag_ang = dss.Bus.puVmagAngle()
    angle = {n: math.radians(mag_ang[2 * i + 1]) for i, n in enumerate(dss.Bus.Nodes())}
    dss.Circuit.SetActiveElement(active)
    if x not in angle or y not in angle or all(n in angle for n in (1, 2, 3)):
        return SQRT3  # a leg of a three-phase bus (its solved angles may be bent by a floating neutral)
    factor = abs(complex(math.cos(angle[x]), math.sin(angle[x])) - complex(math.cos(angle[y]), math.sin(angle[y])))
    return SQRT3 if abs(factor - SQRT3) <= abs(factor - 2.0) else 2.0


def _pairs(ctx: ReadContext, element: str, nodes: list[int], nph: int, delta: bool,
           kv: float) -> tuple[list[Pair], float]:
    """The node pairs of the load's legs and the legs' rated voltage (kV)."""
    if delta:
        if nph == 2:
            raise ctx.error(element, "two-phase delta loads are not supported")
        pairs = [(nodes[0], nodes[1])] if nph == 1 else [(nodes[i], nodes[(i + 1) % 3]) for i in range(3)]
        return pairs, kv
    neutral = nodes[nph] if len(nodes) > nph else 0
    return [(nodes[i], neutral) for i in range(nph)], (kv if nph == 1 else kv / SQRT3)


def _rating(ctx: ReadContext, elem: str, nodes: list[int], nph: int, v_rated_kv: float) -> LegRating:
    dss = ctx.dss
    element = f"load.{elem}"
    code = int(dss.Loads.Model())
    model = LOAD_MODELS.get(code)
    if model is None:
        model = "constant_power"
        ctx.warn(element, f"load model {code} is imported as constant_power (nearest supported model)")
    kw_leg = dss.Loads.kW() * dss.Solution.LoadMult() / nph
    kvar_leg = dss.Loads.kvar() * dss.Solution.LoadMult() / nph
    limits = (float(dss.Loads.Vminpu()), float(dss.Loads.Vmaxpu()), float(query(dss, f"load.{elem}.vlowpu")))
    raw_v = dss.CktElement.Voltages()
    solved_v = {n: complex(raw_v[2 * k], raw_v[2 * k + 1]) for k, n in enumerate(nodes) if n != 0}
    solved_v[0] = 0j
    return LegRating(model, v_rated_kv, kw_leg, kvar_leg, limits, solved_v)


@dataclass(frozen=True)
class _Leg:
    """One leg at the bus base: its phase (wye) or phase pair (delta), power, and the model it ran as."""

    phases: tuple[str, ...]
    kw: float
    kvar: float
    model: str
    limits: Limits


@dataclass(frozen=True)
class _Group:
    """One Load the legs make: legs of one connection that ran as one model."""

    connection: str
    phases: list[str]
    legs: list[_Leg]


def _legs(ctx: ReadContext, element: str, bus: str, pairs: list[Pair], rating: LegRating) -> list[_Leg]:
    kv_ln = ctx.raw.bus_kv_ln[bus]
    out: list[_Leg] = []
    for x, y in pairs:
        if x == y:
            ctx.warn(element, f"a leg connects node {x} to itself and draws nothing")
            continue
        if max(x, y) > 3:
            raise ctx.error(element, f"has its neutral on node {max(x, y)}, not grounded (a floating neutral)")
        if x != 0 and y != 0:
            a, b = ctx.phase_nodes(element, [x, y])
            model, limits, kw, kvar = rating.at_base(kv_ln * leg_factor(ctx, bus, x, y), x, y)
            out.append(_Leg((a, b), kw, kvar, model, limits))
        else:
            (p,) = ctx.phase_nodes(element, [x or y])
            if any(leg.phases == (p,) for leg in out):
                raise ctx.error(element, f"connects phase node {x or y} to ground twice")
            model, limits, kw, kvar = rating.at_base(kv_ln, x, y)
            out.append(_Leg((p,), kw, kvar, model, limits))
    return out


def _groups(ctx: ReadContext, element: str, legs: list[_Leg]) -> list[_Group]:
    """The Loads the legs make: the wye legs one Load, the delta legs one Load per leg or one three-leg Load;
    legs that ran as different models (some below vminpu) make one Load per model."""
    groups: list[_Group] = []
    wye = sorted((leg for leg in legs if len(leg.phases) == 1), key=lambda leg: PHASE_INDEX[leg.phases[0]])
    for kind in dict.fromkeys((leg.model, leg.limits) for leg in wye):
        same = [leg for leg in wye if (leg.model, leg.limits) == kind]
        groups.append(_Group("wye", [leg.phases[0] for leg in same], same))
    canonical = {frozenset(pair): pair for pair in _DELTA_ORDER}
    by_leg = {canonical[frozenset(leg.phases)]: leg for leg in legs if len(leg.phases) == 2}
    if len(by_leg) != sum(1 for leg in legs if len(leg.phases) == 2):
        raise ctx.error(element, "connects the same pair of phases twice")
    if len(by_leg) == 3 and len({(leg.model, leg.limits) for leg in by_leg.values()}) == 1:
        groups.append(_Group("delta", ["a", "b", "c"], [by_leg[g] for g in _DELTA_ORDER]))
    else:
        for (a, b), leg in by_leg.items():
            groups.append(_Group("delta", sorted((a, b), key=PHASE_INDEX.__getitem__), [leg]))
    return groups


def _suffix(group: _Group, groups: list[_Group]) -> str:
    """The Load's name suffix: none for a load's only group, ``_y`` for its wye legs, else the phases."""
    if len(groups) == 1:
        return ""
    if group.connection == "wye" and sum(1 for g in groups if g.connection == "wye") == 1:
        return "_y"
    return "_" + "".join(group.phases)


def _limit_or_none(v: float, default: float) -> float | None:
    return None if math.isclose(v, default, rel_tol=1e-9) else sig(v)


def read_load(ctx: ReadContext, elem: str) -> None:
    """A load: its legs at the bus base voltage, as one wye Load and / or delta Loads (module docstring)."""
    dss = ctx.dss
    element = f"load.{elem}"
    dss.Loads.Name(elem)
    nph = dss.Loads.Phases()
    nodes = terminals(dss)[0]
    delta = bool(dss.Loads.IsDelta())
    kv = float(dss.Loads.kV())
    pairs, v_rated_kv = _pairs(ctx, element, nodes, nph, delta, kv)
    bus = element_buses(dss)[0]
    ctx.base_kv_ln(element, bus)
    rating = _rating(ctx, elem, nodes, nph, v_rated_kv)
    legs = _legs(ctx, element, bus, pairs, rating)
    if any(leg.model != rating.model for leg in legs):
        ctx.warn(element, f"legs rated {v_rated_kv:g} kV ran outside vminpu/vmaxpu in the solved base case: "
                 "imported as the constant impedance OpenDSS runs them as")
    groups = _groups(ctx, element, legs)
    shapes = read_shapes(ctx, element, dss.Loads.Daily(), dss.Loads.Yearly(), dss.Loads.Duty())
    for group in groups:
        model, limits = group.legs[-1].model, group.legs[-1].limits
        ctx.raw.loads.append(
            Load(
                name=elem + _suffix(group, groups),
                bus=bus,
                phases=group.phases,  # type: ignore[arg-type]
                connection=group.connection,  # type: ignore[arg-type]
                kw=[leg.kw for leg in group.legs],
                kvar=[leg.kvar for leg in group.legs],
                model=model,  # type: ignore[arg-type]
                vmin_pu=_limit_or_none(limits[0], 0.95),
                vmax_pu=_limit_or_none(limits[1], 1.05),
                vlow_pu=_limit_or_none(limits[2], 0.5),
                **shapes,
            )
        )
