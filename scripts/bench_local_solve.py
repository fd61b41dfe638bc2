"""Per area of the default case: median re-solve time of the prepared area QP (Clarabel data update)
against building and solving the same cvxpy problem from scratch, in one run.

Usage: python scripts/bench_local_solve.py [--config FILE] [--runs N]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import cvxpy as cp
import numpy as np

from extods.case.config import load_config
from extods.case.prepared import prepare_case
from extods.model.area import AreaProblem
from extods.model.centralized import cvxpy_problem

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "ieee123_5area.toml"))
    parser.add_argument("--runs", type=int, default=50)
    args = parser.parse_args()
    case = prepare_case(load_config(args.config))
    rng = np.random.default_rng(0)
    print(f"{'area':>4} {'buses':>5} {'vars':>5} {'shared':>6} {'re-solve ms':>12} {'scratch ms':>11} {'ratio':>7}")
    for a, spec in sorted(case.specs.items()):
        problem = AreaProblem(case.feeder, buses=spec.buses, ghost_ties=spec.ghost_ties, root_tie=spec.root_tie,
                              shared_keys=spec.shared_keys, rho=case.config.admm.rho, limits=case.limits)
        inputs = []
        for _ in range(args.runs):
            tau = case.tau0[case.index[a]] * (1 + 0.01 * rng.standard_normal(problem.n_shared))
            inputs.append((tau, 0.05 * rng.standard_normal(problem.n_shared)))
        problem.solve(*inputs[0])  # warm-up
        fast = []
        for tau, lam in inputs:
            t = time.perf_counter()
            problem.solve(tau, lam)
            fast.append(time.perf_counter() - t)
        slow = []
        for tau, lam in inputs[: max(5, args.runs // 5)]:
            t = time.perf_counter()
            fresh, _ = cvxpy_problem(problem.admm_qp(tau, lam))
            fresh.solve(solver=cp.CLARABEL)
            slow.append(time.perf_counter() - t)
        f, s = statistics.median(fast), statistics.median(slow)
        print(f"{a:>4} {len(spec.buses):>5} {problem.model.n_vars:>5} {problem.n_shared:>6} {1000 * f:>12.3f}"
              f" {1000 * s:>11.2f} {s / f:>7.1f}")


if __name__ == "__main__":
    main()
