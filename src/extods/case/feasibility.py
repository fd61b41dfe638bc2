"""Before iterating: does the case have a feasible point at all? (issue 19 item 5)

The test is the centralized OPF of the whole feeder (``PreparedCase.centralized``): the distributed
problem is the same QP split into areas, so when the centralized one has no feasible point no method's
iterations can find one. It is sound (one convex QP, the solver's own infeasibility certificate) and
costs nothing extra: every run solves it anyway for summary.json's ``centralized_objective``, and the
check only moves that solve before the first broadcast. When it is infeasible, ``model.feasibility``
names the voltage limit that cannot be met. A solver failure that is not an infeasibility certificate
is not called infeasible: the run goes on as before.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from extods.case.config import stopping_rule_of
from extods.case.prepared import PreparedCase
from extods.protocol.recorder import INFEASIBLE


@dataclass(frozen=True)
class CaseInfeasible:
    """Why a case cannot be solved: the one-line ``message`` and the diagnosis behind it (or None)."""

    message: str
    detail: dict[str, Any] | None


def case_infeasibility(case: PreparedCase) -> CaseInfeasible | None:
    """None when the case's centralized OPF has a feasible point (or failed without saying it has none)."""
    from extods.model.feasibility import INFEASIBLE_STATUSES, diagnose  # cvxpy: server side only

    central = case.centralized
    if central.status not in INFEASIBLE_STATUSES:
        return None
    found = diagnose(case.feeder, case.limits, losses=case.losses or "auto")
    name = case.config.name
    if found is None:
        return CaseInfeasible(f"{name}: the centralized OPF has no feasible point (solver status {central.status})",
                              None)
    return CaseInfeasible(f"{name}: {found.message}", found.as_dict())


def infeasible_summary(mode: str, case: PreparedCase, policy: dict[str, Any], why: CaseInfeasible, *,
                       seed: int | None = None, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """summary.json of a run that ended before iterating because the case has no feasible point."""
    summary: dict[str, Any] = {
        "mode": mode, "case": case.config.name, **stopping_rule_of(case.config).summary_keys(),
        "seed": seed, "policy": policy, "algorithm": case.config.dopf.algorithm,
        "status": INFEASIBLE, "message": why.message, "converged": False, "iterations": 0,
        "total_time_s": 0.0, "objective": None, "centralized_objective": None,
        "infeasibility": why.detail,
        "areas": [{"area": a.area, "buses": len(a.buses), "pvs": len(a.pvs)} for a in case.partition.areas],
    }
    summary.update(extra or {})
    return summary
