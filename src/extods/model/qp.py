"""The OPF on top of LinDist3Flow, as one standard-form QP that two back ends read (no cvxpy here).

min 0.5 sum_i p_diag_i x_i^2 + q @ x + const  s.t.  A_eq x = b_eq,  lb <= x <= ub,
||(p_g, q_g)|| <= s_g for every PV phase g.

The centralized OPF hands it to cvxpy + Clarabel; the ADMM area problem hands it to Clarabel
directly so that a new tau and lambda change only q (see extods.model.area).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from extods.model.lindist import LinDistModel
from extods.model.objective import Objective, branch_resistance_pu, owned_flows


@dataclass(frozen=True)
class VoltageLimits:
    v_min_pu: float = 0.95
    v_max_pu: float = 1.05


@dataclass
class QPData:
    """A convex QP with a diagonal quadratic term, bounds and 3-dimensional second-order cones."""

    p_diag: np.ndarray
    q: np.ndarray
    const: float
    a_eq: object  # scipy.sparse matrix
    b_eq: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    soc_s: np.ndarray  # rating per cone
    soc_p: np.ndarray  # index of the cone's first component
    soc_q: np.ndarray  # index of the cone's second component
    #: names of the variables after the model's own (the objective's: curtailment, |q| parts, band slacks)
    extra_variables: tuple[str, ...] = ()

    @property
    def n(self) -> int:
        return len(self.q)

    def objective(self, x: np.ndarray) -> float:
        return float(0.5 * np.sum(self.p_diag * x * x) + self.q @ x + self.const)


def opf_qp(model: LinDistModel, limits: VoltageLimits, objective: Objective | None = None) -> QPData:
    """The OPF over the model's own nodes with its limits: the paper's sum (w - 1)^2 in a hard band, or
    ``objective`` (extods.model.objective; docs/model.md, "Objectives")."""
    if objective is not None and not objective.is_paper:
        return objective_qp(model, limits, objective)
    n = model.n_vars
    p_diag = np.zeros(n)
    q = np.zeros(n)
    own = np.array([model.w_index(node) for node in model.objective_nodes], dtype=int)
    p_diag[own] = 2.0
    q[own] = -2.0
    lb = np.full(n, -np.inf)
    ub = np.full(n, np.inf)
    lb[own] = limits.v_min_pu**2  # ghost and root copies are pinned by their equalities: no rows for them
    ub[own] = limits.v_max_pu**2
    pv_p = np.arange(model.pv_p_slice.start, model.pv_p_slice.stop)
    pv_q = np.arange(model.pv_q_slice.start, model.pv_q_slice.stop)
    lb[pv_p] = 0.0
    ub[pv_p] = [ph.p_avail_pu for ph in model.pv_phases]
    return QPData(
        p_diag=p_diag,
        q=q,
        const=float(len(own)),
        a_eq=model.a_eq,
        b_eq=model.b_eq,
        lb=lb,
        ub=ub,
        soc_s=np.array([ph.s_rated_pu for ph in model.pv_phases]),
        soc_p=pv_p,
        soc_q=pv_q,
    )


class _Extras:
    """Variables appended after the model's x and equality rows appended below its A_eq."""

    def __init__(self, n: int) -> None:
        self.n0 = n
        self.names: list[str] = []
        self.lb: list[float] = []
        self.ub: list[float] = []
        self.cost: list[float] = []
        self.rows: list[list[tuple[int, float]]] = []
        self.rhs: list[float] = []

    def var(self, name: str, lb: float, ub: float, cost: float) -> int:
        self.names.append(name)
        self.lb.append(lb)
        self.ub.append(ub)
        self.cost.append(cost)
        return self.n0 + len(self.names) - 1

    def row(self, entries: list[tuple[int, float]], rhs: float) -> None:
        self.rows.append(entries)
        self.rhs.append(rhs)


