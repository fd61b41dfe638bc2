"""Time the paper's full static-threshold sweep in simulation.

Thresholds 0.10 .. 0.50 s (the paper's eight), five seeds each, under configs/impairments/paper-lte.toml,
plus the wait-all baseline: 45 runs in worker processes (--jobs 2 by default). Prints the wall time,
the per-run median wall time and the sweep's result (Thr*, the reduction against the baseline).
Target: <= 3 minutes on two free cores. The result folder is a temporary one unless --out is given
(a given --out is resumed, which times nothing: use a fresh folder).

    python scripts/bench_sim.py [--jobs 2] [--reps 5] [--out DIR]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "ieee123_5area.toml"
IMPAIRMENT = ROOT / "configs" / "impairments" / "paper-lte.toml"
THRESHOLDS = (0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.50)
TARGET_S = 180.0


def bench(out: Path, jobs: int, reps: int) -> int:
    from extods.experiments.executor import execute_tasks
    from extods.experiments.sweep import SweepSpec, aggregate_sweep, plan_sweep, write_sweep

    spec = SweepSpec(CONFIG, THRESHOLDS, reps=reps, impairment_path=IMPAIRMENT, baseline=True)
    tasks = plan_sweep(spec, out, base_seed=1)
    start = time.perf_counter()
    results = execute_tasks(tasks, root=out.resolve(), jobs=jobs, label="bench")
    wall_s = time.perf_counter() - start
    summary = aggregate_sweep(spec, results, base_seed=1)
    write_sweep(out, results, summary)

    executed = [r.wall_s for r in results if not r.reused]
    slow = [r.wall_s for r in results if not r.reused and r.summary and not r.summary["converged"]]
    print(f"{len(results)} runs ({len(executed)} executed) with --jobs {jobs}: wall {wall_s:.1f} s "
          f"(target <= {TARGET_S:.0f} s)")
    if executed:
        print(f"per run wall: median {statistics.median(executed):.2f} s, max {max(executed):.2f} s; "
              f"non-converging runs (1000 iterations) median "
              f"{statistics.median(slow) if slow else float('nan'):.2f} s")
    for x in summary["thresholds"]:
        print(f"  Thr {x['threshold_s']:.2f} s: converged {x['converged_reps']}/{reps}, "
              f"{x['iterations_mean']:.1f} iterations, T {x['total_time_s_mean']:.2f} s")
    b = summary["baseline"]
    print(f"  wait-all: converged {b['converged_reps']}/{reps}, {b['iterations_mean']:.1f} iterations, "
          f"T {b['total_time_s_mean']:.2f} ± {b['total_time_s_std']:.2f} s")
    thr = summary["thr_star_s"]
    red = summary["reduction_percent"]
    print(f"Thr* = {thr if thr is None else f'{thr:.2f} s'}, reduction vs wait-all "
          f"{'-' if red is None else f'{red:.2f} %'}; RTT_max {1000 * summary['rtt_max_s']:.1f} ms, "
          f"Tlo_max {1000 * summary['t_lo_max_s']:.1f} ms -> {out}")
    return 0 if not summary["failed_runs"] else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--reps", type=int, default=5, help="seeds per threshold (default 5)")
    p.add_argument("--out", help="result folder (default: a temporary folder, removed afterwards)")
    args = p.parse_args(argv)
    if args.out:
        return bench(Path(args.out), args.jobs, args.reps)
    with tempfile.TemporaryDirectory(prefix="extods-bench-sim-") as tmp:
        return bench(Path(tmp), args.jobs, args.reps)


if __name__ == "__main__":  # the guard matters: worker processes are spawned and import this file
    sys.exit(main())
