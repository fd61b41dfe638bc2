"""Many areas in one agent process against one process per area: the same case, wait-all, UDP loopback.

Usage: python scripts/bench_multi_agent.py [--config FILE] [--areas N] [--runs N] [--out DIR]

For each layout (``extods-agent --areas 1-N`` in one process; N ``extods-agent --area K`` processes)
it starts an ``extods-coordinator`` process and the agents, waits for the end and prints per run and
as medians: iterations, objective, total time, the mean RTT over areas, T(k) (median over iterations)
and the agents' peak RSS (summed over processes). Both layouts must give the same iterations and
objective; the script says so when they do not.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import statistics
import sys
import tempfile
from pathlib import Path

from extods.net.launch import spawn

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO / "configs" / "ieee123_5area.toml"
PEAK_RSS = re.compile(r"peak RSS ([0-9.]+) MiB")
LISTENING = re.compile(r"listening on udp [^ ]+:(\d+);")


def _wait_port(child, timeout_s: float = 120.0) -> int:
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = LISTENING.search(child.log_text())
        if m:
            return int(m.group(1))
        if child.poll() is not None:
            sys.exit(f"coordinator ended early:\n{child.log_text()}")
        time.sleep(0.05)
    sys.exit("coordinator did not listen in time")


def one_run(config: Path, n_areas: int, keys: Path, out: Path, single_process: bool) -> dict[str, float]:
    py = sys.executable
    coord = spawn([py, "-m", "extods.cli.coordinator", "--config", str(config), "--areas", str(n_areas),
                   "--policy", "wait-all", "--key-dir", str(keys), "--port", "0", "--out", str(out / "run"),
                   "--quiet"], name="coordinator", log_path=out / "coordinator.log")
    port = _wait_port(coord)
    base = ["--coordinator", f"127.0.0.1:{port}", "--key-dir", str(keys), "--quiet"]
    if single_process:
        agents = [spawn([py, "-m", "extods.cli.agent", "--areas", f"1-{n_areas}", *base], name="agents",
                        log_path=out / "agents.log")]
    else:
        agents = [spawn([py, "-m", "extods.cli.agent", "--area", str(a), *base], name=f"agent-{a}",
                        log_path=out / f"agent-{a}.log") for a in range(1, n_areas + 1)]
    try:
        if coord.wait(600) is None:
            sys.exit("the run did not end within 600 s")
        for a in agents:
            a.wait(30)
    finally:
        for child in (coord, *agents):
            child.stop(grace_s=2.0)
    s = json.loads((out / "run" / "summary.json").read_text())
    with open(out / "run" / "iterations.csv", newline="", encoding="utf-8") as f:
        t_k = [float(r["t_k_s"]) for r in csv.DictReader(f)]
    rss = sum(float(x) for a in agents for x in PEAK_RSS.findall(a.log_text())[-1:])
    return {"iterations": s["iterations"], "objective": s["objective"], "total_time_s": s["total_time_s"],
            "rtt_ms": 1000 * statistics.mean(a["rtt_mean_s"] for a in s["areas"]),
            "t_k_ms": 1000 * statistics.median(t_k), "rss_mib": rss}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(DEFAULT_CONFIG))
    parser.add_argument("--areas", type=int, default=20)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--out", help="keep the run folders here (default: a temporary folder)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.out or tmp)
        keys = root / "keys"
        spawn([sys.executable, "-m", "extods.cli.main", "keys", "--config", args.config, "--areas",
               str(args.areas), "--out", str(keys), "--force"], name="keys").wait(120)
        print(f"{'layout':>14} {'run':>3} {'iters':>5} {'objective':>20} {'T s':>7} {'RTT ms':>7} {'T(k) ms':>8}"
              f" {'RSS MiB':>8}")
        results: dict[str, list[dict[str, float]]] = {"one process": [], "per area": []}
        for r in range(args.runs):
            for layout in results:
                res = one_run(Path(args.config), args.areas, keys, root / f"{layout.replace(' ', '-')}-{r}",
                              layout == "one process")
                results[layout].append(res)
                print(f"{layout:>14} {r + 1:3d} {res['iterations']:5d} {res['objective']:20.16f}"
                      f" {res['total_time_s']:7.3f} {res['rtt_ms']:7.2f} {res['t_k_ms']:8.2f} {res['rss_mib']:8.1f}",
                      flush=True)
        for layout, rows in results.items():
            med = {k: statistics.median(x[k] for x in rows) for k in ("total_time_s", "rtt_ms", "t_k_ms", "rss_mib")}
            print(f"median {layout}: T {med['total_time_s']:.3f} s, RTT {med['rtt_ms']:.2f} ms, "
                  f"T(k) {med['t_k_ms']:.2f} ms, agents' peak RSS {med['rss_mib']:.1f} MiB")
        same = {(x["iterations"], x["objective"]) for rows in results.values() for x in rows}
        print("iterations and objective identical in every run" if len(same) == 1 else f"DIFFERENT results: {same}")


if __name__ == "__main__":
    main()
