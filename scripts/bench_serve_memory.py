"""Memory growth of the coordinator over many periods of continuous operation.

    python scripts/bench_serve_memory.py --mode sim --periods 300 --out /tmp/mem        # tracemalloc, in-process
    python scripts/bench_serve_memory.py --mode serve --periods 300 --out /tmp/mem      # extods-coordinator --serve

``sim``: the simulator's equivalent of a ``--serve`` day (the same ``OperationDay`` and
``OperationCoordinator`` in virtual time), with ``tracemalloc`` tracing the Python heap: the traced bytes
of the coordinator's side (allocated outside the simulator, the simulated agents and their solves) after
period ``--skip`` and after the last, their difference per period, the same for everything traced (after
every period, least-squares slope), and the allocation sites that grew most between the two. ``serve``:
real processes, ``extods-coordinator --serve --replay --periods N`` and one ``extods-agent`` per area on
127.0.0.1; the coordinator's RSS (``/proc/PID/status`` VmRSS, Linux) sampled whenever periods.csv gains a row; the slope
the same way (RSS moves in pages and allocator arenas: a coarser measure than the traced heap).
Writes ``memory.json`` in ``--out``; prints the slope in KiB per period.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
# sim: what the coordinator process would not hold (the simulated agents, their solves, the simulator's event
# queue, the measurement itself), by the allocating frame
COORDINATOR_SIDE = [tracemalloc.Filter(False, pattern) for pattern in (
    "*/extods/sim/runner.py", "*/extods/protocol/agent.py", "*/extods/area/worker.py", "*/extods/model/area.py",
    "*/tracemalloc.py", __file__)]


def slope_per_period(samples: list[tuple[int, float]], skip: int) -> float:
    """Least-squares bytes per period over the samples of periods >= skip (NaN with fewer than 2)."""
    pts = [(p, b) for p, b in samples if p >= skip]
    if len(pts) < 2:
        return float("nan")
    x, y = np.array([p for p, _ in pts], dtype=float), np.array([b for _, b in pts], dtype=float)
    return float(np.polyfit(x, y, 1)[0])


def run_sim(args: argparse.Namespace) -> dict[str, Any]:
    from extods.case.config import load_config
    from extods.case.prepared import prepare_case
    from extods.operation.loop import DaySettings, OperationDay
    from extods.policy import policy_from_spec
    from extods.runtime.sim_day import run_sim_day

    cfg = load_config(args.config)
    case = prepare_case(cfg)
    settings = DaySettings.from_section(cfg.operation, periods=args.periods)
    day = OperationDay(case, settings)
    samples: list[tuple[int, float]] = []
    totals: list[tuple[int, float]] = []  # everything traced, the simulated agents and network included
    snapshots: dict[int, Any] = {}
    tracemalloc.start(args.frames)

    def on_period(row: Any) -> None:
        totals.append((int(row.period), float(tracemalloc.get_traced_memory()[0])))
        if row.period in (args.skip, args.periods - 1):  # two snapshots: each costs about a period's time
            snap = tracemalloc.take_snapshot().filter_traces(COORDINATOR_SIDE)
            samples.append((int(row.period), float(sum(t.size for t in snap.traces))))
            snapshots[int(row.period)] = snap

    run_sim_day(case, policy_from_spec(args.policy), day, out_dir=Path(args.out) / "day", plots=False,
                on_period=on_period)
    tracemalloc.stop()
    top: list[dict[str, Any]] = []
    if len(snapshots) == 2:
        first, last = snapshots[args.skip], snapshots[args.periods - 1]
        for stat in last.compare_to(first, "traceback")[:12]:
            frames = [f"{f.filename.split('/src/')[-1]}:{f.lineno}" for f in stat.traceback[-4:]]
            top.append({"size_diff_bytes": stat.size_diff, "count_diff": stat.count_diff, "where": frames})
    return {"samples": samples, "top_growth": top, "all_traced_samples": totals,
            "all_traced_growth_bytes_per_period": slope_per_period(totals, args.skip)}


def rss_kib(pid: int) -> float:
    text = Path(f"/proc/{pid}/status").read_text()
    m = re.search(r"^VmRSS:\s+(\d+) kB", text, re.MULTILINE)
    return float(m.group(1)) if m else float("nan")


def run_serve(args: argparse.Namespace) -> dict[str, Any]:
    out = Path(args.out)
    env = dict(os.environ)
    keys = out / "keys"
    py = [sys.executable, "-c", "import sys; from extods.cli.main import main; sys.exit(main())"]
    if not keys.exists():
        subprocess.run([*py, "keys", "--config", args.config, "--out", str(keys)], env=env, check=True)
    areas = sorted(int(m.group(1)) for k in keys.glob("area-*.key") if (m := re.match(r"area-(\d+)\.key", k.name)))
    day = out / "serve"
    log = open(out / "coordinator.log", "w")  # noqa: SIM115  (closed below)
    argv = ["--config", args.config, "--serve", "--replay", "--periods", str(args.periods), "--key-dir", str(keys),
            "--out", str(day), "--port", "0", "--policy", args.policy]
    launcher = ["-m", "extods.cli.coordinator"]
    if args.trace:  # tracemalloc in the coordinator: its biggest growths between period --skip and the last
        launcher = ["-c", TRACED_COORDINATOR, str(day / "periods.csv"), str(args.skip), str(args.periods),
                    str(out / "coordinator_growth.json"), str(args.frames)]
    coord = subprocess.Popen([sys.executable, *launcher, *argv], stdout=log, stderr=subprocess.STDOUT,
                             env=env, start_new_session=True)
    agents: list[subprocess.Popen[bytes]] = []
    samples: list[tuple[int, float]] = []
    try:
        port = None
        deadline = time.monotonic() + 900  # under --trace the start takes minutes
        while port is None and time.monotonic() < deadline:
            m = re.search(r"(?:listening on|coordinator on) udp [^\s;]+:(\d+)", (out / "coordinator.log").read_text())
            port = int(m.group(1)) if m else None
            time.sleep(0.1)
        if port is None:
            raise SystemExit("the coordinator printed no port")
        for a in areas:
            agents.append(subprocess.Popen([sys.executable, "-m", "extods.cli.agent", "--area", str(a),
                                            "--coordinator", f"127.0.0.1:{port}", "--key-file",
                                            str(keys / f"area-{a}.key")], stdout=subprocess.DEVNULL,
                                           stderr=subprocess.DEVNULL, env=env, start_new_session=True))
        seen = 0
        while coord.poll() is None:
            rows = periods_done(day / "periods.csv")
            if rows > seen:
                seen = rows
                samples.append((rows - 1, rss_kib(coord.pid) * 1024.0))
            time.sleep(0.05)
    finally:
        for proc in [coord, *agents]:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in [coord, *agents]:
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        log.close()
    growth = out / "coordinator_growth.json"
    return {"samples": samples, **({"top_growth": json.loads(growth.read_text())} if growth.exists() else {})}


# ``--trace``: the coordinator under tracemalloc; a thread snapshots it after period SKIP and after the last one
TRACED_COORDINATOR = """
import json, sys, threading, time, tracemalloc
csv, skip, last, dump, frames = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], int(sys.argv[5])
tracemalloc.start(frames)

