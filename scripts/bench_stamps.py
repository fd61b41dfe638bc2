"""How far the live runtime's delays are from the delays applied: RTT, dD and dU over the delay line (issue 17).

Runs ``extods run`` (real agent processes, UDP on 127.0.0.1) on the default case in ``--areas`` areas, first
with no delay (the host's own floor: its wake-ups and the encoding of each datagram) and then with ``--down``
and ``--up`` seconds of user-space delay per direction, under ``[clock] source = "system"`` (one host, one
clock: the one-way delays are exact). Prints per area the median and the minimum of RTT, dD and dU minus the
applied delays, in ms, how receipts were stamped and how late the coordinator's delay line released its copies
(summary.json ``receive_stamps``, ``shim``), and the load average before and after (the numbers mean something
on an idle host).

    PYTHONPATH=src python scripts/bench_stamps.py [--areas 5] [--down 0.02] [--up 0.02] [--iterations 60]
        [--out out/bench_stamps]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASE_CONFIG = ROOT / "configs" / "ieee123_5area.toml"


def toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def write_case(out: Path, areas: int, iterations: int) -> Path:
    """The default case in ``areas`` areas, ``iterations`` iterations at most, a free port, system clocks."""
    data = tomllib.loads(BASE_CONFIG.read_text(encoding="utf-8"))
    data["feeder"] = str((BASE_CONFIG.parent / data["feeder"]).resolve())
    data["partition"]["areas"] = areas
    data["admm"]["max_iter"] = iterations
    data["admm"]["epsilon"] = 1e-12  # every iteration is run: the same number of samples in both runs
    data["network"]["port"] = 0
    data["clock"] = {"source": "system"}
    lines = []
    for key, value in data.items():
        if not isinstance(value, dict | list):
            lines.append(f"{key} = {toml_value(value)}")
    for key, value in data.items():
        if isinstance(value, dict):
            lines += [f"\n[{key}]", *(f"{k} = {toml_value(v)}" for k, v in value.items())]
    for key, value in data.items():
        if isinstance(value, list):
            for row in value:
                lines += [f"\n[[{key}]]", *(f"{k} = {toml_value(v)}" for k, v in row.items())]
    path = out / "case.toml"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def run(out: Path, config: Path, down_s: float, up_s: float) -> dict[int, dict[str, list[float]]]:
    """One live run behind the delay line; per area the samples (ms) minus the applied delays."""
    imp = out / f"delays-{down_s:g}-{up_s:g}.toml"
    imp.write_text(f'[defaults]\ndownlink = {{ dist = "constant", value_s = {down_s!r} }}\n'
                   f'uplink = {{ dist = "constant", value_s = {up_s!r} }}\n', encoding="utf-8")
    run_dir = out / f"run-{down_s:g}-{up_s:g}"
    cmd = [sys.executable, "-c", "import sys; from extods.cli.main import main; sys.exit(main())", "run",
           "--config", str(config), "--policy", "wait-all", "--impairment", str(imp), "--out", str(run_dir),
           "--quiet", "--no-plots"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=False)
    if res.returncode not in (0, 1):
        raise SystemExit(f"bench_stamps: extods run failed ({res.returncode}): {res.stderr.strip()[-500:]}")
    summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    shim = summary.get("shim", {})
    stamps = summary.get("receive_stamps", "read (older)")
    print(f"  ({down_s * 1000:g}/{up_s * 1000:g} ms) receipts stamped: {stamps}; "
          f"delay line: {shim.get('release_timer', 'loop')}, short slice {shim.get('short_slice', False)}, "
          f"late {1000 * shim.get('late_mean_s', 0.0):.2f} ms on average")
    return samples_of(run_dir, down_s, up_s)


def samples_of(run_dir: Path, down_s: float, up_s: float) -> dict[int, dict[str, list[float]]]:
    """Per area the RTT, dD and dU samples (ms) of a run minus the applied delays."""
    applied = {"rtt_s": down_s + up_s, "dd_s": down_s, "du_s": up_s}
    samples: dict[int, dict[str, list[float]]] = {}
    with open(run_dir / "area_iterations.csv", newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            if row["outcome"] not in ("on_time", "late") or row["retransmitted"] != "0":
                continue  # a lost update has no delays; a re-broadcast one is no sample (Karn's rule)
            area = samples.setdefault(int(row["area"]), {k: [] for k in applied})
            for key, value_s in applied.items():
                area[key].append(1000.0 * (float(row[key]) - value_s))
    return samples


def report(title: str, samples: dict[int, dict[str, list[float]]]) -> None:
    print(title)
    print("  area   n   RTT excess ms (median / min)   dD excess (median / min)   dU excess (median / min)")
    for area, by_key in sorted(samples.items()):
        cols = [f"{statistics.median(v):6.2f} / {min(v):5.2f}" for v in by_key.values()]
        print(f"  {area:4d} {len(by_key['rtt_s']):3d}   {cols[0]:>26}   {cols[1]:>24}   {cols[2]:>24}")
    pooled = [x for by_key in samples.values() for x in by_key["rtt_s"]]
    print(f"  all areas: RTT excess median {statistics.median(pooled):.2f} ms, min {min(pooled):.2f} ms")


def parse_args(argv: list[str] | None, description: str, out_name: str) -> argparse.Namespace:
    """The benchmark's flags (shared with ``bench_netns.py``); makes the output folder."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--areas", type=int, default=5)
    parser.add_argument("--down", type=float, default=0.020, help="downlink delay, s")
    parser.add_argument("--up", type=float, default=0.020, help="uplink delay, s")
    parser.add_argument("--iterations", type=int, default=60)
    parser.add_argument("--out", type=Path, default=ROOT / "out" / out_name)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    return args


def measure(args: argparse.Namespace, run_one: Callable[[float, float], dict[int, dict[str, list[float]]]]) -> None:
    """A run without delay (the floor), then one at ``--down``/``--up``; prints both tables and the load."""
    load_before = os.getloadavg()
    floor = run_one(0.0, 0.0)
    delayed = run_one(args.down, args.up)
    load_after = os.getloadavg()
    report("no delay (the host's floor):", floor)
    report(f"{1000 * args.down:g} ms down, {1000 * args.up:g} ms up:", delayed)
    print(f"load average (1 min) {load_before[0]:.2f} before, {load_after[0]:.2f} after, on {os.cpu_count()} CPUs")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv, __doc__.splitlines()[0], "bench_stamps")
    config = write_case(args.out, args.areas, args.iterations)
    measure(args, lambda down_s, up_s: run(args.out, config, down_s, up_s))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
