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

import cmath
import hashlib
import itertools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from extods.feeder.model import PHASE_INDEX, PHASES, Branch, Feeder
from extods.feeder.phasing import is_floating, nominal_angles

SQRT3 = float(np.sqrt(3.0))
_A = np.exp(2j * np.pi / 3)
#: phase-shift operator of DESIGN.md section 2, rows and columns in phase order a, b, c
GAMMA = np.array([[1, _A, _A**2], [_A**2, 1, _A], [_A, _A**2, 1]])

Node = tuple[str, str]  # (bus, phase)
#: per (branch, phase): the series loss (pu, complex) and |dV|^2 of the base case (see loss_terms)
LossTerms = dict[tuple[str, str], tuple[complex, float]]


def impedance_pu(feeder: Feeder, branch: Branch) -> np.ndarray:
    """The branch's 3x3 complex series impedance in pu of the to-bus base (per-phase power base S)."""
    base_kv_ln = feeder.bus(branch.to_bus).base_kv / SQRT3
    z_base_ohm = base_kv_ln**2 / feeder.s_base_mva
    return (np.array(branch.r_ohm, dtype=float) + 1j * np.array(branch.x_ohm, dtype=float)) / z_base_ohm


def drop_matrices(
    z_pu: np.ndarray, phases: Sequence[str], angles_rad: Sequence[float] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """M_P, M_Q of w_j = w_i - M_P P - M_Q Q restricted to ``phases``.

    ``angles_rad`` are the nominal angles of those phases at the to bus (default 0, -120, +120 degrees):
    Gamma[s, t] = exp(j (theta_s - theta_t)), so a split-phase secondary (legs 180 degrees apart) gets its
    own operator.
    """
    idx = [PHASE_INDEX[p] for p in phases]
    # plain fancy indexing rather than np.ix_: this runs once per branch (5000 times on IEEE 9500)
    if angles_rad is None:
        gamma = GAMMA[idx][:, idx]
    else:
        e = np.exp(1j * np.asarray(angles_rad, dtype=float))
        gamma = np.outer(e, np.conj(e))
    prod = gamma * np.conj(z_pu[idx][:, idx])
    return 2.0 * prod.real, -2.0 * prod.imag


def nominal_phasors(feeder: Feeder) -> tuple[dict[Node, complex], dict[str, complex]]:
    """Nominal phasor of every node, and the neutral shift V0 (pu) of each floating transformer's island.

    Without a zero-sequence path, the phase-to-ground voltages of the system behind a delta or ungrounded
    secondary (its *island*: the buses reached over lines and switches) are set by its shunts to ground:
    no net current flows to ground, ``1' Y_g (e + V0 1) = 0``, so ``V0 = -1' Y_g e / 1' Y_g 1`` with ``e``
    the zero-sequence-free phasors and ``Y_g`` the island's line charging (half at each end), wye
    capacitors, wye loads and shunt reactors (as their impedance at nominal voltage), and the
    transformer's anti-float shunt (``ppm_antifloat``). Unequal line capacitances shift the
    neutral by several percent (docs/model.md). An island without shunts keeps V0 = 0.
    """
    angles = nominal_angles(feeder)
    phasor = {node: cmath.exp(1j * a) for node, a in angles.items()}
    shifts: dict[str, complex] = {}
    floating = [b for b in feeder.branches if b.closed and is_floating(b)]
    if not floating:
        return phasor, shifts
    links: dict[str, list[Branch]] = {}
    for b in feeder.branches:
        if b.closed and b.kind in ("line", "switch"):
            links.setdefault(b.from_bus, []).append(b)
            links.setdefault(b.to_bus, []).append(b)
    s_base_kw = feeder.s_base_mva * 1000.0
    for br in floating:
        island = {br.to_bus}
        stack = [br.to_bus]
        lines: list[Branch] = []
        while stack:
            bus = stack.pop()
            for ln in links.get(bus, []):
                other = ln.to_bus if ln.from_bus == bus else ln.from_bus
                if other not in island:
                    island.add(other)
                    stack.append(other)
                    lines.append(ln)
        num, den = 0j, 0j  # 1' Y_g e and 1' Y_g 1 over the island, pu
        for ln in lines:
            if ln.b_us is None:
                continue
            idx = [PHASE_INDEX[p] for p in ln.phases]
            for bus in (ln.from_bus, ln.to_bus):
                z_base = (feeder.bus(bus).base_kv / SQRT3) ** 2 / feeder.s_base_mva
                y = 0.5j * np.asarray(ln.b_us)[np.ix_(idx, idx)] * 1e-6 * z_base
                e = np.array([phasor[(bus, p)] for p in ln.phases])
                num += complex(y.sum(axis=0) @ e)
                den += complex(y.sum())
        for cap in feeder.capacitors:
            if cap.bus in island:
                for p, q in zip(cap.phases, cap.kvar, strict=True):
                    num += 1j * q / s_base_kw * phasor[(cap.bus, p)]
                    den += 1j * q / s_base_kw
        for load in feeder.loads:
            if load.bus in island and load.connection == "wye":
                for p, kw, kvar in zip(load.phases, load.kw, load.kvar, strict=True):
                    y = complex(kw, -kvar) / s_base_kw
                    num += y * phasor[(load.bus, p)]
                    den += y
        for reactor in feeder.reactors:  # wye, grounded (a transformer's magnetising branch among them)
            if reactor.bus in island:
                for p, kw, kvar in zip(reactor.phases, reactor.kw, reactor.kvar, strict=True):
                    y = complex(kw, -kvar) / s_base_kw
                    num += y * phasor[(reactor.bus, p)]
                    den += y
        # the transformer's own anti-float shunt: -j ppm 1e-6 kVA / kV^2 siemens over its to-side terminals,
        # equal on each (it adds to the denominator only); on a short island it is the main ground reference
        z_base = (feeder.bus(br.to_bus).base_kv / SQRT3) ** 2 / feeder.s_base_mva
        for unit in (br.transformer.units or []) if br.transformer else []:
            for w in unit.windings:
                if w.end == "to":
                    den += -1j * unit.ppm_antifloat * 1e-9 * w.kva / w.kv**2 * z_base  # kVA / kV^2 is mS
        if abs(den) < 1e-15:
            continue
        v0 = -num / den
        shifts[br.name] = v0
        for b in feeder.buses:
            if b.name in island:
                for p in b.phases:
                    phasor[(b.name, p)] += v0
    return phasor, shifts


def mutual_matrices(
    feeder: Feeder, br: Branch, twin: Branch, angles: Mapping[Node, float]
) -> tuple[np.ndarray, np.ndarray]:
    """M_P, M_Q of the drop that ``twin``'s flow causes on ``br`` (a three-winding transformer's shared impedance).

    In pu: volts of br's to bus per ampere of twin's, ``Z_ohm S_base / (V_base,br V_base,twin)``, and
    Gamma[s, t] = exp(j (theta_s - theta_t)) across the two buses.
    """
    z = mutual_pu(feeder, br, twin)
    e_s = np.exp(1j * np.array([angles[(br.to_bus, p)] for p in br.phases]))
    e_t = np.exp(1j * np.array([angles[(twin.to_bus, p)] for p in twin.phases]))
    prod = np.outer(e_s, np.conj(e_t)) * np.conj(z)
    return 2.0 * prod.real, -2.0 * prod.imag


def mutual_pu(feeder: Feeder, br: Branch, twin: Branch) -> np.ndarray:
    """br's mutual impedance with its twin in pu, rows br's phases, columns twin's."""
    assert br.mutual is not None
    v_br = feeder.bus(br.to_bus).base_kv / SQRT3
    v_tw = feeder.bus(twin.to_bus).base_kv / SQRT3
    z = (np.asarray(br.mutual.r_ohm) + 1j * np.asarray(br.mutual.x_ohm)) * feeder.s_base_mva / (v_br * v_tw)
    return z[np.ix_([PHASE_INDEX[p] for p in br.phases], [PHASE_INDEX[p] for p in twin.phases])]


def coupling_terms(
    br: Branch, phasors: Mapping[Node, complex], v0: complex = 0j
) -> tuple[np.ndarray, np.ndarray]:
    """(alpha, share) of a coupled transformer, rows its to-phases s, columns its from-phases k.

    ``w_s = sum_k alpha[s, k] w_k - drop`` linearises ``|sum_k N'[s, k] V_k|^2`` around the nominal phasors,
    and the to-side power S_s is drawn from the from-side phase k as ``share[s, k] S_s``. ``v0`` is the
    neutral shift of a floating secondary: ``N' = N + 1 g' N`` adds it to every to-phase at nominal voltage
    (``g' U = v0``); the currents, which sum to zero there, still obey ``I_from = N' I_to``. See docs/model.md.
    """
    from_phases = br.phases_from()
    v_from = np.array([phasors[(br.from_bus, k)] for k in from_phases])
    n = np.asarray(br.coupling, dtype=float)
    u = n @ v_from
    n_shifted = n.astype(complex)
    if v0:
        g = v0 * np.conj(u) / float(np.sum(np.abs(u) ** 2))
        n_shifted = n + np.outer(np.ones(len(u)), g @ n)
    u_shifted = n_shifted @ v_from
    alpha = (n_shifted * v_from[None, :] * np.conj(u_shifted)[:, None]).real
    safe_u = np.where(np.abs(u_shifted) > 1e-12, u_shifted, 1.0)
    share = n * v_from[None, :] / safe_u[:, None]
    return alpha, share


#: a load's power at |V|^2 = w as alpha + beta w (pu of its power at nominal voltage): constant power,
#: constant current linearised at w = 1 (sqrt(w) ~ (1 + w) / 2), constant impedance exactly
LOAD_W_SPLIT = {"constant_power": (1.0, 0.0), "constant_current": (0.5, 0.5), "constant_impedance": (0.0, 1.0)}


def nodal_load_terms(
    feeder: Feeder, phasors: Mapping[Node, complex] | None = None
) -> tuple[dict[Node, complex], dict[Node, dict[Node, complex]]]:
    """Loads per node as ``const + sum coef * w_col`` in pu (see docs/model.md).

    Returns (constant part per node, {node: {column node: coefficient of its w}}). A delta leg x-y with
    power S puts ``S V_x / (V_x - V_y)`` on x and ``-S V_y / (V_x - V_y)`` on y at the nominal phasors
    (default: ``nominal_phasors``); its leg voltage in pu is taken as the mean of ``w_x`` and ``w_y``.
    """
    s_base_kw = feeder.s_base_mva * 1000.0
    if phasors is None:
        phasors = nominal_phasors(feeder)[0]
    const: dict[Node, complex] = {}
    lin: dict[Node, dict[Node, complex]] = {}
    for load in feeder.loads:
        alpha, beta = LOAD_W_SPLIT[load.model]
        for leg, kw, kvar in zip(load.legs(), load.kw, load.kvar, strict=True):
            s = complex(kw, kvar) / s_base_kw
            if len(leg) == 1:
                shares = [(leg[0], s)]
            else:
                vx, vy = phasors[(load.bus, leg[0])], phasors[(load.bus, leg[1])]
                sx, sy = vx / (vx - vy), -vy / (vx - vy)
                shares = [(leg[0], s * sx), (leg[1], s * sy)]
            cols = [(load.bus, p) for p in leg]
            for phase, part in shares:
                key = (load.bus, phase)
                if alpha:
                    const[key] = const.get(key, 0j) + alpha * part
                if beta:
                    row = lin.setdefault(key, {})
                    for col in cols:
                        row[col] = row.get(col, 0j) + beta * part / len(cols)
    return const, lin


def nodal_load_pu(feeder: Feeder, phasors: Mapping[Node, complex] | None = None) -> dict[Node, complex]:
    """Net load per node in pu at nominal voltage (delta legs allocated to their two phases)."""
    const, lin = nodal_load_terms(feeder, phasors)
    out = dict(const)
    for node, row in lin.items():
        out[node] = out.get(node, 0j) + sum(row.values())
    return out


def capacitor_pu(feeder: Feeder) -> dict[Node, float]:
    """Capacitor reactive injection per node at 1.0 pu (it scales with w: constant impedance)."""
    out: dict[Node, float] = {}
    for cap in feeder.capacitors:
        for phase, kvar in zip(cap.phases, cap.kvar, strict=True):
            key = (cap.bus, phase)
            out[key] = out.get(key, 0.0) + kvar / (feeder.s_base_mva * 1000.0)
    return out


def line_charging_pu(feeder: Feeder, angles: Mapping[Node, float] | None = None) -> dict[Node, complex]:
    """Power drawn per unit of w by the shunt susceptance of closed branches, half at each end.

    ``S_p = -j w_p sum_k (B_pk / 2) G_pk`` with ``G_pk = exp(j (theta_p - theta_k))`` at the nominal angles:
    the self term is reactive power injected, mutual terms also move a little active power between phases.
    """
    if angles is None:
        angles = nominal_angles(feeder)
    out: dict[Node, complex] = {}
    # plain complex arithmetic: at most 3x3 per branch, where numpy's per-call overhead would dominate
    # (IEEE 9500: 0.4 s with numpy, a tenth of that without)
    for br in feeder.branches:
        if not br.closed or br.b_us is None:
            continue
        idx = [PHASE_INDEX[p] for p in br.phases]
        b_s = [[br.b_us[i][k] * 1e-6 for k in idx] for i in idx]
        for bus in (br.from_bus, br.to_bus):
            e = [cmath.exp(1j * angles[(bus, p)]) for p in br.phases]
            half_z_base_ohm = (feeder.bus(bus).base_kv / SQRT3) ** 2 / feeder.s_base_mva / 2.0
            for i, p in enumerate(br.phases):
                d = sum(b_s[i][k] * half_z_base_ohm * (e[i] * e[k].conjugate()) for k in range(len(idx)))
                out[(bus, p)] = out.get((bus, p), 0j) + -1j * d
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
    losses: LossTerms | str | None = "auto",
    nominal: tuple[Mapping[Node, complex], Mapping[str, complex]] | None = None,
    w_offset: Mapping[Node, float] | None = None,
) -> LinDistModel:
    """LinDist3Flow over ``buses`` (default: the whole feeder, rooted at the source with w fixed).

    ``ghost_ties`` names the branches leaving the set towards buses modelled as ghosts;
    ``root_tie`` the branch arriving at the set's root from outside (its flow is kept as the root's
    balance and the root voltage is left free). A set that holds the source fixes w at the source.
    ``nominal``: (phasors, neutral shifts) as ``nominal_phasors`` of the whole feeder gives them.
    ``losses``: the base-case loss terms to add (``"auto"``: ``loss_terms(feeder)``, which needs the
    whole feeder; None: lossless LinDist3Flow).
    ``w_offset``: the AC offset correction (pu^2 per node, DESIGN "keeping the linear model honest"): the
    model's w at node n becomes ``w_lin(x) + w_offset[n]``. It enters ``b_eq`` only (``w_offset_rhs``), so a
    new period's offset is a data update of the same ``a_eq``; nodes the model lacks are ignored.
    """
    if w_offset:
        model = build_model(feeder, buses=buses, ghost_ties=ghost_ties, root_tie=root_tie, losses=losses,
                            nominal=nominal)
        model.b_eq = model.b_eq + w_offset_rhs(model, w_offset)
        model.w_offset = dict(w_offset)
        return model
    if losses == "auto":
        if buses is None and not ghost_ties and root_tie is None:
            # the whole feeder: its lossless model is the one the loss terms are computed on, so build it once
            key = _feeder_key(feeder)
            cached = _LOSS_CACHE.get(key)
            if cached is not None:
                return build_model(feeder, losses=cached, nominal=nominal)
            if nominal is None:
                nominal = nominal_phasors(feeder)  # once, for the model and the loss evaluator
            model = build_model(feeder, losses=None, nominal=nominal)
            terms = _loss_fixed_point(model, nominal=nominal)
            _store_losses(key, terms)
            _apply_losses(model, terms)
            return model
        losses = loss_terms(feeder)
    losses = losses or {}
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
    # nominal phasors and neutral shifts: the whole feeder's when given (an area's part of the feeder cannot
    # know the angles and floating islands upstream of it), else from this feeder
    phasors, shifts = nominal_phasors(feeder) if nominal is None else nominal
    angles = {node: cmath.phase(v) for node, v in phasors.items()}
    coupled = {b.name: coupling_terms(b, phasors, shifts.get(b.name, 0j))
               for b in flow_branches if b.coupling is not None}
    # what each child branch draws from its from-bus phase k: (flow phase s, complex share of S_s)
    draws: dict[Node, list[tuple[str, str, complex]]] = {}
    for b in drop_branches:
        if b.coupling is None:
            for p in b.phases:
                draws.setdefault((b.from_bus, p), []).append((b.name, p, 1.0 + 0j))
        else:
            share = coupled[b.name][1]
            for c, k in enumerate(b.phases_from()):
                for r, s_ph in enumerate(b.phases):
                    if abs(share[r, c]) > 1e-12:
                        draws.setdefault((b.from_bus, k), []).append((b.name, s_ph, complex(share[r, c])))
    load, load_w = nodal_load_terms(feeder, phasors)
    # power drawn per unit of w: voltage-dependent loads, capacitors (negative), line charging, shunt reactors
    draw_w: dict[Node, dict[Node, complex]] = {node: dict(row) for node, row in load_w.items()}
    for node, q in capacitor_pu(feeder).items():
        row = draw_w.setdefault(node, {})
        row[node] = row.get(node, 0j) - 1j * q
    for node, d in line_charging_pu(feeder, angles).items():
        row = draw_w.setdefault(node, {})
        row[node] = row.get(node, 0j) + d
    for reactor in feeder.reactors:
        for phase, kw, kvar in zip(reactor.phases, reactor.kw, reactor.kvar, strict=True):
            node = (reactor.bus, phase)
            row = draw_w.setdefault(node, {})
            row[node] = row.get(node, 0j) + complex(kw, kvar) / (feeder.s_base_mva * 1000.0)
    balance_rows: dict[tuple[str, str], tuple[int, int]] = {}
    drop_rows: dict[tuple[str, str], int] = {}
    pv_at: dict[Node, list[int]] = {}
    for i, ph in enumerate(pv_phases):
        pv_at.setdefault((ph.bus, ph.phase), []).append(i)

    for br in flow_branches:
        if br.to_bus not in owned:
            continue
        for phase in br.phases:
            node = (br.to_bus, phase)
            s = load.get(node, 0j)
            own = flow_index[(br.name, phase)]
            kids = draws.get(node, [])
            balance_rows[(br.name, phase)] = (len(rhs), len(rhs) + 1)
            loss = losses.get((br.name, phase), (0j, 0.0))[0]
            drawn = draw_w.get(node, {})
            # P_in = p_load + sum Re(share S_child) - p_pv; Q_in = q_load - q_cap w + sum Im(share S_child) - q_pv
            entries = [(p_off + own, 1.0)]
            for name, s_ph, sh in kids:
                f = flow_index[(name, s_ph)]
                entries += [(p_off + f, -sh.real), (q_off + f, sh.imag)]
            entries += [(pvp_off + i, 1.0) for i in pv_at.get(node, [])]
            entries += [(node_index[col], -d.real) for col, d in drawn.items() if col in node_index]
            add_row(entries, s.real + loss.real)
            entries = [(q_off + own, 1.0)]
            for name, s_ph, sh in kids:
                f = flow_index[(name, s_ph)]
                entries += [(p_off + f, -sh.imag), (q_off + f, -sh.real)]
            entries += [(pvq_off + i, 1.0) for i in pv_at.get(node, [])]
            entries += [(node_index[col], -d.imag) for col, d in drawn.items() if col in node_index]
            add_row(entries, s.imag + loss.imag)

    # voltage drop over every branch with both ends modelled
    mut = {b.name: mutual_matrices(feeder, b, by_name[b.mutual.branch], angles)
           for b in drop_branches if b.mutual is not None}
    for br in drop_branches:
        z = impedance_pu(feeder, br)
        if br.kind == "switch":
            z = np.zeros_like(z)
        to_angles = [angles[(br.to_bus, p)] for p in br.phases]
        m_p, m_q = drop_matrices(z, br.phases, to_angles)
        for a, phase in enumerate(br.phases):
            entries = [(node_index[(br.to_bus, phase)], 1.0)]
            if br.coupling is not None:
                alpha = coupled[br.name][0]
                for c, k in enumerate(br.phases_from()):
                    entries.append((node_index[(br.from_bus, k)], -float(alpha[a, c])))
            else:
                ratio_sq = (br.taps or {}).get(phase, 1.0) ** 2  # regulators, and transformers off their nominal tap
                entries.append((node_index[(br.from_bus, phase)], -ratio_sq))
            for c, other in enumerate(br.phases):
                entries.append((p_off + flow_index[(br.name, other)], m_p[a, c]))
                entries.append((q_off + flow_index[(br.name, other)], m_q[a, c]))
            if br.mutual is not None:  # three-winding: the twin branch's flow drops this voltage too
                twin = by_name[br.mutual.branch]
                for c, other in enumerate(twin.phases):
                    entries.append((p_off + flow_index[(twin.name, other)], mut[br.name][0][a, c]))
                    entries.append((q_off + flow_index[(twin.name, other)], mut[br.name][1][a, c]))
            drop_rows[(br.name, phase)] = len(rhs)
            add_row(entries, losses.get((br.name, phase), (0j, 0.0))[1])

    # the source fixes its voltage when this model holds it
    src = feeder.source.bus
    source_rows = []
    if src in owned:
        for phase in feeder.bus(src).phases:
            source_rows.append(len(rhs))
            add_row([(node_index[(src, phase)], 1.0)], feeder.source.v_pu**2)

    # a PV unit across both legs of a split-phase bus is one 240 V inverter: equal power on the two legs
    n_link = 0
    legs: dict[str, list[int]] = {}
    for i, ph in enumerate(pv_phases):
        legs.setdefault(ph.pv, []).append(i)
    for members in legs.values():
        if len(members) == 2:
            x, y = (pv_phases[i] for i in members)
            vx, vy = phasors[(x.bus, x.phase)], phasors[(y.bus, y.phase)]
            if abs(vx + vy) < 1e-6 * abs(vx):
                for off in (pvp_off, pvq_off):
                    add_row([(off + members[0], 1.0), (off + members[1], -1.0)], 0.0)
                    n_link += 1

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
        balance_rows=balance_rows,
        drop_rows=drop_rows,
        n_pv_link_rows=n_link,
        offset_rows=np.array(sorted([*drop_rows.values(), *source_rows]), dtype=int),
    )


