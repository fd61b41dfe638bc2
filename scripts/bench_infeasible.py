"""How soon an infeasible case is said to be one: the pre-iteration check against what it replaces, in one run.

IEEE 13 at v_max 1.05 in 3 areas (``extods sim --feeder feeders/ieee13.json --areas 3``): median wall time of
the check (``case_infeasibility``: the centralized OPF, then the diagnosis) against the simulated run it
replaces (the same case with the check skipped: ADMM until max_iter). And what the check costs a feasible
case: the centralized OPF alone, which every run solves anyway for summary.json's benchmark (IEEE 13 at
v_max 1.06, the default IEEE 123 case).

Usage: python scripts/bench_infeasible.py [--runs N] [--max-iter N]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import extods.sim.runner as runner
from extods.case.config import default_config_for_feeder, load_config
from extods.case.feasibility import case_infeasibility
from extods.case.prepared import PreparedCase, prepare_case
from extods.policy import make_policy

ROOT = Path(__file__).resolve().parents[1]


def median_s(fn: Callable[[], object], runs: int) -> float:
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def fresh(make: Callable[[], PreparedCase]) -> Callable[[], object]:
    """The check on a freshly prepared case (the centralized OPF is cached on a case)."""
    def run() -> object:
        return case_infeasibility(make())
    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--max-iter", type=int, default=1000, help="the skipped-check run's iteration limit")
    args = parser.parse_args()
    ieee13 = default_config_for_feeder(str(ROOT / "feeders" / "ieee13.json"), areas=3)
    ieee13 = ieee13.model_copy(update={"admm": ieee13.admm.model_copy(update={"max_iter": args.max_iter})})
    feasible13 = ieee13.model_copy(update={"opf": ieee13.opf.model_copy(update={"v_max_pu": 1.06})})
    ieee123 = load_config(ROOT / "configs" / "ieee123_5area.toml")

    cases = {"ieee13-3 v_max 1.05": ieee13, "ieee13-3 v_max 1.06": feasible13, "ieee123-5": ieee123}
    prepared = {name: prepare_case(cfg) for name, cfg in cases.items()}
    print(f"{'case':22s} {'prepare s':>10} {'check s':>9}  result")
    for name, cfg in cases.items():
        prep = median_s(lambda cfg=cfg: prepare_case(cfg), args.runs)
        total = median_s(fresh(lambda cfg=cfg: prepare_case(cfg)), args.runs)
        why = case_infeasibility(prepared[name])
        print(f"{name:22s} {prep:10.3f} {total - prep:9.3f}  {why.message if why else 'feasible'}")

    original = runner.case_infeasibility
    runner.case_infeasibility = lambda case: None  # the run as it was: no check
    try:
        start = time.perf_counter()
        summary = runner.Simulation(prepare_case(ieee13), make_policy("wait-all")).run()
        skipped_s = time.perf_counter() - start
    finally:
        runner.case_infeasibility = original
    print(f"ieee13-3 v_max 1.05 without the check: {summary['status']} after {summary['iterations']} iterations, "
          f"{skipped_s:.2f} s (one run)")


if __name__ == "__main__":
    main()
