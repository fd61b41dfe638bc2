"""What the OPF minimises (``[opf] objective``, ``band``, ``[opf.weights]``; docs/model.md, "Objectives").

- ``voltage`` (the paper's, the default): ``sum over nodes (w - 1)^2``.
- ``band``: the band [v_min, v_max] is a constraint only; the objective is the cost of curtailed PV
  energy, then (small weights) of reactive power and of the network's losses.
- ``weighted``: ``weights.voltage`` x the voltage term plus the three costs of ``band``.

The costs are rates: with the weights in cost per kWh (curtailment, losses) and per kvarh (reactive
power), a term is ``weight x power in MW``, i.e. the cost per hour in thousands of the weights' unit
(kW x 1/1000): a period of h hours costs ``objective x 1000 x h``. Powers in the QP are in pu of the
feeder's ``s_base_mva``, so a cost's QP coefficient is ``weight x s_base_mva`` per pu. Losses are the
DistFlow series losses at the linear model's flows, ``r_pp (P^2 + Q^2)`` per branch phase (self
resistance, |V| = 1 pu): a diagonal quadratic term. Every term belongs to the area owning its node, PV
unit or the to-bus of its branch, so the areas' objectives add up to the whole feeder's.

``band = "soft"`` turns the band into an exact penalty: per own node a variable ``u`` inside
[v_min^2, v_max^2] and ``w = u + s_up - s_dn`` (s >= 0) at ``weights.band_violation`` per pu^2 of w,
so the OPF stays feasible when the hard band is not and keeps the band whenever it can: the penalty
exceeds the hard band's multipliers (at most 5.1 per pu^2 on the IEEE 123 day's noon and evening peak
under ``band``), which is what makes the L1 penalty exact.

This module is on the agent's import path: numpy only.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

OBJECTIVES = ("voltage", "band", "weighted")
BANDS = ("hard", "soft")


@dataclass(frozen=True)
class ObjectiveWeights:
    """The weights of ``band`` and ``weighted`` (``[opf.weights]``); units as docs/config.md gives them."""

    voltage: float = 1.0  # per pu^2 of (w - 1)^2 per node ("weighted" only)
    curtailment: float = 1.0  # per kWh of PV energy available and not produced
    reactive: float = 0.01  # per kvarh of |q| produced or absorbed (inverter duty)
    losses: float = 0.1  # per kWh of series losses (r_pp (P^2 + Q^2))
    band_violation: float = 100.0  # per pu^2 of w outside [v_min^2, v_max^2] per node ("soft" band)


@dataclass(frozen=True)
class Objective:
    """One OPF objective: its name, how the band holds, and the weights."""

    name: str = "voltage"
    band: str = "hard"
    weights: ObjectiveWeights = field(default_factory=ObjectiveWeights)
    #: the QP keeps |V| this far inside [v_min, v_max] (pu; room for the linear model's error against AC); the
    #: band the results count (AC check, ``band_violation_pu``) stays [v_min, v_max]
    margin_pu: float = 0.0

    def __post_init__(self) -> None:
        if self.name not in OBJECTIVES:
            raise ValueError(f"objective {self.name!r}: must be one of {', '.join(OBJECTIVES)}")
        if self.band not in BANDS:
            raise ValueError(f"band {self.band!r}: must be one of {', '.join(BANDS)}")
        for key, value in asdict(self.weights).items():
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"weights.{key} {value!r}: must be finite and >= 0")
        if not (np.isfinite(self.margin_pu) and 0.0 <= self.margin_pu < 0.1):
            raise ValueError(f"band_margin_pu {self.margin_pu!r}: must be in [0, 0.1)")

    @property
    def is_paper(self) -> bool:
        """The paper's problem exactly: sum (w - 1)^2 inside a hard band (today's QP, no extra variables)."""
        return self.name == "voltage" and self.band == "hard" and self.margin_pu == 0.0

    @property
    def soft(self) -> bool:
        return self.band == "soft"

    @property
    def has_costs(self) -> bool:
        """Curtailment, reactive power and losses are terms (and the QP has their extra variables)."""
        return self.name != "voltage"

    @property
    def voltage_weight(self) -> float:
        return {"voltage": 1.0, "band": 0.0}.get(self.name, self.weights.voltage)

    def as_wire(self) -> dict[str, Any]:
        """The payload's ``objective`` map (docs/protocol.md)."""
        return {"name": self.name, "band": self.band, "weights": asdict(self.weights), "margin_pu": self.margin_pu}

    @classmethod
    def from_wire(cls, body: Mapping[str, Any] | None) -> Objective:
        """The objective of a payload's ``objective`` map (absent: the paper's); ValueError if malformed."""
        if body is None:
            return cls()
        try:
            weights = ObjectiveWeights(**{str(k): float(v) for k, v in dict(body.get("weights", {})).items()})
            return cls(str(body["name"]), str(body.get("band", "hard")), weights, float(body.get("margin_pu", 0.0)))
        except (KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"objective field {exc} is missing or malformed") from None


PAPER = Objective()


