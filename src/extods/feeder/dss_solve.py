"""OpenDSS power flow (the code lives in ``extods.feeder.dss``; this name is kept for callers)."""

from extods.feeder.dss.engine import MAX_CONTROL_ITER, NodeVoltages, dss_call, dss_engine, node_voltages_pu, one_line
from extods.feeder.dss.solve import DssSolveError, dss_solution_of, solve_dss

__all__ = [
    "MAX_CONTROL_ITER",
    "DssSolveError",
    "NodeVoltages",
    "dss_call",
    "dss_engine",
    "dss_solution_of",
    "node_voltages_pu",
    "one_line",
    "solve_dss",
]
