"""Scale benchmark: feeders x areas in simulation (and live with --live), one markdown table and a JSON file.

Usage: python scripts/bench_scale.py [--cases ieee123-5,smartds-4,ieee9500-10,...] [--live] [--live-cases ...]
                                     [--json FILE] [--out DIR]
       python scripts/bench_scale.py --consensus-steps ieee9500-50   (the consensus step alone)

Cases are FEEDER-AREAS with FEEDER one of ieee123 (configs/ieee123_5area.toml), smartds
(configs/smartds_4area.toml) or ieee9500 (configs/ieee9500_20area.toml; feeders/ieee9500.json.gz, committed, from
``python scripts/import_feeders.py --only ieee9500``); the number of areas replaces the config's
(``extods sim --areas N``). Every run is wait-all, the config's ADMM settings, measured compute (the real
solve time is each area's Tlo) and measured Tcc, seed = the config's. Each simulated case runs in its own
Python process, one after the other, so that one case's memory and caches do not carry into the next.

Columns (medians over iterations unless said):
  buses/area min/med/max; shared = global consensus entries (tau) / stacked entries over the areas;
  iterations (* = not converged); gap = objective gap against the centralized OPF (%);
  Tlo big = the re-solve time of the largest area (median / max over its iterations);
  Tlo all = median and max over every area and iteration;
  Tcc = the coordinator's consensus step (its own timer, iterations.csv);
  coord CPU/it = the coordinator's CPU time per iteration (time.thread_time around every call into the
      coordinator machine while it iterates, plus its codec's encode/decode of those datagrams; the final
      audit excluded);
  coord setup s = the coordinator's CPU time (same measure) from the start to iteration 0: handshakes,
      the areas' configurations in chunks, clock probes;
  coord MiB = the coordinator machine's memory when the iterations end (a deep size of everything it
      reaches: the prepared case it audits with (feeder, partition, the areas' configurations), per-area
      bookkeeping, ADMM state, policy); the centralized benchmark solved afterwards is not counted;
  T(k) = virtual iteration time; sim wall = the simulated run's wall time (s);
  live wall = ``extods run`` wall time from the command's start to its exit (s), and live T its run time
      (first broadcast to the end, summary.json's total_time_s); live iterations and objective agree with
      the simulator's when the row says "same".
"""

from __future__ import annotations

import argparse
import collections
import csv
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import types
from collections import defaultdict
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
CONFIGS = {
    "ieee123": REPO / "configs" / "ieee123_5area.toml",
    "smartds": REPO / "configs" / "smartds_4area.toml",
    "ieee9500": REPO / "configs" / "ieee9500_20area.toml",
}
DEFAULT_CASES = "ieee123-5,smartds-4,ieee9500-5,ieee9500-10,ieee9500-20,ieee9500-50"
PEAK_RSS = re.compile(r"peak RSS ([0-9.]+) MiB")
REGISTERED = re.compile(r"area (\d+): registered with .*?, ([0-9.]+) s after process start")


def parse_case(text: str) -> tuple[str, int]:
    feeder, _, areas = text.partition("-")
    if feeder not in CONFIGS or not areas.isdigit() or int(areas) < 1:
        raise SystemExit(f"bench_scale: case {text!r}: expected FEEDER-AREAS with FEEDER in {sorted(CONFIGS)}")
    return feeder, int(areas)


def deep_size_bytes(obj: Any) -> int:
    """Bytes held by ``obj`` and everything it reaches (numpy arrays by their buffers), each object once."""
    import numpy as np

    seen: set[int] = set()
    stack = [obj]
    total = 0
    while stack:
        o = stack.pop()
        if id(o) in seen or isinstance(o, type) or type(o).__name__ == "module":
            continue
        seen.add(id(o))
        if isinstance(o, np.ndarray):
            total += sys.getsizeof(o) + (o.nbytes if o.base is None else 0)
            if o.base is not None:
                stack.append(o.base)
            continue
        total += sys.getsizeof(o)
        if isinstance(o, str | bytes | bytearray | int | float | complex | bool):
            continue
        if isinstance(o, dict):
            stack.extend(o.keys())
            stack.extend(o.values())
        elif isinstance(o, list | tuple | set | frozenset | collections.deque):
            stack.extend(o)
        elif isinstance(o, types.FunctionType):  # what its closure holds (a driver's clock, a hook)
            stack.extend(c.cell_contents for c in (o.__closure__ or ()))
        elif isinstance(o, types.MethodType):
            stack.append(o.__self__)
        if hasattr(o, "__dict__") and not isinstance(o, types.FunctionType):
            stack.append(vars(o))
        for slot in getattr(type(o), "__slots__", ()):
            if isinstance(slot, str) and hasattr(o, slot):
                stack.append(getattr(o, slot))
    return total


