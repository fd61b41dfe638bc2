"""One day of the baselines in OpenDSS (no control, IEEE 1547 Volt-VAR, Volt-VAR + Volt-Watt, PF 0.95
absorbing) for a case, and the AC check's speed.

    python scripts/run_baselines.py --config configs/ieee123_5area_day.toml [--periods 96]
        [--strategies no-control,volt-var,volt-watt,pf-0.95-absorbing] [--out FILE.json]

Loads and PV availability per period come from the case's ``[operation]`` table (its profiles, start and
period; defaults when the case has none: the feeder's own load shapes). Prints the day's metrics per
strategy (docs/operation.md, "Baselines") and the time of one ``ACChecker.solve`` per strategy: the median
over the day's periods (wall clock and process CPU time), and the one-off compile. ``--out`` also writes the
metrics with their per-period values as JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from extods.case.config import load_config
from extods.operation.ac_check import ACChecker
from extods.operation.baselines import BASELINES
from extods.operation.metrics import TapCounter, day_metrics, period_metrics
from extods.operation.profiles import ProfileSource


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, type=Path, help="case config (TOML)")
    parser.add_argument("--periods", type=int, default=None, help="periods to run (default: [operation] periods)")
    parser.add_argument("--strategies", default=",".join(BASELINES), help="comma-separated baselines to run")
    parser.add_argument("--out", type=Path, default=None, help="write the metrics as JSON here")
    args = parser.parse_args(argv)

    cfg = load_config(args.config)
    feeder = cfg.load_case_feeder()
    op = cfg.operation
    periods = args.periods or op.periods
    source = ProfileSource(feeder, op.profiles, base_dir=cfg.base_dir, start=op.start, period_s=op.period_s)
    t0, c0 = time.perf_counter(), time.process_time()
    checker = ACChecker(feeder, v_band_pu=(cfg.opf.v_min_pu, cfg.opf.v_max_pu))
    compile_s, compile_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    inputs = [source.inputs(k) for k in range(periods)]
    print(f"{cfg.name}: {len(feeder.buses)} buses, {len(feeder.pvs)} PV units, {periods} periods of "
          f"{op.period_s:g} s from {op.start.isoformat()}; sources {sorted(set(inputs[0].sources.values()))}")
    print(f"  ACChecker compile (export + OpenDSS)  {compile_s:.3f} s   cpu {compile_cpu_s:.3f} s")
    results = {}
    taps = TapCounter(checker.initial_tap_ratios_pu)
    for strategy in [s.strip() for s in args.strategies.split(",") if s.strip()]:
        rows, wall, cpu, iters = [], [], [], []
        for inp in inputs:
            t, c = time.perf_counter(), time.process_time()
            ac = checker.solve(inp, setpoints=None, strategy=strategy)  # type: ignore[arg-type]
            wall.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
            iters.append(ac.control_iterations)
            rows.append(period_metrics(ac, period=inp.period, period_s=inp.period_s,
                                       tap_operations=taps.operations(strategy, ac.tap_ratios_pu, ac.tap_steps_pu)))
        results[strategy] = day_metrics(strategy, rows)
        print(f"  ACChecker.solve {strategy:<17} median {statistics.median(wall) * 1e3:7.2f} ms   cpu "
              f"{statistics.median(cpu) * 1e3:7.2f} ms   max {max(wall) * 1e3:7.2f} ms   "
              f"control iterations median {statistics.median(iters):g}")
    print(f"  {'strategy':<18} {'node-periods out':>16} {'worst pu':>8} {'objective':>10} {'curtailed kWh':>14} "
          f"{'%':>6} {'reactive kvarh':>15} {'losses kWh':>11} {'taps':>5} {'v_min':>7} {'v_max':>7}")
    for name, m in results.items():
        pct = m.curtailed_percent
        print(f"  {name:<18} {m.node_periods_outside:>16d} {m.worst_violation_pu:>8.4f} {m.objective:>10.4f} "
              f"{m.curtailed_kwh:>14.1f} {'n/a' if pct is None else f'{pct:.2f}':>6} {m.reactive_kvarh:>15.1f} "
              f"{m.losses_kwh:>11.1f} {m.tap_operations if m.regulators else 'n/a':>5} {m.v_min_pu:>7.4f} "
              f"{m.v_max_pu:>7.4f}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({k: m.as_dict(per_period=True) for k, m in results.items()}, indent=1) + "\n")
        print(f"  wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
