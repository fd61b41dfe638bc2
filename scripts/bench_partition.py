"""Partition at scale: median wall time of ``partition_feeder`` at 10, 20 and 50 areas, with and
without size balancing, on a synthetic 5000-bus radial feeder (and IEEE 9500 if its feeder file
exists), with the area sizes (min / median / max) of each result.

Usage: python scripts/bench_partition.py [--buses 5000] [--runs 5] [--areas 10,20,50] [--balance 2.0]
                                        [--feeder FILE ...]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from extods.feeder.model import Feeder, load_feeder
from extods.feeder.synthetic import random_radial_feeder
from extods.partition import partition_feeder

ROOT = Path(__file__).resolve().parents[1]
IEEE9500 = ROOT / "feeders" / "ieee9500.json.gz"


def bench(feeder: Feeder, n_areas: int, balance: float | None, runs: int) -> tuple[float, float, tuple[int, ...]]:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        part = partition_feeder(feeder, n_areas, balance=balance)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), max(times), part.sizes()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--buses", type=int, default=5000)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--areas", default="10,20,50")
    parser.add_argument("--balance", type=float, default=2.0)
    parser.add_argument("--feeder", action="append", default=[], help="also this feeder file (repeatable)")
    args = parser.parse_args()
    feeders = [random_radial_feeder(args.buses, seed=1)]
    for path in [*([IEEE9500] if IEEE9500.exists() else []), *map(Path, args.feeder)]:
        feeders.append(load_feeder(path))
    print(f"{'feeder':>14} {'buses':>6} {'areas':>5} {'balance':>7} {'median s':>9} {'max s':>7}"
          f" {'min':>5} {'median':>6} {'max':>5} {'max/min':>7}")
    for feeder in feeders:
        for n in (int(x) for x in args.areas.split(",")):
            for balance in (None, args.balance):
                med, worst, sizes = bench(feeder, n, balance, args.runs)
                s = sorted(sizes)
                print(f"{feeder.name:>14} {len(feeder.buses):6d} {n:5d} {balance or '-':>7} {med:9.3f} {worst:7.3f}"
                      f" {s[0]:5d} {s[len(s) // 2]:6d} {s[-1]:5d} {s[-1] / s[0]:7.2f}", flush=True)


if __name__ == "__main__":
    main()
