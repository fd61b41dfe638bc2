"""Compare the ADMM methods on several cases: iterations, objective gap, setpoint gap (docs/admm.md).

Cases: IEEE 123 in 5 areas (configs/ieee123_5area.toml), IEEE 13 in 3, IEEE 34 Mod 2 in 3 and 5, and every
further case config in configs/ whose centralized OPF solves. A feeder without PV units gets synthetic
ones (three-phase units at the lowest-voltage three-phase buses, together 60 % of the load's kVA; IEEE 13
also needs v_max 1.06 pu: its regulated bus sits at 1.056 pu whatever the PV do). IEEE 34 Mod 2 is read
from feeders/ieee34*.json if there, else imported from --ieee34-dss into the output folder.

Methods: paper (plain, one rho = 50 pu, the paper's stopping rule at the case's power base), plain-tuned
(plain with the physical stopping rule, the best of rho in {5, 50, 500} pu x base in {1, 10} MVA under
wait-all), plain (physical rule and per-quantity rho), relaxed (plain with over-relaxation alpha = 1.6),
adaptive, accelerated (Anderson), robust (adaptive-accelerated: the default), robust-relaxed (with
alpha = 1.6), and under staleness robust-clear / robust-keep (Anderson's memory cleared / kept on stale
rounds instead of skipping them).
Scenarios: wait-all; paper-lte.toml at static --thr (Thr*); the largest area late 30 % of the time
(its compute time 0.05 s or 0.5 s, 7:3, against a static 0.2 s window). The robust default also runs
at 1, 5, 10 and 20 MVA under wait-all. Simulated (virtual time, modelled compute, Tcc fixed at 1 ms).

    python scripts/bench_admm.py [--jobs 2] [--out out/bench_admm] [--quick]

With ``--algorithm admm,aladin`` it measures the coordination schemes instead (docs/coordination.md): the
robust ADMM default against ALADIN on IEEE 123 (configs/ieee123_5area_robust.toml) in 5, 10 and 20 areas,
SMART-DS in 4 and 8, IEEE 34 in 3 and 5 (``--with-9500``: IEEE 9500 in 20 and 50 too), wait-all and with
the largest area late 30 % of the time: rounds, objective gap, setpoint gap, and the largest datagram an
agent sent (its LocalUpdate) and the coordinator sent (a configuration chunk: broadcasts are smaller), in
bytes (summary.json's packet_bytes). ``--cases`` then takes ids such as ieee123-10.

    python scripts/bench_admm.py --algorithm admm,aladin [--jobs 2] [--with-9500]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LTE = ROOT / "configs" / "impairments" / "paper-lte.toml"
IEEE34_DSS = ROOT.parent / "shared" / "feeders-src" / "ieee34" / "ieee34Mod2.dss"

METHODS: dict[str, dict[str, Any]] = {
    "paper": {"method": "plain", "stopping": "paper", "rho": 50.0},
    "plain": {"method": "plain", "stopping": "physical", "rho": None},
    "adaptive": {"method": "adaptive", "stopping": "physical", "rho": None},
    "relaxed": {"method": "plain", "stopping": "physical", "rho": None, "alpha": 1.6},
    "accelerated": {"method": "accelerated", "stopping": "physical", "rho": None},
    "robust": {"method": "adaptive-accelerated", "stopping": "physical", "rho": None},
    "robust-relaxed": {"method": "adaptive-accelerated", "stopping": "physical", "rho": None, "alpha": 1.6},
    "robust-clear": {"method": "adaptive-accelerated", "stopping": "physical", "rho": None,
                     "anderson_stale": "clear"},
    "robust-keep": {"method": "adaptive-accelerated", "stopping": "physical", "rho": None,
                    "anderson_stale": "keep"},
}
TUNE_RHO = (5.0, 50.0, 500.0)
TUNE_BASE = (1.0, 10.0)
BASES = (1.0, 5.0, 10.0, 20.0)


def _add_pvs(cfg, n: int):
    from extods.case.config import PVSection
    from extods.model.lindist import powerflow_state

    feeder = cfg.load_case_feeder()
    model, x = powerflow_state(feeder, use_pv=False)
    v = {}
    for bus in feeder.buses:
        if len(bus.phases) == 3:
            try:
                v[bus.name] = min(x[model.w_index((bus.name, ph))] for ph in bus.phases)
            except KeyError:
                continue
    order = sorted(v, key=v.get)[: max(n, len(v) // 2)]
    pick = list(dict.fromkeys(order[int(i)] for i in np.linspace(0, len(order) - 1, n).round()))
    load_kva = sum(float(np.hypot(sum(ld.kw), sum(ld.kvar))) for ld in feeder.loads)
    kva = round(max(50.0, 0.6 * load_kva / n), 1)
    cfg.pv = [PVSection(name=f"pv{i + 1:02d}", bus=b, phases=["a", "b", "c"], kva=kva, kw_available=0.8 * kva)
              for i, b in enumerate(pick)]
    return cfg


def case_specs(out: Path, ieee34_dss: Path) -> list[dict[str, Any]]:
    specs: list[dict[str, Any]] = [
        {"id": "ieee123-5", "config": str(ROOT / "configs" / "ieee123_5area.toml")},
        {"id": "ieee13-3", "feeder": str(ROOT / "feeders" / "ieee13.json"), "areas": 3, "pvs": 3, "v_max": 1.06},
    ]
    f34 = sorted(ROOT.glob("feeders/ieee34mod2*.json"))  # feeders/ieee34.json is Mod 1 (configs/ieee34_3area.toml)
    if f34:
        feeder34 = f34[0]
    else:
        feeder34 = out / "feeders" / "ieee34mod2.json"
        if not feeder34.exists() and ieee34_dss.exists():
            from extods.feeder.dss import import_dss

            feeder34.parent.mkdir(parents=True, exist_ok=True)
            feeder34.write_text(import_dss(ieee34_dss).model_dump_json(indent=1))
    if feeder34.exists():
        for n in (3, 5):
            specs.append({"id": f"ieee34mod2-{n}", "feeder": str(feeder34), "areas": n, "pvs": 6})
    for path in sorted((ROOT / "configs").glob("*.toml")):
        if path.name in ("ieee123_5area.toml", "campaign-grid.toml", "ieee123_5area_robust.toml",
                         "ieee13_3area.toml"):
            continue  # the default case (the robust config is the same case: the methods set its [admm]); IEEE
            # 13 is case ieee13-3 above (with PV units)
        specs.append({"id": path.stem, "config": str(path)})
    return specs


def load_spec(spec: dict[str, Any]):
    from extods.case.config import default_config_for_feeder, load_config

    if "config" in spec:
        cfg = load_config(spec["config"])
    else:
        cfg = default_config_for_feeder(spec["feeder"], areas=spec["areas"])
    if spec.get("v_max"):
        cfg.opf.v_max_pu = spec["v_max"]
    if spec.get("pvs") and not cfg.load_case_feeder().pvs:
        cfg = _add_pvs(cfg, spec["pvs"])
    return cfg


def _scenario_impairment(scenario: str, case, tmp: Path):
    from extods.impairment import load_impairment

    if scenario == "wait-all":
        return None, ("wait-all", {})
    if scenario == "lte":
        return load_impairment(LTE), None
    largest = max(case.partition.areas, key=lambda a: len(a.buses)).area
    path = tmp / f"late30-area{largest}.toml"
    if not path.exists():
        path.write_text(
            'description = "the largest area late 30 % of the time"\n[defaults]\n'
            'downlink = { dist = "constant", value_s = 0.005 }\nuplink = { dist = "constant", value_s = 0.005 }\n'
            'compute = { dist = "normal", mean_s = 0.040, std_s = 0.002 }\n'
            f"[areas.{largest}]\n"
            'compute = { dist = "empirical", samples_s = [0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.5, 0.5, 0.5] }\n'
        )
    return load_impairment(path), ("static", {"threshold_s": 0.2})


def run_one(task: dict[str, Any]) -> dict[str, Any]:
    """One simulated run; returns the row of the table."""
    from extods.case.prepared import prepare_case
    from extods.policy import make_policy
    from extods.sim.runner import Simulation

    cfg = load_spec(task["spec"])
    cfg.admm = cfg.admm.model_copy(update=task["admm"])
    cfg.admm.max_iter = task["max_iter"]
    if task.get("s_base") is not None:
        cfg.opf.s_base_mva = task["s_base"]
    case = prepare_case(cfg, areas=task["spec"].get("areas"))
    if not case.centralized.ok:
        return {**task, "skip": f"centralized OPF {case.centralized.status}"}
    impairment, pol = _scenario_impairment(task["scenario"], case, Path(task["tmp"]))
    if pol is None:
        pol = ("static", {"threshold_s": task["thr"]})
    start = time.perf_counter()
    s = Simulation(case, make_policy(pol[0], **pol[1]), impairment, seed=task["seed"], tcc_s=0.001).run(None)
    return {
        **{k: task[k] for k in ("case", "method", "scenario", "s_base", "rho_pu")},
        "iterations": s["iterations"], "converged": s["converged"], "objective_gap_rel": s["objective_gap_rel"],
        "setpoint_gap_kw": s["setpoint_gap_kw"], "setpoint_gap_rating_rel": s["setpoint_gap_rating_rel"],
        "total_time_s": s["total_time_s"], "rho_changes": s["admm"].get("rho_changes"),
        "min_lu_percent": min(a["lu_percent"] for a in s["areas"]), "wall_s": time.perf_counter() - start,
    }


ALGORITHM_CASES = (("ieee123", "ieee123_5area_robust.toml", (5, 10, 20)), ("smartds", "smartds_4area.toml", (4, 8)),
                   ("ieee34", "ieee34_3area.toml", (3, 5)))
CASES_9500 = (("ieee9500", "ieee9500_20area.toml", (20, 50)),)


def run_algorithm(task: dict[str, Any]) -> dict[str, Any]:
    """One simulated run of an algorithm table row."""
    from extods.case.config import load_config, with_algorithm
    from extods.case.prepared import prepare_case
    from extods.policy import make_policy
    from extods.sim.runner import Simulation

    cfg = with_algorithm(load_config(task["config"]), task["algorithm"])
    cfg.admm.max_iter = cfg.aladin.max_iter = task["max_iter"]
    case = prepare_case(cfg, areas=task["areas"])
    impairment, pol = _scenario_impairment(task["scenario"], case, Path(task["tmp"]))
    if pol is None:
        pol = ("static", {"threshold_s": task["thr"]})
    start = time.perf_counter()
    s = Simulation(case, make_policy(pol[0], **pol[1]), impairment, seed=task["seed"], tcc_s=0.001).run(None)
    sizes = s.get("packet_bytes") or {}
    up = max((v["max_bytes"] for k, v in sizes.items() if k != "0"), default=None)
    return {**{k: task[k] for k in ("case", "areas", "algorithm", "scenario")}, "iterations": s["iterations"],
            "converged": s["converged"], "objective_gap_rel": s["objective_gap_rel"],
            "setpoint_gap_kw": s["setpoint_gap_kw"], "max_update_bytes": up,
            "max_downlink_bytes": sizes.get("0", {}).get("max_bytes"), "wall_s": time.perf_counter() - start}


def algorithm_table(args: argparse.Namespace, out: Path, tmp: Path) -> int:
    algorithms = [a.strip() for a in args.algorithm.split(",") if a.strip()]
    cases = ALGORITHM_CASES + (CASES_9500 if args.with_9500 else ())
    keep = set(args.cases.split(",")) if args.cases else None
    scenarios = ("wait-all",) if args.quick else ("wait-all", "late30")
    tasks = [{"case": f"{name}-{n}", "config": str(ROOT / "configs" / cfg), "areas": n, "algorithm": alg,
              "scenario": sc, "thr": args.thr, "seed": args.seed, "max_iter": args.max_iter, "tmp": str(tmp)}
             for name, cfg, ns in cases for n in ns for sc in scenarios for alg in algorithms
             if keep is None or f"{name}-{n}" in keep]
    start = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(run_algorithm, tasks))
    wall = time.perf_counter() - start
    (out / "bench_algorithms.json").write_text(json.dumps({"rows": rows, "wall_s": wall}, indent=1, default=str))
    print("| case | areas | scenario | algorithm | rounds | objective gap | setpoint gap | largest up / down (B) |")
    print("|---|---:|---|---|---:|---:|---:|---:|")
    for r in rows:
        conv = "" if r["converged"] else " (not converged)"
        gap = r["objective_gap_rel"] if r["objective_gap_rel"] is not None else float("nan")
        sp = r["setpoint_gap_kw"] if r["setpoint_gap_kw"] is not None else float("nan")
        print(f"| {r['case'].rsplit('-', 1)[0]} | {r['areas']} | {r['scenario']} | {r['algorithm']} | "
              f"{r['iterations']}{conv} | {gap:.1e} | {sp:.2f} kW | {r['max_update_bytes']} / "
              f"{r['max_downlink_bytes']} |")
    print(f"\n{len(rows)} runs in {wall:.0f} s with --jobs {args.jobs}; rows in {out / 'bench_algorithms.json'}")
    return 0


def _task(case_id, spec, method, admm, scenario, args, tmp, s_base=None, rho_pu=None) -> dict[str, Any]:
    return {"case": case_id, "spec": spec, "method": method, "admm": admm, "scenario": scenario, "s_base": s_base,
            "rho_pu": rho_pu, "thr": args.thr, "seed": args.seed, "max_iter": args.max_iter, "tmp": str(tmp)}


def _fmt(r: dict[str, Any]) -> str:
    if "skip" in r:
        return f"| {r['case']} | {r['method']} | {r['scenario']} | skipped: {r['skip']} | | | |"
    conv = "" if r["converged"] else " (not converged)"
    gap = r["objective_gap_rel"] if r["objective_gap_rel"] is not None else float("nan")
    sp = r["setpoint_gap_rating_rel"] if r["setpoint_gap_rating_rel"] is not None else float("nan")
    sp_kw = r["setpoint_gap_kw"] if r["setpoint_gap_kw"] is not None else float("nan")
    extra = []
    if r.get("s_base") is not None:
        extra.append(f"{r['s_base']:g} MVA")
    if r.get("rho_pu") is not None:
        extra.append(f"rho {r['rho_pu']:g}")
    label = r["method"] + (f" ({', '.join(extra)})" if extra else "")
    return (f"| {r['case']} | {label} | {r['scenario']} | {r['iterations']}{conv} | "
            f"{100 * gap:.4f} % | {sp_kw:.2f} kW ({100 * sp:.2f} %) | {r['min_lu_percent']:.0f} % |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--out", default=str(ROOT / "out" / "bench_admm"))
    p.add_argument("--thr", type=float, default=0.25, help="static threshold of the paper-lte scenario (Thr*)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--max-iter", type=int, default=1000)
    p.add_argument("--cases", help="comma-separated case ids (default: all)")
    p.add_argument("--quick", action="store_true", help="wait-all only, no tuning grid, no base sweep")
    p.add_argument("--ieee34-dss", default=str(IEEE34_DSS))
    p.add_argument("--algorithm", help="comma separated schemes (admm,aladin): the algorithm table instead")
    p.add_argument("--with-9500", action="store_true", help="algorithm table: IEEE 9500 in 20 and 50 areas too")
    args = p.parse_args(argv)
    out = Path(args.out)
    tmp = out / "impairments"
    tmp.mkdir(parents=True, exist_ok=True)
    if args.algorithm:
        return algorithm_table(args, out, tmp)
    specs = case_specs(out, Path(args.ieee34_dss))
    if args.cases:
        keep = set(args.cases.split(","))
        specs = [s for s in specs if s["id"] in keep]
    scenarios = ("wait-all",) if args.quick else ("wait-all", "lte", "late30")
    start = time.perf_counter()
    rows: list[dict[str, Any]] = []
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        # 1. tuning grid for plain under wait-all
        tune = [] if args.quick else [
            _task(s["id"], s, "plain-tuned", {"method": "plain", "stopping": "physical", "rho": rho}, "wait-all",
                  args, tmp, s_base=base, rho_pu=rho)
            for s in specs for rho in TUNE_RHO for base in TUNE_BASE]
        tasks = [_task(s["id"], s, m, admm, sc, args, tmp) for s in specs for m, admm in METHODS.items()
                 for sc in scenarios if not (m in ("robust-keep", "robust-clear") and sc == "wait-all")]
        if not args.quick:
            tasks += [_task(s["id"], s, "robust", METHODS["robust"], "wait-all", args, tmp, s_base=b)
                      for s in specs for b in BASES]
        tuned = list(pool.map(run_one, tune))
        # best plain: the fewest iterations among the grid's runs that meet both accuracy targets (objective
        # gap <= 0.1 %, setpoint gap <= 1 % of the rating), or only the objective target where none meets both
        best: dict[str, dict[str, Any]] = {}
        ok = [r for r in tuned if "skip" not in r and r["converged"] and r["setpoint_gap_rating_rel"] is not None
              and abs(r["objective_gap_rel"]) <= 1e-3]
        for case_id in dict.fromkeys(r["case"] for r in ok):
            mine = [r for r in ok if r["case"] == case_id]
            both = [r for r in mine if r["setpoint_gap_rating_rel"] <= 0.01]
            best[case_id] = min(both or mine, key=lambda r: r["iterations"])
        for s in specs:
            b = best.get(s["id"])
            if b is None:
                continue
            for sc in scenarios[1:]:
                tasks.append(_task(s["id"], s, "plain-tuned", {"method": "plain", "stopping": "physical",
                                                                "rho": b["rho_pu"]}, sc, args, tmp,
                                   s_base=b["s_base"], rho_pu=b["rho_pu"]))
        rows = list(pool.map(run_one, tasks))
        rows = [best[c] for c in best] + rows
    wall = time.perf_counter() - start
    (out / "bench_admm.json").write_text(json.dumps({"rows": rows, "tuning": tuned, "wall_s": wall}, indent=1,
                                                    default=str))
    order = {m: i for i, m in enumerate(["paper", "plain-tuned", "plain", "relaxed", "adaptive", "accelerated",
                                         "robust", "robust-relaxed", "robust-clear", "robust-keep"])}
    sc_order = {"wait-all": 0, "lte": 1, "late30": 2}
    rows.sort(key=lambda r: (r["case"], sc_order[r["scenario"]], r.get("s_base") is not None and
                             r["method"] == "robust", order[r["method"]], r.get("s_base") or 0))
    print("| case | method | scenario | iterations | objective gap | setpoint gap (of rating) | min LU |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(_fmt(r))
    print(f"\n{len(rows) + len(tuned)} runs in {wall:.0f} s with --jobs {args.jobs}; rows in {out / 'bench_admm.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
