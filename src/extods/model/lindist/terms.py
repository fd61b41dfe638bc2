"""The electrical terms of LinDist3Flow: impedances, drop operators, nominal phasors, loads and shunts.

Everything here is a function of the feeder alone (no layout of a model's variables): the pieces the row
families of ``rows.py`` put into the equations. See docs/model.md for the equations.
"""

from __future__ import annotations

import cmath
from collections.abc import Mapping, Sequence

import numpy as np

from extods.feeder.model import PHASE_INDEX, Branch, Feeder
from extods.feeder.phasing import is_floating, nominal_angles

SQRT3 = float(np.sqrt(3.0))
_A = np.exp(2j * np.pi / 3)
#: phase-shift operator of DESIGN.md section 2, rows and columns in phase order a, b, c
GAMMA = np.array([[1, _A, _A**2], [_A**2, 1, _A], [_A, _A**2, 1]])

Node = tuple[str, str]  # (bus, phase)
#: per (branch, phase): the series loss (pu, complex) and |dV|^2 of the base case (see loss_terms)
LossTerms = dict[tuple[str, str], tuple[complex, float]]
#: (phasor per node, neutral shift per floating transformer) as ``nominal_phasors`` gives them
Nominal = tuple[Mapping[Node, complex], Mapping[str, complex]]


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




def w_draws(
    feeder: Feeder, load_w: Mapping[Node, Mapping[Node, complex]], angles: Mapping[Node, float]
) -> dict[Node, dict[Node, complex]]:
    """Power drawn per unit of w at each node, ``{node: {column node: coefficient}}`` in pu.

    The voltage-dependent part of the loads (``load_w``, from ``nodal_load_terms``), capacitors (negative:
    they inject), line charging and shunt reactors: the w terms of the balance rows (docs/model.md).
    """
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
    return draw_w
