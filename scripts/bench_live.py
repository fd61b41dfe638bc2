"""Benchmark of the live runtime on this machine: coordinator in-process, one agent process per area, UDP loopback.

Usage: python scripts/bench_live.py [--config FILE] [--runs N] [--out DIR] [--impairment FILE] [--policy P]

Default: the repository's default case (configs/ieee123_5area.toml), no impairment, wait-all. Prints
per run and as medians over runs: T(k), max over areas of D(A,k), Tcc, the coordinator's overhead
T(k) - max D(A,k) (all medians over iterations), the datagram sizes per area and direction, and per agent
process its peak RSS and its start-up time to the first registration (process start -> area built).
"""

from __future__ import annotations

import argparse
import csv
import re
import statistics
import sys
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO / "configs" / "ieee123_5area.toml"
REGISTERED = re.compile(r"area (\d+): registered with .*?, ([0-9.]+) s after process start")
PEAK_RSS = re.compile(r"peak RSS ([0-9.]+) MiB")


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def iteration_stats(out: Path) -> dict[str, float]:
    """Medians over iterations of T(k), max_A D(A,k), Tcc and T(k) - max_A D(A,k), seconds."""
    with open(out / "iterations.csv", newline="", encoding="utf-8") as f:
        its = {int(r["k"]): r for r in csv.DictReader(f)}
    d_max: dict[int, float] = defaultdict(float)
    with open(out / "area_iterations.csv", newline="", encoding="utf-8") as f:
        for r in csv.DictReader(f):
            if r["outcome"] == "on_time" and r["d_s"]:
                d_max[int(r["k"])] = max(d_max[int(r["k"])], float(r["d_s"]))
    t_k = [float(r["t_k_s"]) for r in its.values()]
    t_cc = [float(r["t_cc_s"]) for r in its.values()]
    overhead = [float(its[k]["t_k_s"]) - d for k, d in d_max.items() if k in its]
    return {"t_k_s": _median(t_k), "d_max_s": _median(list(d_max.values())), "t_cc_s": _median(t_cc),
            "overhead_s": _median(overhead), "iterations": float(len(its))}


def agent_stats(run: Any) -> dict[int, dict[str, float | None]]:
    """Per area: the agent's peak RSS (MiB, VmHWM as it reports on exit) and its start-up time to registration."""
    out: dict[int, dict[str, float | None]] = {}
    for area, child in sorted(run.agents.children.items()):
        startup = None
        for m in REGISTERED.finditer(child.log_text()):
            if int(m.group(1)) == area:
                startup = float(m.group(2))
                break
        # the agent's own VmHWM: wait4's ru_maxrss of a child also counts the parent's pages at fork time
        found = PEAK_RSS.search(child.log_text())
        rss = float(found.group(1)) if found else None
        out[area] = {"peak_rss_mib": rss, "startup_s": startup}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="case config (default: %(default)s)")
    p.add_argument("--areas", type=int, help="number of areas (default: the config's)")
    p.add_argument("--policy", default="wait-all", help="threshold policy (default: wait-all)")
    p.add_argument("--impairment", help="impairment TOML (default: none)")
    p.add_argument("--runs", type=int, default=1, help="repetitions (default 1)")
    p.add_argument("--out", help="folder for the runs' results (default: a temporary folder)")
    args = p.parse_args(argv)

    from extods.cli.coordinator import prepare_live
    from extods.cli.run_cmds import run_local
    from extods.net.loop import loop_name

    ns = argparse.Namespace(config=args.config, feeder=None, areas=args.areas, policy=args.policy, threshold=None,
                            impairment=args.impairment, seed=None, max_time=None)
    base = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="extods-bench-"))
    rows: list[dict[str, float]] = []
    agents: dict[int, list[dict[str, float | None]]] = defaultdict(list)
    sizes: dict[str, dict[str, tuple[int, int]]] = {}
    summary: dict[str, Any] = {}
    for i in range(args.runs):
        setup = prepare_live(ns)  # a fresh policy and case state per run
        run = run_local(setup, base / f"run-{i + 1}")
        summary = run.summary
        if not summary["converged"]:
            print(f"run {i + 1}: {summary['status']} ({summary.get('message', '')})", file=sys.stderr)
        stats = iteration_stats(run.out)
        rows.append(stats)
        for a, st in agent_stats(run).items():
            agents[a].append(st)
        for a, d in summary["packet_bytes_by_area"].items():
            cur = sizes.setdefault(a, {})
            for direction in ("downlink", "uplink"):
                lo, hi = d[direction]["min_bytes"], d[direction]["max_bytes"]
                old = cur.get(direction)
                cur[direction] = (lo, hi) if old is None else (min(old[0], lo), max(old[1], hi))
        print(f"run {i + 1}: {summary['status']} after {summary['iterations']} iterations, "
              f"T = {summary['total_time_s']:.3f} s, median T(k) {1000 * stats['t_k_s']:.2f} ms -> {run.out}")

    med = {k: _median([r[k] for r in rows]) for k in rows[0]}
    print()
    print(f"case {summary.get('case')}, {len(agents)} areas, policy {args.policy}, "
          f"impairment {args.impairment or 'none'}, event loop {loop_name()}, {args.runs} run(s)")
    print(f"  iterations                          {med['iterations']:.0f}")
    print(f"  median T(k)                         {1000 * med['t_k_s']:8.3f} ms")
    print(f"  median max_A D(A,k)                 {1000 * med['d_max_s']:8.3f} ms")
    print(f"  median Tcc                          {1000 * med['t_cc_s']:8.3f} ms")
    print(f"  median T(k) - max_A D(A,k)          {1000 * med['overhead_s']:8.3f} ms  (coordinator overhead)")
    print()
    print("  area  downlink bytes  uplink bytes   peak RSS   start-up to registration")
    for a in sorted(agents):
        rss = [x["peak_rss_mib"] for x in agents[a] if x["peak_rss_mib"] is not None]
        start = [x["startup_s"] for x in agents[a] if x["startup_s"] is not None]
        down, up = sizes.get(str(a), {}).get("downlink", (0, 0)), sizes.get(str(a), {}).get("uplink", (0, 0))
        rss_txt = f"{_median(rss):6.1f} MiB" if rss else "      n/a"
        start_txt = f"{_median(start):6.3f} s" if start else "n/a"
        print(f"  {a:4d}  {down[0]:5d}..{down[1]:<6d}  {up[0]:5d}..{up[1]:<6d}  {rss_txt}   {start_txt}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
