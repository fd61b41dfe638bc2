"""The layout of a LinDist3Flow model: which nodes, flows and PV phases it holds, and where each sits in x.

    x = [ w (one per node) | P (one per branch phase) | Q (same) | p_pv (one per PV phase) | q_pv ]

``layout_of`` decides the sets (an area's own buses, its ghost buses, the drop and flow branches);
``LinDistModel`` is the built model with its index maps.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from extods.feeder.model import Branch, Feeder
from extods.model.lindist.terms import Node
from extods.model.lindist.validity import check_w_nonnegative


@dataclass(frozen=True)
class PVPhase:
    """One phase of a PV unit: its rating and available power split evenly over the unit's phases."""

    pv: str
    bus: str
    phase: str
    s_rated_pu: float
    p_avail_pu: float


@dataclass
class LinDistModel:
    """Sparse LinDist3Flow equalities A x = b over a set of buses, with the index maps to read x."""

    feeder: Feeder
    nodes: list[Node]
    flows: list[tuple[str, str]]  # (branch name, phase)
    pv_phases: list[PVPhase]
    objective_nodes: list[Node]  # the nodes this model owns: they count in the objective and the bounds
    a_eq: sp.csr_matrix
    b_eq: np.ndarray
    node_index: dict[Node, int] = field(default_factory=dict)
    flow_index: dict[tuple[str, str], int] = field(default_factory=dict)
    #: rows of the P and Q balance at the to-end of each (branch, phase), and of its voltage drop
    balance_rows: dict[tuple[str, str], tuple[int, int]] = field(default_factory=dict)
    drop_rows: dict[tuple[str, str], int] = field(default_factory=dict)
    #: the last rows of a_eq: the two legs of a PV unit across a split-phase secondary carry equal power
    #: (one 240 V inverter); a power flow with the PV outputs given leaves them out
    n_pv_link_rows: int = 0
    #: rows that relate voltages only to voltages and flows (the drops and the source's fixed voltage): the
    #: rows an AC offset of w shifts (see w_offset_rhs)
    offset_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    #: the AC offset (pu^2 per node) b_eq already holds, if the model was built with one
    w_offset: dict[Node, float] | None = None

    @property
    def n_flow_rows(self) -> int:
        """The rows of the power flow proper (a_eq without the PV link rows)."""
        return self.a_eq.shape[0] - self.n_pv_link_rows

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_flows(self) -> int:
        return len(self.flows)

    @property
    def n_pv(self) -> int:
        return len(self.pv_phases)

    @property
    def n_vars(self) -> int:
        return self.n_nodes + 2 * self.n_flows + 2 * self.n_pv

    def w_index(self, node: Node) -> int:
        return self.node_index[node]

    def p_index(self, branch: str, phase: str) -> int:
        return self.n_nodes + self.flow_index[(branch, phase)]

    def q_index(self, branch: str, phase: str) -> int:
        return self.n_nodes + self.n_flows + self.flow_index[(branch, phase)]

    def quantity_index(self, quantity: str, branch: str, bus: str, phase: str) -> int:
        """Position of a consensus quantity (``w`` at the bus, ``P`` or ``Q`` on the branch) in ``x``."""
        if quantity == "w":
            return self.w_index((bus, phase))
        if quantity == "P":
            return self.p_index(branch, phase)
        return self.q_index(branch, phase)

    @property
    def pv_p_slice(self) -> slice:
        start = self.n_nodes + 2 * self.n_flows
        return slice(start, start + self.n_pv)

    @property
    def pv_q_slice(self) -> slice:
        start = self.n_nodes + 2 * self.n_flows + self.n_pv
        return slice(start, start + self.n_pv)

    def voltages_pu(self, x: np.ndarray) -> dict[Node, float]:
        """|V| per node from a solution vector; a negative w (no voltage the model can stand for) is refused
        with ``ModelRangeError``, never clipped."""
        w = x[: self.n_nodes]
        check_w_nonnegative(self, w)
        return {node: float(np.sqrt(w[i])) for i, node in enumerate(self.nodes)}


def pv_phases_of(feeder: Feeder, buses: set[str]) -> list[PVPhase]:
    """The model's PV phases, in ``Feeder.pv_phase_order`` (the order a configuration pins)."""
    s_base_kw = feeder.s_base_mva * 1000.0
    by_name = {pv.name: pv for pv in feeder.pvs}
    out = []
    for name, phase in feeder.pv_phase_order(buses):
        pv = by_name[name]
        n = len(pv.phases)
        out.append(PVPhase(pv.name, pv.bus, phase, pv.kva_rating / n / s_base_kw, pv.kw_available / n / s_base_kw))
    return out