def run_sim_case(feeder: str, areas: int, out: Path) -> dict[str, Any]:
    """One simulated case in this process: the summary, per-area Tlo, Tcc and the coordinator's CPU."""
    from extods.case.config import load_config
    from extods.case.prepared import prepare_case
    from extods.policy import make_policy
    from extods.sim.runner import COORDINATOR, Simulation

    cfg = load_config(CONFIGS[feeder])
    case = prepare_case(cfg, areas=areas)
    sim = Simulation(case, make_policy("wait-all"), seed=cfg.seed)
    machine = sim.coordinator
    cpu = {"machine_s": 0.0, "codec_s": 0.0, "audit_s": 0.0, "setup_s": 0.0}

    def timed(fn: Any, key: str) -> Any:
        def wrapper(*a: Any, **kw: Any) -> Any:
            phase = machine.phase
            if phase not in ("iterating", "registering"):
                return fn(*a, **kw)
            t0 = time.thread_time()
            try:
                return fn(*a, **kw)
            finally:
                cpu[key if phase == "iterating" else "setup_s"] += time.thread_time() - t0
        return wrapper

    for name in ("on_message", "on_timer", "on_handshake"):
        setattr(machine, name, timed(getattr(machine, name), "machine_s"))
    memory: dict[str, float] = {"start_mib": deep_size_bytes(machine) / 2**20}
    finish = machine._finish

    def finish_and_measure(*a: Any, **kw: Any) -> Any:  # the machine's size when the iterations end
        memory.setdefault("end_mib", deep_size_bytes(machine) / 2**20)
        return finish(*a, **kw)

    # the final audit (and the size measurement) is no per-iteration work: timed apart and subtracted
    machine._finish = timed(finish_and_measure, "audit_s")
    codec = sim.endpoints[COORDINATOR].codec
    codec.encode = timed(codec.encode, "codec_s")
    codec.decode = timed(codec.decode, "codec_s")
    summary = sim.run(out)
    n_it = max(1, summary["iterations"])
    sizes = [a["buses"] for a in summary["areas"]]
    largest = max(summary["areas"], key=lambda a: a["buses"])["area"]
    t_lo: dict[int, list[float]] = defaultdict(list)
    with open(out / "area_iterations.csv", newline="", encoding="utf-8") as f:
        for r in csv.DictReader(f):
            if r["outcome"] == "on_time" and r["t_lo_s"]:
                t_lo[int(r["area"])].append(float(r["t_lo_s"]))
    with open(out / "iterations.csv", newline="", encoding="utf-8") as f:
        its = list(csv.DictReader(f))
    all_lo = [x for v in t_lo.values() for x in v]
    st = machine.consensus
    coord_cpu_s = (cpu["machine_s"] - cpu["audit_s"] + cpu["codec_s"]) / n_it
    return {
        "feeder": feeder, "areas": areas, "config": str(CONFIGS[feeder].relative_to(REPO)),
        "status": summary["status"], "converged": summary["converged"], "iterations": summary["iterations"],
        "objective": summary["objective"], "centralized_objective": summary["centralized_objective"],
        "objective_gap_rel": summary["objective_gap_rel"],
        "setpoint_gap_rating_rel": summary["setpoint_gap_rating_rel"],
        "buses_min": min(sizes), "buses_median": statistics.median(sizes), "buses_max": max(sizes),
        "shared_global": len(st.tau), "shared_stacked": int(sum(len(i) for i in st.index.values())),
        "largest_area": largest,
        "t_lo_largest_median_s": statistics.median(t_lo[largest]), "t_lo_largest_max_s": max(t_lo[largest]),
        "t_lo_median_s": statistics.median(all_lo), "t_lo_max_s": max(all_lo),
        "t_cc_median_s": statistics.median(float(r["t_cc_s"]) for r in its),
        "t_cc_max_s": max(float(r["t_cc_s"]) for r in its),
        "coordinator_cpu_per_iteration_s": coord_cpu_s,
        "coordinator_machine_cpu_per_iteration_s": (cpu["machine_s"] - cpu["audit_s"]) / n_it,
        "coordinator_codec_cpu_per_iteration_s": cpu["codec_s"] / n_it,
        "coordinator_setup_cpu_s": cpu["setup_s"],
        "largest_config_bytes": len(case.payloads[largest]),
        "coordinator_mib": memory.get("end_mib", float("nan")),
        "coordinator_start_mib": memory["start_mib"],
        "t_k_median_s": statistics.median(float(r["t_k_s"]) for r in its),
        "sim_wall_s": summary["wall_time_s"],
        "sim_virtual_s": summary["virtual_time_s"],
        "admm": {k: summary["admm"].get(k) for k in ("method", "stopping", "rho_changes")},
        "_t_lo_per_area": {str(a): [statistics.median(v), max(v)] for a, v in sorted(t_lo.items()) if v},
    }


