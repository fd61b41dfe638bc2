"""LinDist3Flow: the linearised unbalanced branch flow model as sparse linear equalities.

One builder serves the whole feeder (centralized OPF, power flow) and a single area of a partition
(the ADMM subproblem). The variable vector is laid out as

    x = [ w (one per node) | P (one per branch phase) | Q (same) | p_pv (one per PV phase) | q_pv ]

with w = |V|^2 in pu^2, flows the sending-end active/reactive power per phase in pu of the feeder's
S base, and PV outputs in the same unit (positive = injection). See docs/model.md for the equations
and the sign conventions, which the OpenDSS comparison in the tests pins down.

An area (DESIGN.md section 2) holds its own buses; for a tie i->j leaving the area it also models
bus j as a *ghost* (its voltage by the drop over the tie, the tie flow free: the flow into the
neighbour acts as a load), and for the tie arriving at its root it models the tie flow as the
balance at the root, with the root voltage free. Both end areas of a tie therefore hold w_j, P_ij
and Q_ij: the consensus variables.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from extods.feeder.model import PHASE_INDEX, PHASES, Branch, Feeder

SQRT3 = float(np.sqrt(3.0))
_A = np.exp(2j * np.pi / 3)
#: phase-shift operator of DESIGN.md section 2, rows and columns in phase order a, b, c
GAMMA = np.array([[1, _A, _A**2], [_A**2, 1, _A], [_A, _A**2, 1]])
#: a delta leg x-y draws S/sqrt3 at -30 degrees on x and at +30 degrees on y (balanced voltages)
_DELTA_FROM = np.exp(-1j * np.pi / 6) / SQRT3
_DELTA_TO = np.exp(1j * np.pi / 6) / SQRT3

Node = tuple[str, str]  # (bus, phase)


def impedance_pu(feeder: Feeder, branch: Branch) -> np.ndarray:
    """The branch's 3x3 complex series impedance in pu of the to-bus base (per-phase power base S)."""
    base_kv_ln = feeder.bus(branch.to_bus).base_kv / SQRT3
    z_base_ohm = base_kv_ln**2 / feeder.s_base_mva
    return (np.asarray(branch.r_ohm) + 1j * np.asarray(branch.x_ohm)) / z_base_ohm


