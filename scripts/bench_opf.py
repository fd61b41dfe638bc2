"""Median times of the model pipeline at two scales: IEEE 123 (the default case) and IEEE 9500, in one run.

For each feeder: import from OpenDSS (``import_dss``), build the LinDist3Flow model (loss terms included,
computed at every build: nothing is cached), the power flow (``solve_powerflow`` in-process, and the whole
``extods powerflow`` command as a subprocess: start-up, reading the feeder file, writing the CSV), and the
centralized OPF (build + cvxpy + Clarabel; Clarabel's own solve time separately) on the case's PV units.
Wall-clock medians are printed with the process CPU time beside them (the machine may be shared).

Usage: python scripts/bench_opf.py [--config FILE] [--large-config FILE] [--src DIR] [--runs N] [--large-runs N]

The IEEE 9500 part needs feeders/ieee9500.json.gz (committed; ``python scripts/import_feeders.py --only ieee9500``) and
the reference models under --src (default ../shared/feeders-src beside the repository); it is skipped with
a note when either is missing.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import cvxpy as cp

from extods.case.config import load_config
from extods.feeder.dss import import_dss
from extods.model import lindist
from extods.model.centralized import cvxpy_problem, solve_centralized
from extods.model.qp import opf_qp

ROOT = Path(__file__).resolve().parents[1]
SOURCES = {"ieee123": ("ieee123/IEEE123Master.dss", ("sw7", "sw8")),
           "ieee9500": ("ieee9500/Master-unbal-initial-config.dss", ())}


def timed(fn: Callable[[], object], runs: int) -> tuple[float, float, object]:
    """(median wall s, median CPU s, last result) of ``runs`` calls."""
    wall, cpu, out = [], [], None
    for _ in range(runs):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return statistics.median(wall), statistics.median(cpu), out


def bench(config: Path, src: Path, runs: int) -> None:
    cfg = load_config(config)
    feeder = cfg.load_case_feeder()
    key = Path(cfg.feeder).name.split(".")[0]  # ieee9500.json.gz -> ieee9500
    n_nodes = sum(len(b.phases) for b in feeder.buses)
    print(f"{cfg.name}: {len(feeder.buses)} buses, {n_nodes} nodes, {len(feeder.pvs)} PV units, {runs} runs")
    rows: list[tuple[str, float, float]] = []
    if key in SOURCES and (src / SOURCES[key][0]).is_file():
        master, opened = SOURCES[key]

        def do_import() -> object:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return import_dss(src / master, open_switches=opened)

        wall, cpu, _ = timed(do_import, runs)
        rows.append(("import_dss (OpenDSS compile + solve + read)", wall, cpu))
    else:
        print(f"  (import skipped: no {src / SOURCES.get(key, ('?',))[0]})")

    wall, cpu, _ = timed(lambda: lindist.build_model(feeder), runs)
    rows.append(("LinDist3Flow model build (with loss terms)", wall, cpu))
    losses = lindist.loss_terms(feeder)
    wall, cpu, _ = timed(lambda: lindist.solve_powerflow(feeder, losses=losses), runs)
    rows.append(("power flow in-process (build with given losses, solve)", wall, cpu))
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "extods.cli.main", "powerflow", "--config", str(config),
               "--out", str(Path(tmp) / "v.csv")]
        walls, cpus = [], []
        for _ in range(runs):
            t, c = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
            subprocess.run(cmd, check=True, capture_output=True)
            walls.append(time.perf_counter() - t)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpus.append(after.ru_utime + after.ru_stime - c.ru_utime - c.ru_stime)
        rows.append(("`extods powerflow` command (subprocess)", statistics.median(walls), statistics.median(cpus)))
    limits = cfg.opf.limits
    solve_centralized(feeder, limits)  # warm-up: imports, first canonicalisation
    solver: list[float] = []

    def opf() -> object:
        qp = opf_qp(lindist.build_model(feeder), limits)
        problem, _ = cvxpy_problem(qp)
        problem.solve(solver=cp.CLARABEL)
        solver.append(problem.solver_stats.solve_time)
        return problem

    wall, cpu, problem = timed(opf, runs)
    rows.append(("centralized OPF (build + cvxpy + Clarabel)", wall, cpu))
    rows.append(("  of which Clarabel's solve", statistics.median(solver), float("nan")))
    for label, wall, cpu in rows:
        cpu_text = f"cpu {cpu:7.3f} s" if cpu == cpu else ""
        print(f"  {label:<55s} {wall:8.3f} s   {cpu_text}")
    print(f"  OPF objective {problem.value:.6g}, status {problem.status}")  # type: ignore[attr-defined]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "ieee123_5area.toml")
    parser.add_argument("--large-config", type=Path, default=ROOT / "configs" / "ieee9500_20area.toml")
    parser.add_argument("--src", type=Path, default=ROOT.parent / "shared" / "feeders-src")
    parser.add_argument("--runs", type=int, default=15)
    parser.add_argument("--large-runs", type=int, default=5)
    args = parser.parse_args()
    bench(args.config, args.src, args.runs)
    large = load_config(args.large_config)
    if large.feeder_path.is_file():
        bench(args.large_config, args.src, args.large_runs)
    else:
        print(f"{large.name}: skipped, no {large.feeder_path} (`{large.feeder_made_by}` writes it)")


if __name__ == "__main__":
    main()