def objective_qp(model: LinDistModel, limits: VoltageLimits, objective: Objective) -> QPData:
    """The QP of ``objective``: the voltage term's weight on (w - 1)^2; with costs, per PV phase its
    curtailment ``c = p_avail - p`` (a row whose right-hand side is the period's availability) and
    ``q = q_pos - q_neg``, the losses ``r (P^2 + Q^2)`` of the owned flows on P's diagonal; soft band: per own
    node ``w = u + s_up - s_dn`` with u in the band; the band narrowed by ``objective.margin_pu`` on each side.
    Costs in thousands per hour (model/objective.py)."""
    limits = VoltageLimits(limits.v_min_pu + objective.margin_pu, limits.v_max_pu - objective.margin_pu)
    base = opf_qp(model, limits)
    n = model.n_vars
    wv = objective.voltage_weight
    p_diag, q, const = base.p_diag * wv, base.q * wv, base.const * wv
    lb, ub = base.lb.copy(), base.ub.copy()
    ext = _Extras(n)
    weights, s_mva = objective.weights, model.feeder.s_base_mva
    if objective.has_costs:
        for i, ph in enumerate(model.pv_phases):
            c = ext.var(f"curtail/{ph.pv}.{ph.phase}", 0.0, np.inf, weights.curtailment * s_mva)
            ext.row([(model.pv_p_slice.start + i, 1.0), (c, 1.0)], ph.p_avail_pu)
        for i, ph in enumerate(model.pv_phases):
            pos = ext.var(f"q_pos/{ph.pv}.{ph.phase}", 0.0, np.inf, weights.reactive * s_mva)
            neg = ext.var(f"q_neg/{ph.pv}.{ph.phase}", 0.0, np.inf, weights.reactive * s_mva)
            ext.row([(model.pv_q_slice.start + i, 1.0), (pos, -1.0), (neg, 1.0)], 0.0)
        r = branch_resistance_pu(model) * owned_flows(model) * (2.0 * weights.losses * s_mva)
        p_diag[model.n_nodes:model.n_nodes + model.n_flows] += r
        p_diag[model.n_nodes + model.n_flows:model.n_nodes + 2 * model.n_flows] += r
    if objective.soft:
        for bus, phase in model.objective_nodes:
            k = model.w_index((bus, phase))
            u = ext.var(f"u/{bus}.{phase}", limits.v_min_pu**2, limits.v_max_pu**2, 0.0)
            up = ext.var(f"s_up/{bus}.{phase}", 0.0, np.inf, weights.band_violation)
            dn = ext.var(f"s_dn/{bus}.{phase}", 0.0, np.inf, weights.band_violation)
            ext.row([(k, 1.0), (u, -1.0), (up, -1.0), (dn, 1.0)], 0.0)
            lb[k], ub[k] = -np.inf, np.inf
    m0, n_all = model.a_eq.shape[0], n + len(ext.names)
    rows = [r for r, entries in enumerate(ext.rows) for _ in entries]
    cols = [c for entries in ext.rows for c, _ in entries]
    vals = [v for entries in ext.rows for _, v in entries]
    a_rows = sp.csr_matrix((vals, (rows, cols)), shape=(len(ext.rows), n_all))
    a_eq = sp.vstack([sp.hstack([sp.csr_matrix(model.a_eq), sp.csr_matrix((m0, n_all - n))]), a_rows], format="csr")
    return QPData(
        p_diag=np.concatenate([p_diag, np.zeros(len(ext.names))]),
        q=np.concatenate([q, ext.cost]),
        const=const,
        a_eq=a_eq,
        b_eq=np.concatenate([model.b_eq, ext.rhs]),
        lb=np.concatenate([lb, ext.lb]),
        ub=np.concatenate([ub, ext.ub]),
        soc_s=base.soc_s,
        soc_p=base.soc_p,
        soc_q=base.soc_q,
        extra_variables=tuple(ext.names),
    )


def setpoints_of(model: LinDistModel, x: np.ndarray) -> list[tuple[str, str, str, float, float]]:
    """PV setpoints per phase in kW/kvar read from a solution vector."""
    s_base_kw = model.feeder.s_base_mva * 1000.0
    p = x[model.pv_p_slice] * s_base_kw
    q = x[model.pv_q_slice] * s_base_kw
    return [(ph.pv, ph.bus, ph.phase, float(p[i]), float(q[i])) for i, ph in enumerate(model.pv_phases)]
