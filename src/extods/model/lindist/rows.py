"""The row families of LinDist3Flow's ``A x = b``: one function per family, in the order they are stacked.

1. ``balance_rows``: P and Q balance at the to-end of every flow branch whose to-bus the model owns;
2. ``drop_rows``: the voltage drop over every branch with both ends modelled;
3. ``source_rows``: the source's fixed voltage, when the model holds the source;
4. ``pv_link_rows``: a split-phase PV unit's two legs carry equal power (one 240 V inverter).

Each appends to a ``RowBuilder`` and returns where its rows went. docs/model.md has the equations.
"""

from __future__ import annotations

import cmath
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from extods.feeder.model import Feeder
from extods.model.lindist.layout import Layout
from extods.model.lindist.terms import (
    LossTerms,
    Node,
    Nominal,
    coupling_terms,
    drop_matrices,
    impedance_pu,
    mutual_matrices,
    nodal_load_terms,
    nominal_phasors,
    w_draws,
)


@dataclass
class RowBuilder:
    """The sparse rows of ``A x = b`` as they are appended (COO triplets and the right-hand side)."""

    rows: list[int] = field(default_factory=list)
    cols: list[int] = field(default_factory=list)
    vals: list[float] = field(default_factory=list)
    rhs: list[float] = field(default_factory=list)

    @property
    def n_rows(self) -> int:
        return len(self.rhs)

    def add(self, entries: Iterable[tuple[int, float]], b: float) -> int:
        """Append one row (zero coefficients left out); returns its index."""
        r = len(self.rhs)
        for c, v in entries:
            if v != 0.0:
                self.rows.append(r)
                self.cols.append(c)
                self.vals.append(v)
        self.rhs.append(b)
        return r

    def matrix(self, n_vars: int) -> sp.csr_matrix:
        return sp.csr_matrix((self.vals, (self.rows, self.cols)), shape=(len(self.rhs), n_vars))


@dataclass(frozen=True)
class Linearisation:
    """The nominal operating point the model is linearised at, and its coupled transformers' terms."""

    phasors: Mapping[Node, complex]
    shifts: Mapping[str, complex]
    angles: dict[Node, float]
    coupled: dict[str, tuple[np.ndarray, np.ndarray]]  # branch -> (alpha, share) of ``coupling_terms``


def linearisation(feeder: Feeder, layout: Layout, nominal: Nominal | None) -> Linearisation:
    """Nominal phasors and neutral shifts: the whole feeder's when given (an area's part of the feeder cannot
    know the angles and floating islands upstream of it), else from this feeder."""
    phasors, shifts = nominal_phasors(feeder) if nominal is None else nominal
    angles = {node: cmath.phase(v) for node, v in phasors.items()}
    coupled = {b.name: coupling_terms(b, phasors, shifts.get(b.name, 0j))
               for b in layout.flow_branches if b.coupling is not None}
    return Linearisation(phasors, shifts, angles, coupled)


def child_draws(layout: Layout, lin: Linearisation) -> dict[Node, list[tuple[str, str, complex]]]:
    """What each child branch draws from its from-bus phase k: (branch, flow phase s, complex share of S_s)."""
    draws: dict[Node, list[tuple[str, str, complex]]] = {}
    for b in layout.drop_branches:
        if b.coupling is None:
            for p in b.phases:
                draws.setdefault((b.from_bus, p), []).append((b.name, p, 1.0 + 0j))
        else:
            share = lin.coupled[b.name][1]
            for c, k in enumerate(b.phases_from()):
                for r, s_ph in enumerate(b.phases):
                    if abs(share[r, c]) > 1e-12:
                        draws.setdefault((b.from_bus, k), []).append((b.name, s_ph, complex(share[r, c])))
    return draws


