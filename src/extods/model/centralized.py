"""The centralized OPF over the whole feeder with cvxpy + Clarabel: the benchmark DOPF must match."""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from extods.feeder.model import Feeder
from extods.model.lindist import LinDistModel, LossTerms, Node, build_model
from extods.model.objective import Objective
from extods.model.qp import QPData, VoltageLimits, opf_qp, setpoints_of


def cvxpy_problem(qp: QPData, x: cp.Variable | None = None) -> tuple[cp.Problem, cp.Variable]:
    """The QP as a cvxpy problem (constants only: rebuilding it is the slow path the bench compares)."""
    x = cp.Variable(qp.n) if x is None else x
    quad = np.flatnonzero(qp.p_diag)
    objective = 0.5 * cp.sum_squares(cp.multiply(np.sqrt(qp.p_diag[quad]), x[quad])) + qp.q @ x + qp.const
    constraints = [qp.a_eq @ x == qp.b_eq]
    has_lb, has_ub = np.isfinite(qp.lb), np.isfinite(qp.ub)
    if has_lb.any():
        constraints.append(x[np.flatnonzero(has_lb)] >= qp.lb[has_lb])
    if has_ub.any():
        constraints.append(x[np.flatnonzero(has_ub)] <= qp.ub[has_ub])
    if len(qp.soc_s):
        constraints.append(cp.SOC(qp.soc_s, cp.vstack([x[qp.soc_p], x[qp.soc_q]]), axis=0))
    return cp.Problem(cp.Minimize(objective), constraints), x


def solve_clarabel(problem: cp.Problem, x: cp.Variable) -> tuple[str, np.ndarray | None, float]:
    """Solve with Clarabel: (status, the solution or None unless optimal or optimal_inaccurate, time in s).

    A solver error gives the status ``solver_error: <first line of the message>``."""
    start = time.perf_counter()
    try:
        problem.solve(solver=cp.CLARABEL)
        status = str(problem.status)
    except cp.error.SolverError as exc:
        status = f"solver_error: {exc}".splitlines()[0]
    elapsed = time.perf_counter() - start
    if x.value is None or status not in ("optimal", "optimal_inaccurate"):
        return status, None, elapsed
    return status, np.asarray(x.value), elapsed


@dataclass
class CentralizedResult:
    status: str
    objective: float | None
    solve_time_s: float
    voltages_pu: dict[Node, float]
    setpoints: list[tuple[str, str, str, float, float]]  # pv, bus, phase, p_kw, q_kvar
    model: LinDistModel

    @property
    def ok(self) -> bool:
        return self.status in ("optimal", "optimal_inaccurate")


def solve_centralized(feeder: Feeder, limits: VoltageLimits | None = None, *,
                      w_offset: Mapping[Node, float] | None = None,
                      losses: LossTerms | str | None = "auto",
                      objective: Objective | None = None) -> CentralizedResult:
    """The centralized OPF over the whole feeder: the accuracy benchmark of the distributed one.

    ``w_offset``: the AC offset correction of the model; ``losses``: its loss terms (build_model);
    ``objective``: what it minimises (default: the paper's, docs/model.md "Objectives")."""
    model = build_model(feeder, w_offset=w_offset, losses=losses)
    qp = opf_qp(model, limits or VoltageLimits(), objective)
    problem, x = cvxpy_problem(qp)
    status, xv, elapsed = solve_clarabel(problem, x)
    if xv is None:
        return CentralizedResult(status, None, elapsed, {}, [], model)
    return CentralizedResult(status, qp.objective(xv), elapsed, model.voltages_pu(xv), setpoints_of(model, xv), model)
