"""A simulated day per OPF objective: what the DOPF curtails, moves and leaves outside the band, and its gap.

    python scripts/bench_objectives.py [--config configs/ieee123_5area_day.toml] [--objectives voltage,band]
                                       [--periods 96] [--start 2024-06-21T00:00:00] [--out DIR]

For each objective (``[opf] objective``, docs/model.md "Objectives") the day runs as ``extods operate --mode
sim`` does (OpenDSS check of every period, both baselines). One row per objective: the DOPF's curtailed
energy in kWh and as % of the day's available PV energy (sum over the periods of every unit's available
power x the period), its reactive energy, node-periods outside the band in OpenDSS, the largest
``band_violation_pu`` and the per-period gap |objective - centralized| / |centralized| (median, max); then
the baselines once. The folders stay in ``--out`` (a temporary folder by default).
"""

from __future__ import annotations

import argparse
import csv
import statistics
import tempfile
from dataclasses import replace
from datetime import datetime
from pathlib import Path

from extods.case.config import load_config, with_objective
from extods.case.prepared import prepare_case
from extods.operation.loop import DaySettings, OperationDay
from extods.operation.profiles import apply_inputs
from extods.policy import make_policy
from extods.runtime.sim_day import run_sim_day

ROOT = Path(__file__).resolve().parents[1]


def available_kwh(day: OperationDay, periods: int) -> float:
    """The day's available PV energy: every unit's available power in each period x the period (kWh)."""
    hours = day.settings.period_s / 3600.0
    return sum(sum(pv.kw_available for pv in apply_inputs(day.case.feeder, day.source.inputs(p)).pvs) * hours
               for p in range(periods))


def gaps(periods_csv: Path) -> list[float]:
    with periods_csv.open(encoding="utf-8") as fh:
        rows = [r for r in csv.DictReader(fh) if r["objective"] and r["centralized_objective"]]
    return [abs(float(r["objective"]) - float(r["centralized_objective"])) / abs(float(r["centralized_objective"]))
            for r in rows]


def worst_violation(periods_csv: Path) -> float:
    with periods_csv.open(encoding="utf-8") as fh:
        return max((float(r["band_violation_pu"]) for r in csv.DictReader(fh) if r["band_violation_pu"]),
                   default=float("nan"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "ieee123_5area_day.toml"))
    ap.add_argument("--objectives", default="voltage,band")
    ap.add_argument("--periods", type=int, default=96)
    ap.add_argument("--start", type=datetime.fromisoformat, default=None)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_objectives_"))
    print("| objective | curtailed kWh | % of available | reactive kvarh | node-periods outside | "
          "band_violation_pu max | gap median | gap max |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    baselines = None
    for name in args.objectives.split(","):
        cfg = with_objective(load_config(args.config), name)
        case = prepare_case(cfg)
        settings = DaySettings.from_section(cfg.operation, periods=args.periods, start=args.start)
        day = OperationDay(case, replace(settings, baselines=baselines is None))
        policy = make_policy(cfg.policy.name, **cfg.policy.params())
        summary = run_sim_day(case, policy, day, out_dir=out / name, plots=False, seed=cfg.seed)
        avail = available_kwh(day, args.periods)
        dopf = summary["strategies"]["dopf"]
        g = gaps(out / name / "periods.csv")
        print(f"| {name} | {dopf['curtailed_kwh']:.1f} | {100 * dopf['curtailed_kwh'] / avail:.2f} | "
              f"{dopf['reactive_kvarh']:.0f} | {dopf['node_periods_outside']} | "
              f"{worst_violation(out / name / 'periods.csv'):.2g} | {statistics.median(g):.2g} | {max(g):.2g} |")
        baselines = baselines or {k: v for k, v in summary["strategies"].items() if k != "dopf"}
    for name, m in (baselines or {}).items():
        print(f"| ({name}) | {m['curtailed_kwh']:.1f} | {100 * m['curtailed_kwh'] / avail:.2f} | "
              f"{m['reactive_kvarh']:.0f} | {m['node_periods_outside']} | | | |")
    print(f"available PV energy {avail:.0f} kWh; folders in {out}")


if __name__ == "__main__":
    main()
