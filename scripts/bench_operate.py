"""A simulated day of continuous operation per case: wall time, warm against cold start, the strategies.

    python scripts/bench_operate.py [--configs configs/smartds_4area.toml,configs/ieee123_5area_day.toml]
                                    [--periods 96] [--out DIR]

For each config: the day warm-started (with the OpenDSS check and the baselines, as ``extods operate``
runs it; its wall time is the figure of the issue's 2-minute target) and the same day cold (iterations
only). Prints one table row per case; the folders stay in ``--out`` (a temporary folder by default).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from extods.case.config import load_config
from extods.case.prepared import prepare_case
from extods.operation.loop import DaySettings, OperationDay
from extods.policy import make_policy
from extods.runtime.sim_day import run_sim_day

ROOT = Path(__file__).resolve().parents[1]


def day(cfg_path: Path, periods: int, out: Path, *, cold: bool) -> tuple[float, dict, OperationDay]:
    cfg = load_config(cfg_path)
    case = prepare_case(cfg)
    settings = DaySettings.from_section(cfg.operation, periods=periods, cold=cold)
    if cold:
        settings = DaySettings(**{**settings.__dict__, "baselines": False, "reference": False})
    d = OperationDay(case, settings, ac=not cold)
    policy = make_policy(cfg.policy.name, **cfg.policy.params())
    start = time.perf_counter()
    summary = run_sim_day(case, policy, d, out_dir=out, plots=False, seed=cfg.seed)
    return time.perf_counter() - start, summary, d


def _three(strategies: dict, key: str) -> str:
    return " / ".join(f"{strategies[s][key]:.5g}" if strategies.get(s, {}).get(key) is not None else "-"
                      for s in ("no-control", "volt-var", "dopf"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="configs/smartds_4area.toml,configs/ieee123_5area_day.toml")
    ap.add_argument("--periods", type=int, default=96)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench-operate-"))
    print("| case | periods | wall s (warm, with AC) | converged | iterations first / median warm / median cold | "
          "ratio | node-periods outside: none / Volt-VAR / DOPF | objective: none / Volt-VAR / DOPF |")
    print("| --- | ---: | ---: | ---: | --- | ---: | --- | --- |")
    for name in args.configs.split(","):
        path = Path(name) if Path(name).is_absolute() else ROOT / name
        if not path.is_file():
            print(f"| {path.stem} | - | missing config | | | | | |")
            continue
        wall, warm, _ = day(path, args.periods, out / path.stem / "warm", cold=False)
        _, cold, _ = day(path, args.periods, out / path.stem / "cold", cold=True)
        ws, cs = warm["warm_start"], cold["warm_start"]
        # with one period there is no "after the first": the medians are None
        wm, cm = (float("nan") if v is None else float(v) for v in (ws["iterations_median"], cs["iterations_median"]))
        ratio = wm / cm if cm else float("nan")
        st = warm["strategies"]
        print(f"| {path.stem} | {warm['periods_run']} | {wall:.1f} | {warm['converged_periods']} | "
              f"{ws['iterations_first']} / {wm:g} / {cm:g} | {ratio:.3f} | "
              f"{_three(st, 'node_periods_outside')} | {_three(st, 'objective')} |", flush=True)
    print(f"folders: {out}")


if __name__ == "__main__":
    main()