def rows():
    try:
        with open(csv) as f:
            return sum(1 for _ in f) - 1
    except OSError:
        return 0

def watch():
    while rows() < skip + 1:
        time.sleep(0.05)
    first = tracemalloc.take_snapshot()
    while rows() < last - 5:  # before the coordinator exits
        time.sleep(0.05)
    stats = tracemalloc.take_snapshot().compare_to(first, "traceback")[:15]
    with open(dump, "w") as f:
        json.dump([{"size_diff_bytes": s.size_diff, "count_diff": s.count_diff,
                    "where": [f"{x.filename.split('/src/')[-1]}:{x.lineno}" for x in s.traceback]} for s in stats], f)

threading.Thread(target=watch, daemon=True).start()
sys.argv = ["extods-coordinator", *sys.argv[6:]]
from extods.cli.coordinator import main
sys.exit(main(sys.argv[1:]))
"""


def periods_done(path: Path) -> int:
    try:
        return max(0, len(path.read_text().splitlines()) - 1)
    except FileNotFoundError:
        return 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(REPO / "configs" / "ieee123_5area_day.toml"))
    ap.add_argument("--mode", choices=("sim", "serve"), default="sim")
    ap.add_argument("--periods", type=int, default=300)
    ap.add_argument("--skip", type=int, default=20, help="the slope counts the periods from this one on")
    ap.add_argument("--policy", default="wait-all")
    ap.add_argument("--frames", type=int, default=4, help="traceback frames tracemalloc keeps")
    ap.add_argument("--trace", action="store_true",
                    help="serve: run the coordinator under tracemalloc and report its biggest growths")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    if args.periods <= args.skip + 1:
        raise SystemExit(f"--periods {args.periods}: needs more than --skip + 1 = {args.skip + 1}")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    result = run_sim(args) if args.mode == "sim" else run_serve(args)
    slope = slope_per_period(result["samples"], args.skip)  # two points in sim: their difference
    result.update({"mode": args.mode, "config": args.config, "periods": args.periods, "skip": args.skip,
                   "growth_bytes_per_period": slope})
    (Path(args.out) / "memory.json").write_text(json.dumps(result, indent=2))
    for t in result.get("top_growth", [])[:8]:
        print(f"{t['size_diff_bytes']:+10d} B {t['count_diff']:+7d} blocks  {' < '.join(reversed(t['where']))}")
    print(f"{args.mode}: {len(result['samples'])} periods sampled, growth after period {args.skip}: "
          f"{slope / 1024.0:.3f} KiB per period")


if __name__ == "__main__":
    main()
