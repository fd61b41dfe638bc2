"""The OPF on top of LinDist3Flow, as one standard-form QP that two back ends read (no cvxpy here).

min 0.5 sum_i p_diag_i x_i^2 + q @ x + const  s.t.  A_eq x = b_eq,  lb <= x <= ub,
||(p_g, q_g)|| <= s_g for every PV phase g.

The centralized OPF hands it to cvxpy + Clarabel; the ADMM area problem hands it to Clarabel
directly so that a new tau and lambda change only q (see extods.model.area).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from extods.model.lindist import LinDistModel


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

    @property
    def n(self) -> int:
        return len(self.q)

    def objective(self, x: np.ndarray) -> float:
        return float(0.5 * np.sum(self.p_diag * x * x) + self.q @ x + self.const)


def opf_qp(model: LinDistModel, limits: VoltageLimits) -> QPData:
    """Voltage-deviation objective sum (w - 1)^2 over the model's own nodes, with its limits."""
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


def setpoints_of(model: LinDistModel, x: np.ndarray) -> list[tuple[str, str, str, float, float]]:
    """PV setpoints per phase in kW/kvar read from a solution vector."""
    s_base_kw = model.feeder.s_base_mva * 1000.0
    p = x[model.pv_p_slice] * s_base_kw
    q = x[model.pv_q_slice] * s_base_kw
    return [(ph.pv, ph.bus, ph.phase, float(p[i]), float(q[i])) for i, ph in enumerate(model.pv_phases)]