def run_live_case(feeder: str, areas: int, out: Path, impairment: str | None = None) -> dict[str, Any]:
    """``extods run`` as a subprocess; wall time, the summary, and per agent its peak RSS and start-up."""
    exe = Path(sys.executable).with_name("extods")
    cmd = [str(exe) if exe.exists() else (shutil.which("extods") or "extods"), "run", "--config",
           str(CONFIGS[feeder]), "--areas", str(areas), "--policy", "wait-all", "--out", str(out), "--no-plots",
           "--quiet"]
    if impairment:
        cmd += ["--impairment", impairment]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    rss, startup = {}, {}
    for log in sorted((out / "logs").glob("agent-*.log")):
        text = log.read_text(encoding="utf-8", errors="replace")
        area = int(log.stem.split("-")[1])
        found = PEAK_RSS.findall(text)
        if found:
            rss[area] = float(found[-1])
        m = REGISTERED.search(text)
        if m:
            startup[area] = float(m.group(2))
    return {
        "live_command": " ".join(["extods", *cmd[1:]]), "live_returncode": proc.returncode,
        "live_status": summary["status"], "live_iterations": summary["iterations"],
        "live_objective": summary["objective"],
        "live_wall_s": wall, "live_total_time_s": summary["total_time_s"],
        "live_iterations_start_s": summary.get("iterations_start_s"),
        "live_t_cc_mean_s": summary.get("t_cc_mean_s"),
        "live_coordinator_peak_rss_mib": summary.get("coordinator_peak_rss_mib"),
        "live_agent_peak_rss_mib": rss, "live_agent_startup_s": startup,
        "live_runtime_counters": summary.get("runtime_counters"), "live_drops": summary.get("drops"),
    }


def consensus_steps(feeder: str, areas: int, steps: int = 200) -> dict[str, float]:
    """The consensus step alone: median and mean of ``steps`` calls of ``ConsensusState.step`` on the case's
    consensus problem (the config's ADMM method), every area's gamma its tau share plus noise of 1e-4."""
    import numpy as np

    from extods.case.config import load_config
    from extods.case.prepared import prepare_case

    state = prepare_case(load_config(CONFIGS[feeder]), areas=areas).start_consensus()
    rng = np.random.default_rng(0)
    times = []
    for _ in range(steps):
        for a, idx in state.index.items():
            state.accept(a, state.tau[idx] + 1e-4 * rng.standard_normal(len(idx)))
        t0 = time.perf_counter()
        state.step(fresh=True)
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "mean_s": statistics.fmean(times), "steps": steps}


