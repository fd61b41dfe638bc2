"""summary.json of a run, built from the coordinator's ``RunStatistics`` snapshot (the same for sim and live)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from extods.protocol.recorder import AreaStatistics, RunStatistics, mean_finite
from extods.protocol.status import RunStatus

# summary.json's ``clock_note``: what the run's clock source can tell about the split of RTT into dD and dU
CLOCK_NOTES = {
    "estimated": "dD and dU are not measured: they are split with an NTP-style clock offset estimate, which "
                 "two-way stamps give only up to the path asymmetry; per area each may be off by up to "
                 "dd_du_error_bound_s (in opposite directions). rtt, t_lo and d need no clock and are exact.",
    "system": "dD and dU are measured one way (t2 - t1, t4 - t3) on the agents' and the coordinator's own clocks, "
              "trusted to agree (GPS/PPS, PTP or the network's time): as exact as those clocks are; a per-area "
              "clock_offset_at_least_s above 0 shows clocks that do not. rtt, t_lo and d need no clock and are exact.",
}


def clock_keys(source: str, area: AreaStatistics) -> dict[str, Any]:
    """One area's clock entries of summary.json: the offset estimate's bound and what the split is worth."""
    offset, bound = area.clock_offset_s, area.clock_offset_bound_s
    at_least = None  # how far the agent's clock is off at least: |estimate| - bound, when that is above 0
    if offset is not None and bound is not None and np.isfinite(offset) and np.isfinite(bound):
        at_least = max(0.0, abs(offset) - bound)
    measured = source == "system"
    return {
        "clock_offset_bound_s": bound,
        "clock_offset_at_least_s": at_least,
        "dd_du_measured": measured,
        "dd_du_error_bound_s": None if measured else bound,
        "dd_mean_s": area.dd_mean_s if measured else None,
        "du_mean_s": area.du_mean_s if measured else None,
    }


def build_summary(
    *,
    mode: str,
    stats: RunStatistics,
    total_time_s: float,
    t_cc_s: list[float],
    area_sizes: Mapping[int, tuple[int, int]],
    centralized_objective: float | None,
    iterations_start_s: float | None = None,
    setpoint_gaps: Mapping[str, float | None] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The run's summary from ``stats`` (``CoordinatorMachine.statistics()``); ``area_sizes[a] = (buses, pvs)``.

    ``iterations_start_s``: when the first broadcast went out, on the clock the impairment schedules run
    on (seconds since the run started), so that figures can line degraded intervals up with iterations.
    """
    outcome = stats.outcome
    iterations = stats.iterations
    agents_objective = stats.agents_objective
    report = stats.final_report  # the coordinator's own power flow at the final setpoints
    objective = report.objective if report is not None else agents_objective
    gap = None
    if centralized_objective is not None and np.isfinite(objective) and centralized_objective != 0:
        gap = (objective - centralized_objective) / abs(centralized_objective)
    areas = []
    for s in sorted(stats.areas, key=lambda x: x.area):
        buses, pvs = area_sizes.get(s.area, (0, 0))
        areas.append(
            {
                "area": s.area,
                "buses": buses,
                "pvs": pvs,
                "lu_percent": 100.0 * s.on_time / iterations if iterations else 0.0,
                "rtt_mean_s": s.rtt_mean_s,
                "t_lo_mean_s": s.t_lo_mean_s,
                "d_mean_s": s.d_mean_s,
                "agent_hold_mean_s": s.agent_hold_mean_s,
                "late": s.late,
                "lost": s.lost,
                "implausible": s.implausible,
                "solve_failed": s.solve_failed,
                "rebroadcasts": s.rebroadcasts,
                "delay_samples_skipped": s.delay_samples_skipped,
                "clock_offset_s": s.clock_offset_s,
                **clock_keys(stats.clock_source, s),
            }
        )
    # the paper's RTT_max and Tlo_max: the averages of the area with the largest mean D
    measured = [x for x in areas if np.isfinite(x["d_mean_s"])]
    slowest = max(measured, key=lambda x: x["d_mean_s"]) if measured else None
    summary: dict[str, Any] = {
        "mode": mode,
        "policy": dict(stats.policy),
        "status": outcome.status if outcome else RunStatus.INCOMPLETE,
        "message": outcome.message if outcome else "",
        "converged": bool(outcome and outcome.status == RunStatus.CONVERGED),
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
        "algorithm": "aladin" if stats.admm.get("method") == "aladin" else "admm",
        "admm": dict(stats.admm),
        "max_primal_residual": stats.max_primal_residual,
        "max_dual_residual": stats.max_dual_residual,
        "epsilon": stats.epsilon,
        "rebroadcast": stats.rebroadcast,
        "rebroadcasting": stats.rebroadcasting,
        "iterations_start_s": iterations_start_s,
        "t_cc_mean_s": mean_finite(t_cc_s),
        "slowest_area": slowest["area"] if slowest else None,
        "rtt_max_s": slowest["rtt_mean_s"] if slowest else None,
        "t_lo_max_s": slowest["t_lo_mean_s"] if slowest else None,
        "clock_source": stats.clock_source,
        "clock_note": CLOCK_NOTES.get(stats.clock_source, ""),
        "areas": areas,
        "coordinator_counters": dict(stats.counters),
    }
    if extra:
        summary.update(extra)
    return summary