def balance_rows(
    rows: RowBuilder, layout: Layout, feeder: Feeder, lin: Linearisation, losses: LossTerms
) -> dict[tuple[str, str], tuple[int, int]]:
    """P and Q balance at the to-end of every flow branch whose to-bus is owned (ghost buses have none).

    ``P_in = p_load + sum Re(share S_child) - p_pv + Re(loss)``; ``Q_in`` likewise, with every w-dependent
    draw (loads, capacitors, line charging, shunt reactors) as coefficients of w."""
    p_off, q_off, pvp_off, pvq_off = layout.p_off, layout.q_off, layout.pvp_off, layout.pvq_off
    draws = child_draws(layout, lin)
    load, load_w = nodal_load_terms(feeder, lin.phasors)
    draw_w = w_draws(feeder, load_w, lin.angles)
    pv_at: dict[Node, list[int]] = {}
    for i, ph in enumerate(layout.pv_phases):
        pv_at.setdefault((ph.bus, ph.phase), []).append(i)
    out: dict[tuple[str, str], tuple[int, int]] = {}
    for br in layout.flow_branches:
        if br.to_bus not in layout.owned:
            continue
        for phase in br.phases:
            node = (br.to_bus, phase)
            s = load.get(node, 0j)
            own = layout.flow_index[(br.name, phase)]
            kids = draws.get(node, [])
            out[(br.name, phase)] = (rows.n_rows, rows.n_rows + 1)
            loss = losses.get((br.name, phase), (0j, 0.0))[0]
            drawn = draw_w.get(node, {})
            entries = [(p_off + own, 1.0)]
            for name, s_ph, sh in kids:
                f = layout.flow_index[(name, s_ph)]
                entries += [(p_off + f, -sh.real), (q_off + f, sh.imag)]
            entries += [(pvp_off + i, 1.0) for i in pv_at.get(node, [])]
            entries += [(layout.node_index[col], -d.real) for col, d in drawn.items() if col in layout.node_index]
            rows.add(entries, s.real + loss.real)
            entries = [(q_off + own, 1.0)]
            for name, s_ph, sh in kids:
                f = layout.flow_index[(name, s_ph)]
                entries += [(p_off + f, -sh.imag), (q_off + f, -sh.real)]
            entries += [(pvq_off + i, 1.0) for i in pv_at.get(node, [])]
            entries += [(layout.node_index[col], -d.imag) for col, d in drawn.items() if col in layout.node_index]
            rows.add(entries, s.imag + loss.imag)
    return out


def drop_rows(
    rows: RowBuilder, layout: Layout, feeder: Feeder, lin: Linearisation, losses: LossTerms
) -> dict[tuple[str, str], int]:
    """``w_j - t^2 w_i + M_P P + M_Q Q = |dV|^2`` over every drop branch (a coupled transformer:
    ``w_j - sum_k alpha_k w_k``; a three-winding transformer also carries its twin's flow)."""
    by_name, node_index, flow_index = layout.by_name, layout.node_index, layout.flow_index
    p_off, q_off = layout.p_off, layout.q_off
    mut = {b.name: mutual_matrices(feeder, b, by_name[b.mutual.branch], lin.angles)
           for b in layout.drop_branches if b.mutual is not None}
    out: dict[tuple[str, str], int] = {}
    for br in layout.drop_branches:
        z = impedance_pu(feeder, br)
        if br.kind == "switch":
            z = np.zeros_like(z)
        m_p, m_q = drop_matrices(z, br.phases, [lin.angles[(br.to_bus, p)] for p in br.phases])
        for a, phase in enumerate(br.phases):
            entries = [(node_index[(br.to_bus, phase)], 1.0)]
            if br.coupling is not None:
                alpha = lin.coupled[br.name][0]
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
            out[(br.name, phase)] = rows.add(entries, losses.get((br.name, phase), (0j, 0.0))[1])
    return out


def source_rows(rows: RowBuilder, layout: Layout, feeder: Feeder) -> list[int]:
    """``w = v_source^2`` on every phase of the source bus, when the model holds it."""
    src = feeder.source.bus
    if src not in layout.owned:
        return []
    return [rows.add([(layout.node_index[(src, phase)], 1.0)], feeder.source.v_pu**2)
            for phase in feeder.bus(src).phases]


def pv_link_rows(rows: RowBuilder, layout: Layout, lin: Linearisation) -> int:
    """A PV unit across both legs of a split-phase bus is one 240 V inverter: equal power on the two legs.

    Returns the number of rows (they come last: a power flow with the PV outputs given leaves them out)."""
    n_link = 0
    legs: dict[str, list[int]] = {}
    for i, ph in enumerate(layout.pv_phases):
        legs.setdefault(ph.pv, []).append(i)
    for members in legs.values():
        if len(members) == 2:
            x, y = (layout.pv_phases[i] for i in members)
            vx, vy = lin.phasors[(x.bus, x.phase)], lin.phasors[(y.bus, y.phase)]
            if abs(vx + vy) < 1e-6 * abs(vx):
                for off in (layout.pvp_off, layout.pvq_off):
                    rows.add([(off + members[0], 1.0), (off + members[1], -1.0)], 0.0)
                    n_link += 1
    return n_link