def _fmt_row(r: dict[str, Any]) -> str:
    it = f"{r['iterations']}{'' if r['converged'] else '*'}"
    gap = 100 * r["objective_gap_rel"] if r["objective_gap_rel"] is not None else float("nan")
    live = "-"
    if "live_wall_s" in r:
        same = (r["live_iterations"] == r["iterations"]
                and abs(r["live_objective"] - r["objective"]) <= 1e-9 * max(1.0, abs(r["objective"])))
        live = (f"{r['live_wall_s']:.1f} (T {r['live_total_time_s']:.1f}; {r['live_iterations']} it, "
                f"{'same' if same else 'differs'})")
    return (f"| {r['feeder']} | {r['areas']} | {r['buses_min']}/{r['buses_median']:g}/{r['buses_max']} "
            f"| {r['shared_global']}/{r['shared_stacked']} | {it} | {gap:.3f} "
            f"| {1000 * r['t_lo_largest_median_s']:.1f}/{1000 * r['t_lo_largest_max_s']:.1f} "
            f"| {1000 * r['t_lo_median_s']:.1f}/{1000 * r['t_lo_max_s']:.1f} "
            f"| {1000 * r['t_cc_median_s']:.3f} | {1000 * r['coordinator_cpu_per_iteration_s']:.2f} "
            f"| {r['coordinator_setup_cpu_s']:.2f} | {r['coordinator_mib']:.1f} | {1000 * r['t_k_median_s']:.1f} "
            f"| {r['sim_wall_s']:.1f} | {live} |")


HEADER = ("| feeder | areas | buses/area min/med/max | shared global/stacked | iterations | gap % "
          "| Tlo big ms med/max | Tlo all ms med/max | Tcc ms | coord CPU/it ms | coord setup s | coord MiB | T(k) ms "
          "| sim wall s | live wall s |\n"
          "|---|---:|---|---|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---|")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default=DEFAULT_CASES, help="FEEDER-AREAS,... (default: %(default)s)")
    p.add_argument("--live", action="store_true", help="also run each of --live-cases live (extods run on loopback)")
    p.add_argument("--live-cases", help="cases to run live with --live (default: every case)")
    p.add_argument("--json", help="JSON output file (default: bench_scale.json in the results folder)")
    p.add_argument("--out", help="folder for the runs' result folders (default: a temporary folder)")
    p.add_argument("--consensus-steps", metavar="FEEDER-AREAS",
                   help="only time the consensus step (200 steps of ConsensusState.step) of one case and exit")
    p.add_argument("--one", nargs=3, metavar=("FEEDER", "AREAS", "OUT"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args.consensus_steps:
        feeder, areas = parse_case(args.consensus_steps)
        res = consensus_steps(feeder, areas)
        print(f"{feeder} in {areas} areas: consensus step median {1000 * res['median_s']:.3f} ms, "
              f"mean {1000 * res['mean_s']:.3f} ms over {res['steps']} steps; load average {os.getloadavg()}")
        return 0
    if args.one:  # the child process of one simulated case
        feeder, areas, out = args.one
        row = run_sim_case(feeder, int(areas), Path(out))
        print(json.dumps(row))
        return 0

    cases = [parse_case(c) for c in args.cases.split(",") if c]
    live_cases = {parse_case(c) for c in args.live_cases.split(",")} if args.live_cases else set(cases)
    base = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="extods-scale-"))
    base.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    load = {"start": os.getloadavg()}
    for feeder, areas in cases:
        out = base / f"sim-{feeder}-{areas}"
        proc = subprocess.run([sys.executable, __file__, "--one", feeder, str(areas), str(out)],
                              capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            print(f"{feeder}-{areas}: failed\n{proc.stderr[-2000:]}", file=sys.stderr)
            continue
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        row["load_after_sim"] = os.getloadavg()
        if args.live and (feeder, areas) in live_cases:
            row.update(run_live_case(feeder, areas, base / f"live-{feeder}-{areas}"))
            row["load_after_live"] = os.getloadavg()
        rows.append(row)
        print(_fmt_row(row), file=sys.stderr, flush=True)
    load["end"] = os.getloadavg()
    print(HEADER)
    for r in rows:
        print(_fmt_row(r))
    print(f"\nload average (1, 5, 15 min) at the start {load['start']}, at the end {load['end']}; "
          f"{os.cpu_count()} CPUs; results in {base}")
    json_path = Path(args.json) if args.json else base / "bench_scale.json"
    json_path.write_text(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                                           "cpus": os.cpu_count(), "load": load, "rows": rows}, indent=1) + "\n",
                               encoding="utf-8")
    print(f"JSON -> {json_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