def branch_resistance_pu(model: Any) -> np.ndarray:
    """The self resistance r_pp (pu of the to-bus) of every flow (branch, phase) of the model, in flow order."""
    from extods.feeder.model import PHASE_INDEX
    from extods.model.lindist.terms import impedance_pu

    by_name = {b.name: b for b in model.feeder.branches}
    diag: dict[str, np.ndarray] = {}
    out = np.zeros(len(model.flows))
    for i, (name, phase) in enumerate(model.flows):
        if name not in diag:
            diag[name] = np.real(np.diag(impedance_pu(model.feeder, by_name[name])))
        out[i] = max(float(diag[name][PHASE_INDEX[phase]]), 0.0)
    return out


def owned_flows(model: Any) -> np.ndarray:
    """Which flows' losses the model counts: those whose branch ends at a bus it owns (one area per tie)."""
    owned = {bus for bus, _ in model.objective_nodes}
    to_bus = {b.name: b.to_bus for b in model.feeder.branches}
    return np.array([to_bus[name] in owned for name, _ in model.flows], dtype=bool)


@dataclass(frozen=True)
class TermValues:
    """The objective's terms at a model state, per element (the QP's value at its optimum, term by term)."""

    voltage: np.ndarray  # per own node: voltage_weight (w - 1)^2
    band: np.ndarray  # per own node: band_violation x (distance of w from the band, pu^2)
    pv: np.ndarray  # per PV phase: curtailment + reactive cost
    losses: np.ndarray  # per flow: the loss cost (0 for flows the model does not own)
    band_excess_pu: np.ndarray  # per own node: how far |V| is outside [v_min, v_max] (pu, 0 inside)

    @property
    def total(self) -> float:
        return float(self.voltage.sum() + self.band.sum() + self.pv.sum() + self.losses.sum())


def term_values(model: Any, x: np.ndarray, objective: Objective, v_min_pu: float, v_max_pu: float,
                p_avail_pu: np.ndarray | None = None) -> TermValues:
    """The objective's terms at ``x`` (the model's variables, e.g. a power flow's state at fixed setpoints)
    with the PV availability ``p_avail_pu`` (default: the model's)."""
    own = np.array([model.w_index(n) for n in model.objective_nodes], dtype=int)
    w = x[own]
    voltage = objective.voltage_weight * (w - 1.0) ** 2
    lo, hi = v_min_pu + objective.margin_pu, v_max_pu - objective.margin_pu  # the band the QP keeps
    excess_w = np.maximum(w - hi**2, 0.0) + np.maximum(lo**2 - w, 0.0)
    band = objective.weights.band_violation * excess_w if objective.soft else np.zeros(len(own))
    v = np.sqrt(np.maximum(w, 0.0))
    band_excess = np.maximum(v - v_max_pu, 0.0) + np.maximum(v_min_pu - v, 0.0)
    pv = np.zeros(model.n_pv)
    losses = np.zeros(model.n_flows)
    if objective.has_costs:
        s_mva = model.feeder.s_base_mva
        avail = np.array([ph.p_avail_pu for ph in model.pv_phases]) if p_avail_pu is None else np.asarray(p_avail_pu)
        p, q = x[model.pv_p_slice], x[model.pv_q_slice]
        pv = s_mva * (objective.weights.curtailment * np.maximum(avail - p, 0.0)
                      + objective.weights.reactive * np.abs(q))
        n0 = model.n_nodes
        flow_p, flow_q = x[n0:n0 + model.n_flows], x[n0 + model.n_flows:n0 + 2 * model.n_flows]
        r = branch_resistance_pu(model) * owned_flows(model)
        losses = s_mva * objective.weights.losses * r * (flow_p**2 + flow_q**2)
    return TermValues(voltage, band, pv, losses, band_excess)


def objective_by_bus(model: Any, values: TermValues) -> dict[str, float]:
    """Each term added to the bus it belongs to (own node's bus, PV unit's bus, branch's to-bus)."""
    out: dict[str, float] = {}
    for i, (bus, _ph) in enumerate(model.objective_nodes):
        out[bus] = out.get(bus, 0.0) + float(values.voltage[i] + values.band[i])
    for i, ph in enumerate(model.pv_phases):
        out[ph.bus] = out.get(ph.bus, 0.0) + float(values.pv[i])
    to_bus = {b.name: b.to_bus for b in model.feeder.branches}
    for i, (name, _ph) in enumerate(model.flows):
        if values.losses[i]:
            bus = to_bus[name]
            out[bus] = out.get(bus, 0.0) + float(values.losses[i])
    return out


def objective_by_area(model: Any, x: np.ndarray, area_of: Mapping[str, int], areas: Any, objective: Objective,
                      v_min_pu: float, v_max_pu: float, p_avail_pu: np.ndarray | None = None) -> dict[int, float]:
    """The objective of a whole-feeder state ``x`` split by area (``area_of``: bus -> area), as the areas' QPs
    count it: what the coordinator recomputes at the final setpoints. The paper's objective adds (w - 1)^2
    node by node, as it always did (the same numbers to the last bit)."""
    out = {a: 0.0 for a in areas}
    if objective.is_paper:
        w = x[: model.n_nodes]
        for i, (bus, _phase) in enumerate(model.nodes):
            out[area_of[bus]] += float((w[i] - 1.0) ** 2)
        return out
    values = term_values(model, x, objective, v_min_pu, v_max_pu, p_avail_pu)
    for bus, value in objective_by_bus(model, values).items():
        out[area_of[bus]] += value
    return out
