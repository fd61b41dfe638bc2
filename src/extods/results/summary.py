"""summary.json of a run, built from the coordinator's state (the same for sim and live)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from extods.protocol.coordinator import CoordinatorMachine


def _mean(values: list[float]) -> float:
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def build_summary(
    *,
    mode: str,
    machine: CoordinatorMachine,
    total_time_s: float,
    t_cc_s: list[float],
    area_sizes: Mapping[int, tuple[int, int]],
    centralized_objective: float | None,
    iterations_start_s: float | None = None,
    setpoint_gaps: Mapping[str, float | None] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The run's summary; ``area_sizes[a] = (buses, pvs)``.

    ``iterations_start_s``: when the first broadcast went out, on the clock the impairment schedules run
    on (seconds since the run started), so that figures can line degraded intervals up with iterations.
    """
    outcome = machine.outcome
    iterations = outcome.iterations if outcome else machine.k + 1
    agents_objective = float(sum(s.objective for s in machine.areas.values())) if iterations else float("nan")
    report = machine.final_report  # the coordinator's own power flow at the final setpoints
    objective = report.objective if report is not None else agents_objective
    gap = None
    if centralized_objective is not None and np.isfinite(objective) and centralized_objective != 0:
        gap = (objective - centralized_objective) / abs(centralized_objective)
    areas = []
    for a, s in sorted(machine.areas.items()):
        buses, pvs = area_sizes.get(a, (0, 0))
        areas.append(
            {
                "area": a,
                "buses": buses,
                "pvs": pvs,
                "lu_percent": 100.0 * s.on_time / iterations if iterations else 0.0,
                "rtt_mean_s": _mean(s.rtt),
                "t_lo_mean_s": _mean(s.t_lo),
                "d_mean_s": _mean(s.d),
                "agent_hold_mean_s": _mean(s.hold),
                "late": s.late,
                "lost": s.lost,
                "implausible": s.implausible,
                "solve_failed": s.failed,
                "rebroadcasts": s.rebroadcasts,
                "delay_samples_skipped": s.ambiguous,
                "clock_offset_s": s.offset.offset_s,
            }
        )
    # the paper's RTT_max and Tlo_max: the averages of the area with the largest mean D
    measured = [x for x in areas if np.isfinite(x["d_mean_s"])]
    slowest = max(measured, key=lambda x: x["d_mean_s"]) if measured else None
    summary: dict[str, Any] = {
        "mode": mode,
        "policy": machine.policy.describe(),
        "status": outcome.status if outcome else "incomplete",
        "message": outcome.message if outcome else "",
        "converged": bool(outcome and outcome.status == "converged"),
        "iterations": iterations,
        "total_time_s": total_time_s,
        "objective": objective,
        "objective_source": "recomputed" if report is not None else "agents",
        "agents_objective": agents_objective,
        "v_min_pu": report.v_min_pu if report is not None else None,
        "v_max_pu": report.v_max_pu if report is not None else None,
        "final_check": report.as_dict() if report is not None else None,
        "centralized_objective": centralized_objective,
        "objective_gap_rel": gap,
        **dict(setpoint_gaps or {"setpoint_gap_kw": None}),
        "admm": machine.consensus.describe(),
        "max_primal_residual": machine.residuals.primal,
        "max_dual_residual": machine.residuals.dual,
        "epsilon": machine.settings.epsilon,
        "rebroadcast": machine.settings.rebroadcast,
        "rebroadcasting": machine.rebroadcasting,
        "iterations_start_s": iterations_start_s,
        "t_cc_mean_s": _mean(t_cc_s),
        "slowest_area": slowest["area"] if slowest else None,
        "rtt_max_s": slowest["rtt_mean_s"] if slowest else None,
        "t_lo_max_s": slowest["t_lo_mean_s"] if slowest else None,
        "areas": areas,
        "coordinator_counters": dict(machine.counters),
    }
    if extra:
        summary.update(extra)
    return summary
