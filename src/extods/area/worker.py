"""The agent's compute side: build the area problem from a configuration payload, run solves.

Kept apart from the state machine (which never computes) and from the drivers (which decide where
and when the work runs: inline in virtual time, or in a worker thread under asyncio).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from extods.area.curvature import condensed_answer
from extods.area.payload import AreaConfig, build_problem, parse_payload
from extods.model.area import AreaProblem, LocalSolution
from extods.protocol.period_data import PeriodData, decode_period

# Clarabel's statuses for a problem without a feasible point (a certificate, not a numerical failure)
INFEASIBLE_STATUSES = frozenset({"PrimalInfeasible", "AlmostPrimalInfeasible"})


@dataclass(frozen=True)
class SolveOutput:
    solution: LocalSolution
    pv: np.ndarray  # p_kw of every PV phase, then q_kvar, in the area's PV-phase order
    gradient: np.ndarray | None = None  # ALADIN's answer (``solve(..., curvature=True)``), else None
    curvature: np.ndarray | None = None
    active_set: int = 0


class AreaWorker:
    """Holds one area's prepared problem."""

    def __init__(self) -> None:
        self.config: AreaConfig | None = None
        self.problem: AreaProblem | None = None
        self.period: int | None = None  # the operating period whose data the problem holds
        self.build_infeasible = False  # the last build failed because the area problem has no feasible point

    def build(self, payload: bytes) -> str | None:
        """Build the problem and solve it once (zero tau and lambda: the solver is set up and the
        problem known to solve before the agent reports ready); None on success or a one-line error
        (``build_infeasible`` then says whether the solver proved that the problem has no feasible point)."""
        self.build_infeasible = False
        try:
            config = parse_payload(payload)
            problem = build_problem(config)
            first = problem.solve(np.zeros(problem.n_shared), np.zeros(problem.n_shared))
        except Exception as exc:  # a bad configuration must not kill the agent
            return f"{type(exc).__name__}: {exc}".splitlines()[0]
        if first.status in INFEASIBLE_STATUSES:
            self.build_infeasible = True
            return f"the area problem has no feasible point (solver status {first.status})"
        if not first.ok:
            return f"the area problem does not solve (solver status {first.status})"
        self.config, self.problem = config, problem
        return None

    def update(self, payload: bytes) -> str | None:
        """Apply an operating period's data (a PeriodData payload) to the prepared problem, in place (no
        rebuild); None on success or a one-line error (the problem then keeps its previous data)."""
        try:
            self.apply(decode_period(payload))
        except Exception as exc:  # bad period data must not kill the agent
            return f"{type(exc).__name__}: {exc}".splitlines()[0]
        return None

    def apply(self, data: PeriodData) -> None:
        """Apply decoded period data (ValueError if it does not fit the configuration)."""
        if self.problem is None or self.config is None:
            raise ValueError("no area configuration to apply period data to")
        b_eq, lb, ub = data.apply(self.config.payload.qp)
        self.problem.update_data(b_eq=b_eq, lb=lb, ub=ub)
        self.period = data.period

    def solve(self, tau: np.ndarray, lam: np.ndarray, rho: np.ndarray | None = None, *,
              curvature: bool = False) -> SolveOutput:
        """One local solve; with ``curvature`` also ALADIN's answer (gradient, packed W, active-set digest)."""
        if self.problem is None:
            nan = LocalSolution(np.full(len(tau), np.nan), float("nan"), "NotConfigured", 0.0)
            return SolveOutput(nan, np.zeros(0))
        sol = self.problem.solve(tau, lam, rho)
        rows = self.problem.setpoints() if sol.ok else []
        pv = np.array([r[3] for r in rows] + [r[4] for r in rows], dtype=float)
        if curvature and sol.ok:
            gradient, packed, digest = condensed_answer(self.problem, tau, lam)
            return SolveOutput(sol, pv, gradient, packed, digest)
        return SolveOutput(sol, pv)
