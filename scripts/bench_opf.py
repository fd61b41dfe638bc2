"""Median centralized OPF time on the default IEEE 123 case (cvxpy + Clarabel), several runs.

Reports the whole call (build the cvxpy problem, canonicalise, solve) and Clarabel's own solve time.
Usage: python scripts/bench_opf.py [--config FILE] [--runs N]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import cvxpy as cp

from extods.config import load_config
from extods.model.centralized import cvxpy_problem, solve_centralized
from extods.model.lindist import build_model
from extods.model.qp import opf_qp

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "ieee123_5area.toml"))
    parser.add_argument("--runs", type=int, default=15)
    args = parser.parse_args()
    cfg = load_config(args.config)
    feeder = cfg.load_case_feeder()
    limits = cfg.opf.limits
    solve_centralized(feeder, limits)  # warm-up: imports, first canonicalisation
    total, solver = [], []
    for _ in range(args.runs):
        t = time.perf_counter()
        qp = opf_qp(build_model(feeder), limits)
        problem, _ = cvxpy_problem(qp)
        problem.solve(solver=cp.CLARABEL)
        total.append(time.perf_counter() - t)
        solver.append(problem.solver_stats.solve_time)
    print(f"centralized OPF on {feeder.name} ({len(feeder.buses)} buses, {len(feeder.pvs)} PV units),"
          f" {args.runs} runs:")
    print(f"  build + solve median {1000 * statistics.median(total):.1f} ms (min {1000 * min(total):.1f})")
    print(f"  Clarabel solve median {1000 * statistics.median(solver):.1f} ms")
    print(f"  objective {problem.value:.6g}, status {problem.status}")


if __name__ == "__main__":
    main()
