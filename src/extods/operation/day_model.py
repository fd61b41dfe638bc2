"""The whole feeder over a day, on the coordinator: each period's linear model, power flow and centralized OPF.

The model's matrix is the base case's for every period, as in the areas (``extods.operation.area_data``):
a period changes b (its loads, their loss constants, the AC correction) and the PV availability. The
centralized OPF, the accuracy benchmark of each period's DOPF, is one cvxpy problem built once with
``b`` and the PV upper bounds as Parameters (DPP: every period is a re-solve with new parameter
values, no recompilation).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.sparse.linalg as spla

from extods.feeder.model import Feeder
from extods.model.lindist import LinDistModel, LossTerms, Node, build_model, nominal_phasors
from extods.model.objective import PAPER, Objective, term_values
from extods.model.qp import VoltageLimits, opf_qp
from extods.operation.area_data import fold_into_b

PVOutput = Mapping[tuple[str, str], tuple[float, float]]  # (pv, phase) -> (p_kw, q_kvar)


@dataclass(frozen=True)
class LinearState:
    """The whole feeder's LinDist3Flow state at fixed PV outputs in one period."""

    w: dict[Node, float]  # |V|^2 per node
    objective: float  # the OPF's objective at this state (the paper's: sum over every node of (w - 1)^2)
    v_min_pu: float
    v_max_pu: float
    x: np.ndarray
    band_violation_pu: float = 0.0  # the largest distance of a node's |V| from [v_min, v_max] (0: inside)


@dataclass(frozen=True)
class CentralResult:
    status: str
    objective: float | None
    solve_time_s: float
    setpoints: list[tuple[str, str, str, float, float]]


class DayModel:
    """The whole-feeder model of the base case, re-anchored per period (``set_period``)."""

    def __init__(self, feeder: Feeder, limits: VoltageLimits, *, losses: LossTerms | str = "auto",
                 objective: Objective | None = None) -> None:
        self.feeder = feeder
        self.limits = limits
        self.objective = objective or PAPER
        # a coupled transformer's rows take the nominal phasors, which depend on the loads (their shunt part):
        # the base case's for every period, as the areas' models take them (PeriodDataBuilder), so that a
        # period changes A_eq in voltage columns only
        coupled = any(b.coupling is not None for b in feeder.branches)
        self.nominal = nominal_phasors(feeder) if coupled else None
        self.model: LinDistModel = build_model(feeder, losses=losses, nominal=self.nominal)  # base case's terms
        self.base_qp = opf_qp(self.model, limits, self.objective)
        self.w_columns = np.arange(self.model.n_nodes)
        self.b = self.base_qp.b_eq.copy()
        self.pv_avail_pu = np.array([ph.p_avail_pu for ph in self.model.pv_phases], dtype=float)
        self._a_state = None
        self._central = None

    def set_period(self, feeder: Feeder, *, w_offset: Mapping[Node, float] | None = None,
                   losses: LossTerms | str = "auto") -> None:
        """This period's b and PV availability, from its feeder (the model's matrix stays the base case's);
        ``losses``: the period's loss terms when the caller has them."""
        model = build_model(feeder, w_offset=w_offset, losses=losses, nominal=self.nominal)
        if model.nodes != self.model.nodes or model.flows != self.model.flows:
            raise ValueError("the period's feeder has another structure than the base case's")
        qp = opf_qp(model, self.limits, self.objective)  # the objective's rows: the period's PV availability
        self.b = fold_into_b(qp.a_eq, qp.b_eq, self.base_qp.a_eq, self.w_columns, "whole feeder")
        self.pv_avail_pu = np.array([ph.p_avail_pu for ph in model.pv_phases], dtype=float)

    # -- power flow at fixed PV outputs ----------------------------------------------------------
    def powerflow(self, pv_output: PVOutput | None) -> LinearState:
        """The period's linear power flow with these PV outputs (None: available power, unity power factor)."""
        m = self.model
        s_base_kw = self.feeder.s_base_mva * 1000.0
        x = np.zeros(m.n_vars)
        for i, ph in enumerate(m.pv_phases):
            if pv_output is None:
                p, q = self.pv_avail_pu[i], 0.0
            else:
                p_kw, q_kvar = pv_output.get((ph.pv, ph.phase), (0.0, 0.0))
                p, q = p_kw / s_base_kw, q_kvar / s_base_kw
            x[m.pv_p_slice.start + i] = p
            x[m.pv_q_slice.start + i] = q
        n_state = m.n_nodes + 2 * m.n_flows
        a = m.a_eq.tocsr()[: m.n_flow_rows].tocsc()
        if self._a_state is None:
            self._a_state = spla.splu(a[:, :n_state].tocsc())
        x[:n_state] = self._a_state.solve(self.b[: m.n_flow_rows] - a[:, n_state:] @ x[n_state:])
        w = x[: m.n_nodes]
        v = np.sqrt(np.maximum(w, 0.0))
        lim = self.limits
        terms = term_values(m, x, self.objective, lim.v_min_pu, lim.v_max_pu, self.pv_avail_pu)
        objective = float(np.sum((w - 1.0) ** 2)) if self.objective.is_paper else terms.total
        return LinearState({n: float(w[i]) for i, n in enumerate(m.nodes)}, objective,
                           float(v.min()), float(v.max()), x, float(terms.band_excess_pu.max(initial=0.0)))

    # -- the centralized OPF -----------------------------------------------------------------------
    def _build_central(self):  # cvxpy is imported here: only the coordinator side needs it
        import cvxpy as cp

        qp = self.base_qp
        x = cp.Variable(qp.n)
        b = cp.Parameter(len(qp.b_eq))
        pv_ub = cp.Parameter(len(self.pv_avail_pu), nonneg=True)
        quad = np.flatnonzero(qp.p_diag)
        objective = 0.5 * cp.sum_squares(cp.multiply(np.sqrt(qp.p_diag[quad]), x[quad])) + qp.q @ x + qp.const
        pv_p = np.arange(self.model.pv_p_slice.start, self.model.pv_p_slice.stop)
        other_ub = np.setdiff1d(np.flatnonzero(np.isfinite(qp.ub)), pv_p)
        lb_idx = np.flatnonzero(np.isfinite(qp.lb))
        constraints = [qp.a_eq @ x == b, x[lb_idx] >= qp.lb[lb_idx], x[other_ub] <= qp.ub[other_ub]]
        if len(pv_p):
            constraints += [x[pv_p] <= pv_ub, cp.SOC(qp.soc_s, cp.vstack([x[qp.soc_p], x[qp.soc_q]]), axis=0)]
        self._central = (cp.Problem(cp.Minimize(objective), constraints), x, b, pv_ub)

    def centralized(self) -> CentralResult:
        """The centralized OPF of the current period (status, objective, setpoints)."""
        from extods.model.centralized import solve_clarabel  # cvxpy: server side only

        if self._central is None:
            self._build_central()
        problem, x, b, pv_ub = self._central
        b.value = self.b
        pv_ub.value = np.maximum(self.pv_avail_pu, 0.0)
        status, xv, elapsed = solve_clarabel(problem, x)
        if xv is None:
            return CentralResult(status, None, elapsed, [])
        s_base_kw = self.feeder.s_base_mva * 1000.0
        m = self.model
        rows = [(ph.pv, ph.bus, ph.phase, float(xv[m.pv_p_slice][i] * s_base_kw),
                 float(xv[m.pv_q_slice][i] * s_base_kw)) for i, ph in enumerate(m.pv_phases)]
        return CentralResult(status, self.base_qp.objective(xv), elapsed, rows)