def drop_matrices(z_pu: np.ndarray, phases: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """M_P, M_Q of w_j = w_i - M_P P - M_Q Q restricted to ``phases``."""
    idx = [PHASE_INDEX[p] for p in phases]
    prod = (GAMMA * np.conj(z_pu))[np.ix_(idx, idx)]
    return 2.0 * prod.real, -2.0 * prod.imag


def nodal_load_pu(feeder: Feeder) -> dict[Node, complex]:
    """Net constant load per node in pu (delta legs allocated to their two phases, see docs/model.md)."""
    s_base_kw = feeder.s_base_mva * 1000.0
    out: dict[Node, complex] = {}
    for load in feeder.loads:
        for leg, kw, kvar in zip(load.legs(), load.kw, load.kvar, strict=True):
            s = complex(kw, kvar) / s_base_kw
            shares = [(leg[0], s)] if len(leg) == 1 else [(leg[0], s * _DELTA_FROM), (leg[1], s * _DELTA_TO)]
            for phase, part in shares:
                key = (load.bus, phase)
                out[key] = out.get(key, 0j) + part
    return out


def capacitor_pu(feeder: Feeder) -> dict[Node, float]:
    """Capacitor reactive injection per node at 1.0 pu (it scales with w: constant impedance)."""
    out: dict[Node, float] = {}
    for cap in feeder.capacitors:
        for phase, kvar in zip(cap.phases, cap.kvar, strict=True):
            key = (cap.bus, phase)
            out[key] = out.get(key, 0.0) + kvar / (feeder.s_base_mva * 1000.0)
    return out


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

    @property
    def pv_p_slice(self) -> slice:
        start = self.n_nodes + 2 * self.n_flows
        return slice(start, start + self.n_pv)

    @property
    def pv_q_slice(self) -> slice:
        start = self.n_nodes + 2 * self.n_flows + self.n_pv
        return slice(start, start + self.n_pv)

    def voltages_pu(self, x: np.ndarray) -> dict[Node, float]:
        """|V| per node from a solution vector."""
        w = np.maximum(x[: self.n_nodes], 0.0)
        return {node: float(np.sqrt(w[i])) for i, node in enumerate(self.nodes)}


def _pv_phases(feeder: Feeder, buses: set[str]) -> list[PVPhase]:
    """The model's PV phases, in ``Feeder.pv_phase_order`` (the order a configuration pins)."""
    s_base_kw = feeder.s_base_mva * 1000.0
    by_name = {pv.name: pv for pv in feeder.pvs}
    out = []
    for name, phase in feeder.pv_phase_order(buses):
        pv = by_name[name]
        n = len(pv.phases)
        out.append(PVPhase(pv.name, pv.bus, phase, pv.kva_rating / n / s_base_kw, pv.kw_available / n / s_base_kw))
    return out


def build_model(
    feeder: Feeder,
    *,
    buses: Iterable[str] | None = None,
    ghost_ties: Sequence[str] = (),
    root_tie: str | None = None,
) -> LinDistModel:
    """LinDist3Flow over ``buses`` (default: the whole feeder, rooted at the source with w fixed).

    ``ghost_ties`` names the branches leaving the set towards buses modelled as ghosts;
    ``root_tie`` the branch arriving at the set's root from outside (its flow is kept as the root's
    balance and the root voltage is left free). A set that holds the source fixes w at the source.
    """
    active = [b for b in feeder.branches if b.closed]
    by_name = {b.name: b for b in active}
    owned = set(buses) if buses is not None else {b.name for b in feeder.buses}
    for name in (*ghost_ties, *(() if root_tie is None else (root_tie,))):
        if name not in by_name:
            raise ValueError(f"tie {name!r} is not a closed branch of feeder {feeder.name!r}")
    ghosts = {by_name[t].to_bus for t in ghost_ties}

    bus_order = [b for b in feeder.buses if b.name in owned or b.name in ghosts]
    nodes: list[Node] = [(b.name, p) for b in bus_order for p in b.phases]
    node_index = {n: i for i, n in enumerate(nodes)}

    # branches with a voltage drop: both ends modelled, from-end owned; plus the root tie's balance
    drop_branches = [b for b in active if b.from_bus in owned and (b.to_bus in owned or b.name in ghost_ties)]
    flow_branches = list(drop_branches)
    if root_tie is not None:
        flow_branches.append(by_name[root_tie])
    flows = [(b.name, p) for b in flow_branches for p in b.phases]
    flow_index = {f: i for i, f in enumerate(flows)}
    pv_phases = _pv_phases(feeder, owned)

    n_nodes, n_flows, n_pv = len(nodes), len(flows), len(pv_phases)
    p_off, q_off = n_nodes, n_nodes + n_flows
    pvp_off, pvq_off = n_nodes + 2 * n_flows, n_nodes + 2 * n_flows + n_pv

    rows: list[int] = []
    cols: list[int] = []
    vals: list[float] = []
    rhs: list[float] = []

    def add_row(entries: Iterable[tuple[int, float]], b: float) -> None:
        r = len(rhs)
        for c, v in entries:
            if v != 0.0:
                rows.append(r)
                cols.append(c)
                vals.append(v)
        rhs.append(b)

    # power balance at the to-bus of every flow branch whose to-bus is owned (ghost buses have none)
    children: dict[str, list[Branch]] = {}
    for b in drop_branches:
        children.setdefault(b.from_bus, []).append(b)
    load = nodal_load_pu(feeder)
    cap = capacitor_pu(feeder)
    pv_at: dict[Node, list[int]] = {}
    for i, ph in enumerate(pv_phases):
        pv_at.setdefault((ph.bus, ph.phase), []).append(i)

    for br in flow_branches:
        if br.to_bus not in owned:
            continue
        for phase in br.phases:
            node = (br.to_bus, phase)
            s = load.get(node, 0j)
            for part, off, pv_off, s_load in ((0, p_off, pvp_off, s.real), (1, q_off, pvq_off, s.imag)):
                entries = [(off + flow_index[(br.name, phase)], 1.0)]
                for child in children.get(br.to_bus, []):
                    if phase in child.phases:
                        entries.append((off + flow_index[(child.name, phase)], -1.0))
                entries += [(pv_off + i, 1.0) for i in pv_at.get(node, [])]
                if part == 1 and node in cap:
                    entries.append((node_index[node], cap[node]))
                add_row(entries, s_load)

    # voltage drop over every branch with both ends modelled
    for br in drop_branches:
        z = impedance_pu(feeder, br)
        if br.kind == "switch":
            z = np.zeros_like(z)
        m_p, m_q = drop_matrices(z, br.phases)
        for a, phase in enumerate(br.phases):
            ratio_sq = (br.taps or {}).get(phase, 1.0) ** 2  # regulators, and transformers off their nominal tap
            entries = [(node_index[(br.to_bus, phase)], 1.0), (node_index[(br.from_bus, phase)], -ratio_sq)]
            for c, other in enumerate(br.phases):
                entries.append((p_off + flow_index[(br.name, other)], m_p[a, c]))
                entries.append((q_off + flow_index[(br.name, other)], m_q[a, c]))
            add_row(entries, 0.0)

    # the source fixes its voltage when this model holds it
    src = feeder.source.bus
    if src in owned:
        for phase in feeder.bus(src).phases:
            add_row([(node_index[(src, phase)], 1.0)], feeder.source.v_pu**2)

    n_vars = n_nodes + 2 * n_flows + 2 * n_pv
    a_eq = sp.csr_matrix((vals, (rows, cols)), shape=(len(rhs), n_vars))
    objective_nodes = [n for n in nodes if n[0] in owned]
    return LinDistModel(
        feeder=feeder,
        nodes=nodes,
        flows=flows,
        pv_phases=pv_phases,
        objective_nodes=objective_nodes,
        a_eq=a_eq,
        b_eq=np.asarray(rhs, dtype=float),
        node_index=node_index,
        flow_index=flow_index,
    )


def powerflow_state(
    feeder: Feeder,
    pv_output: Mapping[tuple[str, str], tuple[float, float]] | None = None,
    *,
    use_pv: bool = True,
) -> tuple[LinDistModel, np.ndarray]:
    """The whole-feeder model and its solution vector with PV outputs fixed.

    ``pv_output[(pv, phase)] = (p_kw, q_kvar)``; without it every PV runs at its available power,
    unity power factor (``use_pv=False``: all PV off). Fixing the PV outputs makes the system square.
    """
    model = build_model(feeder)
    s_base_kw = feeder.s_base_mva * 1000.0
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
    n_state = model.n_nodes + 2 * model.n_flows
    a = model.a_eq.tocsc()
    a_state = a[:, :n_state]
    if a_state.shape[0] != a_state.shape[1]:
        raise ValueError(
            f"feeder {feeder.name!r}: power flow system is {a_state.shape[0]}x{a_state.shape[1]};"
            " is every bus reachable from the source through closed branches?"
        )
    x[:n_state] = spla.spsolve(a_state, model.b_eq - a[:, n_state:] @ x[n_state:])
    return model, x


def solve_powerflow(
    feeder: Feeder,
    pv_output: Mapping[tuple[str, str], tuple[float, float]] | None = None,
    *,
    use_pv: bool = True,
) -> dict[Node, float]:
    """LinDist3Flow node voltage magnitudes in pu with PV outputs fixed (see ``powerflow_state``)."""
    model, x = powerflow_state(feeder, pv_output, use_pv=use_pv)
    return model.voltages_pu(x)


__all__ = [
    "GAMMA",
    "PHASES",
    "LinDistModel",
    "Node",
    "PVPhase",
    "build_model",
    "capacitor_pu",
    "drop_matrices",
    "impedance_pu",
    "nodal_load_pu",
    "powerflow_state",
    "solve_powerflow",
]