def w_offset_rhs(model: LinDistModel, w_offset: Mapping[Node, float]) -> np.ndarray:
    """The change of ``b_eq`` that shifts the model's w by ``w_offset`` (pu^2 per node; others 0).

    Substituting ``w_lin = w - delta`` in a voltage-drop row ``w_j - t^2 w_i + M s = b`` (a coupled
    transformer: ``w_j - sum_k alpha_k w_k``) gives ``b + delta_j - t^2 delta_i``; the source row
    ``w_src = v^2`` gives ``v^2 + delta_src``. The balance rows keep their w terms (voltage-dependent loads
    and capacitors then see the corrected w). So the change is ``A_w delta`` on those rows only.
    """
    delta = np.zeros(model.n_nodes)
    for node, value in w_offset.items():
        i = model.node_index.get(node)
        if i is not None:
            delta[i] = float(value)
    out = np.zeros(len(model.b_eq))
    rows = model.offset_rows
    if len(rows) and delta.any():
        a_w = model.a_eq.tocsr()[rows][:, : model.n_nodes]
        out[rows] = a_w @ delta
    return out


class _LossEvaluator:
    """Series losses ``dV conj(I)`` and ``|dV|^2`` of every (branch, phase) of a whole-feeder model, vectorised.

    ``I_s = conj(S_s / V_s)`` with the sending-end flow S_s of the branch phase (for a coupled transformer:
    on its to side, behind the ideal coupling) and ``V_s`` the sending voltage ahead of the impedance:
    ``|V_s|^2 = t^2 w_from`` (``sum_k alpha[s, k] w_k`` for a coupled transformer) at the nominal angle of
    the to-end node; ``dV = Z I`` with Z in pu of the to-bus base (switches: zero).
    """

    def __init__(
        self, model: LinDistModel, nominal: tuple[Mapping[Node, complex], Mapping[str, complex]] | None = None
    ) -> None:
        feeder = model.feeder
        by_name = {b.name: b for b in feeder.branches}
        phasors, shifts = nominal_phasors(feeder) if nominal is None else nominal
        angles = {node: cmath.phase(v) for node, v in phasors.items()}
        n = model.n_flows
        self.angle = np.empty(n, dtype=complex)
        s_rows: list[int] = []
        s_cols: list[int] = []
        s_vals: list[float] = []
        coupled: dict[str, np.ndarray] = {}
        for f, (name, phase) in enumerate(model.flows):
            br = by_name[name]
            self.angle[f] = np.exp(1j * angles[(br.to_bus, phase)])
            if br.coupling is None:
                s_rows.append(f)
                s_cols.append(model.node_index[(br.from_bus, phase)])
                s_vals.append((br.taps or {}).get(phase, 1.0) ** 2)
            else:
                if name not in coupled:
                    coupled[name] = coupling_terms(br, phasors, shifts.get(name, 0j))[0]
                row = br.phases.index(phase)
                for c, k in enumerate(br.phases_from()):
                    s_rows.append(f)
                    s_cols.append(model.node_index[(br.from_bus, k)])
                    s_vals.append(float(coupled[name][row, c]))
        self.send = sp.csr_matrix((s_vals, (s_rows, s_cols)), shape=(n, model.n_nodes))
        rows: list[int] = []
        cols: list[int] = []
        vals: list[complex] = []
        first: dict[str, int] = {}
        for f, (name, _) in enumerate(model.flows):
            first.setdefault(name, f)
        for name, f0 in first.items():
            br = by_name[name]
            if br.kind == "switch":
                continue
            idx = [PHASE_INDEX[p] for p in br.phases]
            z = impedance_pu(feeder, br)[np.ix_(idx, idx)]
            k = len(br.phases)
            for i in range(k):
                for j in range(k):
                    if z[i, j] != 0:
                        rows.append(f0 + i)
                        cols.append(f0 + j)
                        vals.append(z[i, j])
            if br.mutual is not None and br.mutual.branch in first:  # a three-winding twin's current too
                zm = mutual_pu(feeder, br, by_name[br.mutual.branch])
                t0 = first[br.mutual.branch]
                for i in range(zm.shape[0]):
                    for j in range(zm.shape[1]):
                        if zm[i, j] != 0:
                            rows.append(f0 + i)
                            cols.append(t0 + j)
                            vals.append(zm[i, j])
        self.z = sp.csr_matrix((vals, (rows, cols)), shape=(n, n), dtype=complex)
        self.n_nodes = model.n_nodes
        self.n_flows = n

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n0, n = self.n_nodes, self.n_flows
        s = x[n0 : n0 + n] + 1j * x[n0 + n : n0 + 2 * n]
        v = np.sqrt(np.maximum(self.send @ x[: self.n_nodes], 1e-6)) * self.angle
        i = np.conj(s / v)
        dv = self.z @ i
        return dv * np.conj(i), np.abs(dv) ** 2