@dataclass(frozen=True)
class Layout:
    """What a model holds and where: nodes, flows and PV phases with their column offsets in x."""

    owned: frozenset[str]  # the buses the model owns (objective, bounds, balances)
    by_name: dict[str, Branch]  # every closed branch of the feeder
    nodes: list[Node]
    node_index: dict[Node, int]
    drop_branches: list[Branch]  # both ends modelled, from-end owned
    flow_branches: list[Branch]  # the drop branches plus the root tie (its flow is the root's balance)
    flows: list[tuple[str, str]]
    flow_index: dict[tuple[str, str], int]
    pv_phases: list[PVPhase]

    @property
    def p_off(self) -> int:
        return len(self.nodes)

    @property
    def q_off(self) -> int:
        return len(self.nodes) + len(self.flows)

    @property
    def pvp_off(self) -> int:
        return len(self.nodes) + 2 * len(self.flows)

    @property
    def pvq_off(self) -> int:
        return len(self.nodes) + 2 * len(self.flows) + len(self.pv_phases)

    @property
    def n_vars(self) -> int:
        return len(self.nodes) + 2 * len(self.flows) + 2 * len(self.pv_phases)


def layout_of(
    feeder: Feeder, buses: Iterable[str] | None, ghost_ties: Sequence[str], root_tie: str | None
) -> Layout:
    """The layout over ``buses`` (default: the whole feeder); see ``build_model`` for the ties."""
    active = [b for b in feeder.branches if b.closed]
    by_name = {b.name: b for b in active}
    owned = set(buses) if buses is not None else {b.name for b in feeder.buses}
    for name in (*ghost_ties, *(() if root_tie is None else (root_tie,))):
        if name not in by_name:
            raise ValueError(f"tie {name!r} is not a closed branch of feeder {feeder.name!r}")
    ghosts = {by_name[t].to_bus for t in ghost_ties}
    bus_order = [b for b in feeder.buses if b.name in owned or b.name in ghosts]
    # a phase that no closed branch brings to its bus (only an open switch ends there) is dead: no node
    fed = {(b.to_bus, p) for b in active for p in b.phases}
    fed |= {(feeder.source.bus, p) for p in feeder.bus(feeder.source.bus).phases}
    nodes: list[Node] = [(b.name, p) for b in bus_order for p in b.phases if (b.name, p) in fed]
    drop_branches = [b for b in active if b.from_bus in owned and (b.to_bus in owned or b.name in ghost_ties)]
    flow_branches = list(drop_branches)
    if root_tie is not None:
        flow_branches.append(by_name[root_tie])
    flows = [(b.name, p) for b in flow_branches for p in b.phases]
    return Layout(
        owned=frozenset(owned),
        by_name=by_name,
        nodes=nodes,
        node_index={n: i for i, n in enumerate(nodes)},
        drop_branches=drop_branches,
        flow_branches=flow_branches,
        flows=flows,
        flow_index={f: i for i, f in enumerate(flows)},
        pv_phases=pv_phases_of(feeder, owned),
    )


#: (pv, phase) -> (p_kw, q_kvar): fixed PV outputs of a power flow
PVOutput = Mapping[tuple[str, str], tuple[float, float]]


def pv_vector(model: LinDistModel, pv_output: PVOutput | None, *, use_pv: bool) -> np.ndarray:
    """An x with only its PV entries set: ``pv_output`` (kW, kvar), or without it every unit at its available
    power and unity power factor; ``use_pv=False``: every unit off."""
    s_base_kw = model.feeder.s_base_mva * 1000.0
    x = np.zeros(model.n_vars)
    for i, ph in enumerate(model.pv_phases):
        if not use_pv:
            p, q = 0.0, 0.0
        elif pv_output is None:
            p, q = ph.p_avail_pu, 0.0
        else:
            p_kw, q_kvar = pv_output.get((ph.pv, ph.phase), (0.0, 0.0))
            p, q = p_kw / s_base_kw, q_kvar / s_base_kw
        x[model.pv_p_slice.start + i] = p
        x[model.pv_q_slice.start + i] = q
    return x