_LOSS_CACHE: dict[str, LossTerms] = {}


def loss_terms(feeder: Feeder, *, iterations: int = 30, tol: float = 1e-10) -> LossTerms:
    """Series losses of the feeder's base case (PV units at available power, unity pf), by fixed point.

    LinDist3Flow without losses puts every voltage too high on long or heavily loaded feeders. The losses
    of the base case are added as constants (docs/model.md): a loss on the sending-end flow of each branch
    phase, and ``|dV|^2`` in its voltage drop. The matrix is factorised once; each iteration only
    changes the right-hand side. Results are cached per feeder content.
    """
    key = _feeder_key(feeder)
    if key not in _LOSS_CACHE:
        _store_losses(key, _loss_fixed_point(build_model(feeder, losses=None), iterations=iterations, tol=tol))
    return _LOSS_CACHE[key]


def _feeder_key(feeder: Feeder) -> str:
    return hashlib.sha1(feeder.model_dump_json().encode()).hexdigest()


def _store_losses(key: str, terms: LossTerms) -> None:
    if len(_LOSS_CACHE) > 8:
        _LOSS_CACHE.clear()
    _LOSS_CACHE[key] = terms


def _loss_rows(model: LinDistModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    flows = model.flows
    p_rows = np.array([model.balance_rows.get(f, (-1, -1))[0] for f in flows], dtype=int)
    q_rows = np.array([model.balance_rows.get(f, (-1, -1))[1] for f in flows], dtype=int)
    d_rows = np.array([model.drop_rows.get(f, -1) for f in flows], dtype=int)
    return p_rows, q_rows, d_rows


def _apply_losses(model: LinDistModel, terms: LossTerms) -> None:
    """Add loss terms to the right-hand side of a model built without them."""
    p_rows, q_rows, d_rows = _loss_rows(model)
    for i, f in enumerate(model.flows):
        loss, drop = terms.get(f, (0j, 0.0))
        if p_rows[i] >= 0:
            model.b_eq[p_rows[i]] += loss.real
            model.b_eq[q_rows[i]] += loss.imag
        if d_rows[i] >= 0:
            model.b_eq[d_rows[i]] += drop


def _loss_fixed_point(
    model: LinDistModel,
    *,
    iterations: int = 30,
    tol: float = 1e-10,
    nominal: tuple[Mapping[Node, complex], Mapping[str, complex]] | None = None,
) -> LossTerms:
    """The loss terms of a whole-feeder model built without losses (PV units at available power);
    ``nominal``: the feeder's ``nominal_phasors`` when the caller has them already."""
    feeder = model.feeder
    x0 = _fixed_pv_vector(model, None, use_pv=True)
    n_state = model.n_nodes + 2 * model.n_flows
    a = model.a_eq.tocsr()[: model.n_flow_rows].tocsc()
    a_state = a[:, :n_state]
    if a_state.shape[0] != a_state.shape[1]:
        raise ValueError(f"feeder {feeder.name!r}: loss terms need the whole feeder (a square power flow)")
    lu = spla.splu(a_state.tocsc())
    b0 = model.b_eq[: model.n_flow_rows] - a[:, n_state:] @ x0[n_state:]
    flows = model.flows
    p_rows, q_rows, d_rows = _loss_rows(model)
    has_bal, has_drop = p_rows >= 0, d_rows >= 0
    evaluate = _LossEvaluator(model, nominal)
    loss = np.zeros(len(flows), dtype=complex)
    drop = np.zeros(len(flows))
    x = x0.copy()
    first: tuple[np.ndarray, np.ndarray] | None = None
    changes: list[float] = []
    with np.errstate(all="ignore"):
        for _ in range(iterations):
            b = b0.copy()
            b[p_rows[has_bal]] += loss.real[has_bal]
            b[q_rows[has_bal]] += loss.imag[has_bal]
            b[d_rows[has_drop]] += drop[has_drop]
            x[:n_state] = lu.solve(b)
            new_loss, drop = evaluate(x)
            if first is None:
                first = (new_loss, drop)
            changes.append(float(np.max(np.abs(new_loss - loss), initial=0.0)))
            loss = new_loss
            if not np.isfinite(changes[-1]) or changes[-1] < tol:
                break
    # converged, or still contracting when the iterations ran out (slow on heavily loaded open-delta banks):
    # keep the last iterate. A fixed point that diverges keeps the first-order terms, the losses of the
    # lossless solution (docs/model.md).
    tail = changes[-4:]
    contracting = all(np.isfinite(tail)) and all(b <= a for a, b in itertools.pairwise(tail))
    if first is not None and not (changes[-1] < tol or contracting):
        loss, drop = first
    return {f: (complex(loss[i]), float(drop[i])) for i, f in enumerate(flows)}


def _fixed_pv_vector(
    model: LinDistModel, pv_output: Mapping[tuple[str, str], tuple[float, float]] | None, *, use_pv: bool
) -> np.ndarray:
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


def powerflow_state(
    feeder: Feeder,
    pv_output: Mapping[tuple[str, str], tuple[float, float]] | None = None,
    *,
    use_pv: bool = True,
    losses: LossTerms | str | None = "auto",
    w_offset: Mapping[Node, float] | None = None,
) -> tuple[LinDistModel, np.ndarray]:
    """The whole-feeder model and its solution vector with PV outputs fixed.

    ``pv_output[(pv, phase)] = (p_kw, q_kvar)``; without it every PV runs at its available power,
    unity power factor (``use_pv=False``: all PV off). Fixing the PV outputs makes the system square.
    ``w_offset``: an AC offset correction (see build_model).
    """
    model = build_model(feeder, losses=losses, w_offset=w_offset)
    x = _fixed_pv_vector(model, pv_output, use_pv=use_pv)
    n_state = model.n_nodes + 2 * model.n_flows
    a = model.a_eq.tocsr()[: model.n_flow_rows].tocsc()
    a_state = a[:, :n_state]
    if a_state.shape[0] != a_state.shape[1]:
        raise ValueError(
            f"feeder {feeder.name!r}: power flow system is {a_state.shape[0]}x{a_state.shape[1]};"
            " is every bus reachable from the source through closed branches?"
        )
    x[:n_state] = spla.spsolve(a_state, model.b_eq[: model.n_flow_rows] - a[:, n_state:] @ x[n_state:])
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
    "line_charging_pu",
    "loss_terms",
    "nodal_load_pu",
    "nodal_load_terms",
    "powerflow_state",
    "solve_powerflow",
    "w_offset_rhs",
]
