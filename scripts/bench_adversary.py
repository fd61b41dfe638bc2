"""Replay, amplification and flood measurements against real processes on 127.0.0.1.

    python scripts/bench_adversary.py --out /tmp/adv                       # this checkout
    git archive c347a6f src | tar -x -C /tmp/v1                            # an older version, e.g. protocol 1
    python scripts/bench_adversary.py --src /tmp/v1/src --out /tmp/adv-v1  # ... measured the same way

1. A wait-all run of the default case is recorded by a UDP relay in front of agent 1 (both directions).
2. Replay into a fresh agent: a new agent process for area 1 (same key) talks to a socket of this
   script, which sends it the recorded coordinator datagrams. Accepted = the agent exits 0 on the old
   Shutdown (and writes setpoints); refused = it keeps saying Hello.
3. Replay into a new coordinator: the recorded agent datagrams are sent to a new coordinator (same
   keys); then one recorded Hello alone to another new one. Amplification = bytes the coordinator sent
   back to the replaying address / bytes replayed, over the coordinator's registration timeout.
4. Flood: the convergence wall time (summary.json ``iterating_wall_s``) of wait-all runs, clean and
   with a keyless flood at ``--flood-rate`` datagrams/s into the coordinator port from the first
   iteration on (datagrams shaped as area 1's Hello, so each costs an HMAC), ``--reps`` of each,
   interleaved; the ratio of the medians is the slowdown.

5. Insiders (``--part insider``; an agent holding one area's key, run as tests/insider_agent.py: the real
   agent with its output patched). Solve lies (``--solve-insider-area``, default 5) on the default case,
   wait-all, one run each: clean, ``subtol`` (gamma + 9e-5 on every shared entry, every PV p and q 1.9 %
   of its rating off), ``iteration:3-6`` (the headers of its updates of iterations 3..6, and of their
   repeats, claim iteration k + 1000): status, objective against the clean run's, iterations,
   convergence wall time. Measurement lies (``--insider-area``, default 4) on the IEEE 123 day in
   ``extods-coordinator --serve --replay --periods 3`` with ``"agent"`` first in the precedence (and a
   30 s period deadline), every agent reading a local profile and the insider adding the other areas'
   loads at x1.5, x10, -1000 kW or 1e300 kW per leg: the coordinator's exit status, converged periods,
   the day's mean objective against the clean day's, ``bad_measurements``, and whether its log holds a
   traceback (``--insider-parts solve,measure``).

The script imports nothing from extods (``--src`` puts another checkout's code first on the path of
every process it starts), so the same measurement runs against any version (the insider agent is this
checkout's tests/insider_agent.py, which patches the other version's agent). Writes ``adversary.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import select
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]


class Procs:
    """Processes started by this script, each in its own session, logs to files; ``close`` stops them."""

    def __init__(self, out: Path, env: dict[str, str]) -> None:
        self.out, self.env, self.procs = out, env, []

    def start(self, name: str, *args: str) -> subprocess.Popen[str]:
        log = open(self.out / f"{name}.log", "w")  # noqa: SIM115  (closed with the process)
        proc = subprocess.Popen([sys.executable, *args], stdout=log, stderr=subprocess.STDOUT, text=True,
                                env=self.env, start_new_session=True)
        self.procs.append(proc)
        return proc

    def close(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in self.procs:
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)


def port_of(log: Path, timeout_s: float = 60.0) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = re.search(r"(?:listening on|coordinator on) udp [^\s;]+:(\d+)", log.read_text() if log.exists() else "")
        if m:
            return int(m.group(1))
        time.sleep(0.05)
    raise SystemExit(f"no listening port in {log}")


def coordinator(procs: Procs, config: Path, keys: Path, out: Path, name: str) -> tuple[subprocess.Popen[str], int]:
    proc = procs.start(name, "-m", "extods.cli.coordinator", "--config", str(config), "--key-dir", str(keys),
                       "--out", str(out), "--port", "0", "--policy", "wait-all", "--quiet")
    return proc, port_of(procs.out / f"{name}.log")


def agent(procs: Procs, area: int, port: int, keys: Path, name: str, *extra: str) -> subprocess.Popen[str]:
    return procs.start(name, "-m", "extods.cli.agent", "--area", str(area), "--coordinator", f"127.0.0.1:{port}",
                       "--key-file", str(keys / f"area-{area}.key"), "--hello-interval", "0.3", *extra)


class Relay(threading.Thread):
    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.target = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.agent: tuple[str, int] | None = None
        self.up: list[bytes] = []
        self.down: list[bytes] = []
        self.stop = threading.Event()
        self.start()

    def run(self) -> None:
        while not self.stop.is_set():
            if select.select([self.sock], [], [], 0.05)[0]:
                data, addr = self.sock.recvfrom(65535)
                if addr == self.target:
                    self.down.append(data)
                    if self.agent:
                        self.sock.sendto(data, self.agent)
                else:
                    self.agent = addr
                    self.up.append(data)
                    self.sock.sendto(data, self.target)


def drain(sock: socket.socket, seconds: float) -> list[bytes]:
    got, deadline = [], time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        if select.select([sock], [], [], left)[0]:
            got.append(sock.recvfrom(65535)[0])
    return got


def write_config(base: Path, out: Path, areas: int, register_timeout_s: float) -> Path:
    text = base.read_text()
    text = re.sub(r'^feeder = "([^"]+)"', lambda m: f'feeder = "{(base.parent / m.group(1)).resolve()}"', text,
                  flags=re.MULTILINE)
    text = re.sub(r"^register_timeout_s = .*$", f"register_timeout_s = {register_timeout_s}", text, flags=re.MULTILINE)
    text = re.sub(r"^areas = \d+", f"areas = {areas}", text, flags=re.MULTILINE)
    path = out / f"case-{register_timeout_s:g}.toml"
    path.write_text(text)
    return path


def iterations_done(out: Path) -> int:
    try:
        return max(0, len((out / "iterations.csv").read_text().splitlines()) - 1)
    except FileNotFoundError:
        return 0


def flood(port: int, stop: threading.Event, rate: float, header: bytes, sent: list[int]) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk = [header + os.urandom(102) for _ in range(256)]
    start, n = time.monotonic(), 0
    while not stop.is_set():
        due = int((time.monotonic() - start) * rate)
        while n < due:
            with contextlib.suppress(OSError):
                sock.sendto(junk[n % 256], ("127.0.0.1", port))
            n += 1
        time.sleep(0.0005)
    sent.append(n)
    sock.close()


def one_run(procs: Procs, config: Path, keys: Path, out: Path, areas: int, rate: float, header: bytes,
            name: str) -> dict[str, Any]:
    coord, port = coordinator(procs, config, keys, out, f"{name}-coordinator")
    agents = [agent(procs, a, port, keys, f"{name}-agent-{a}") for a in range(1, areas + 1)]
    stop, sent = threading.Event(), []
    thread = threading.Thread(target=flood, args=(port, stop, rate, header, sent), daemon=True)
    if rate > 0:
        while iterations_done(out) < 1 and coord.poll() is None:
            time.sleep(0.01)
        thread.start()
    coord.wait(600)
    stop.set()
    if rate > 0:
        thread.join(5)
    for proc in agents:
        proc.wait(30)
    summary = json.loads((out / "summary.json").read_text())
    return {"converged": summary["converged"], "iterations": summary["iterations"],
            "objective": summary["objective"], "iterating_wall_s": summary.get("iterating_wall_s"),
            "flood_sent": sent[0] if sent else 0, "drops": summary.get("drops", {})}


INSIDER = REPO / "tests" / "insider_agent.py"
MEASUREMENT_LIES = ("x1.5", "x10", "-1000", "1e300")


def insider(procs: Procs, area: int, port: int, keys: Path, name: str, lie: str, *extra: str) -> subprocess.Popen[str]:
    return procs.start(name, str(INSIDER), lie, "--area", str(area), "--coordinator", f"127.0.0.1:{port}",
                       "--key-file", str(keys / f"area-{area}.key"), "--hello-interval", "0.3", *extra)


def solve_lie_run(procs: Procs, config: Path, keys: Path, out: Path, areas: int, area: int, lie: str) -> dict[str, Any]:
    coord, port = coordinator(procs, config, keys, out, f"{out.name}-coordinator")
    for a in range(1, areas + 1):
        if a == area and lie != "clean":
            insider(procs, a, port, keys, f"{out.name}-insider-{a}", lie)
        else:
            agent(procs, a, port, keys, f"{out.name}-agent-{a}")
    rc = coord.wait(900)
    summary = json.loads((out / "summary.json").read_text())
    check = summary.get("final_check") or {}
    return {"exit": rc, "status": summary["status"], "converged": summary["converged"],
            "iterations": summary["iterations"], "objective": summary["objective"],
            "iterating_wall_s": summary.get("iterating_wall_s"),
            "disagreeing_areas": check.get("disagreeing_areas"),
            "wrong_iteration": summary.get("coordinator_counters", {}).get("wrong_iteration", 0),
            "message": summary.get("message", "")[:200]}


def day_config(out: Path, day: Path) -> tuple[Path, Path]:
    """The IEEE 123 day with "agent" first in the precedence and a 30 s period deadline (a period that does not
    converge costs that, not 0.8 x 15 min), and the agents' local profile (loads x0.9)."""
    text = day.read_text()
    text = re.sub(r'^feeder = "([^"]+)"', lambda m: f'feeder = "{(day.parent / m.group(1)).resolve()}"', text,
                  flags=re.MULTILINE)
    text = re.sub(r'^csv = "([^"]+)"', lambda m: f'csv = "{(day.parent / m.group(1)).resolve()}"', text,
                  flags=re.MULTILINE)
    text = re.sub(r"^precedence = \[", 'precedence = ["agent", ', text, flags=re.MULTILINE)
    text = re.sub(r"^\[operation\]$", "[operation]\ndeadline_s = 30.0", text, count=1, flags=re.MULTILINE)
    path = out / "day-agent-first.toml"
    path.write_text(text)
    meters = out / "meters.csv"
    meters.write_text("period,loads\n0,0.9\n1,0.9\n2,0.9\n")
    return path, meters


def other_loads(procs: Procs, config: Path, area: int, out: Path) -> Path:
    """A JSON map of the other areas' loads (name -> nominal kW per leg), from the public feeder file."""
    path = out / f"loads-not-of-area-{area}.json"
    code = ("import json, sys; from extods.case.config import load_config; from extods.case.prepared import "
            "prepare_case; c = prepare_case(load_config(sys.argv[1])); a = int(sys.argv[2]); "
            "json.dump({ld.name: list(ld.kw) for ld in c.feeder.loads if c.partition.bus_area[ld.bus] != a}, "
            "open(sys.argv[3], 'w'))")
    subprocess.run([sys.executable, "-c", code, str(config), str(area), str(path)], env=procs.env, check=True)
    return path


def measurement_lie_run(procs: Procs, config: Path, meters: Path, others: Path, keys: Path, out: Path, areas: int,
                        area: int, lie: str) -> dict[str, Any]:
    name = out.name
    log = procs.out / f"{name}-coordinator.log"
    coord = procs.start(f"{name}-coordinator", "-m", "extods.cli.coordinator", "--config", str(config), "--serve",
                        "--replay", "--periods", "3", "--key-dir", str(keys), "--out", str(out), "--port", "0",
                        "--policy", "wait-all")
    port = port_of(log)
    for a in range(1, areas + 1):
        extra = ("--profile", str(meters))
        if a == area and lie != "clean":
            insider(procs, a, port, keys, f"{name}-insider-{a}", f"measure:{lie}:{others}", *extra)
        else:
            agent(procs, a, port, keys, f"{name}-agent-{a}", *extra)
    rc = coord.wait(900)
    rows = (out / "periods.csv").read_text().splitlines() if (out / "periods.csv").exists() else []
    header = rows[0].split(",") if rows else []
    cells = [dict(zip(header, r.split(","), strict=False)) for r in rows[1:]]
    objectives = [float(c["objective"]) for c in cells if c.get("objective")]
    summary_path = out / "operation_summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    return {"exit": rc, "periods_run": len(cells), "converged_periods": sum(c.get("converged") == "1" for c in cells),
            "objective_mean": statistics.mean(objectives) if objectives else None,
            "bad_measurements": summary.get("bad_measurements"), "status": summary.get("status"),
            "traceback": "Traceback" in log.read_text()}


def insider_part(procs: Procs, args: argparse.Namespace, out: Path, keys: Path, config: Path) -> dict[str, Any]:
    result: dict[str, Any] = {"area": args.insider_area, "solve_area": args.solve_insider_area}
    if "solve" in args.insider_parts:
        area = args.solve_insider_area
        solve = {lie: solve_lie_run(procs, config, keys, out / f"solve-{lie.replace(':', '_')}", args.areas, area,
                                    lie) for lie in ("clean", "subtol", "iteration:3-6")}
        clean = solve["clean"]["objective"]
        for r in solve.values():
            r["objective_rel_to_clean"] = (r["objective"] - clean) / clean if r["objective"] and clean else None
        result["solve_lies"] = solve
    if "measure" in args.insider_parts:
        result["measurement_lies"] = measurement_lies(procs, args, out, keys)
    return result


def measurement_lies(procs: Procs, args: argparse.Namespace, out: Path, keys: Path) -> dict[str, Any]:
    area = args.insider_area
    day, meters = day_config(out, Path(args.day_config))
    others = other_loads(procs, day, area, out)
    measured = {lie: measurement_lie_run(procs, day, meters, others, keys, out / f"measure-{lie}", args.areas, area,
                                         lie) for lie in ("clean", *MEASUREMENT_LIES)}
    base = measured["clean"]["objective_mean"]
    for r in measured.values():
        r["objective_rel_to_clean"] = (r["objective_mean"] - base) / base \
            if r["objective_mean"] is not None and base else None
    return measured


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(REPO / "configs" / "ieee123_5area.toml"))
    ap.add_argument("--areas", type=int, default=5)
    ap.add_argument("--src", help="run this checkout's src/ instead of the installed extods")
    ap.add_argument("--reps", type=int, default=3, help="flood: runs of each kind (default 3)")
    ap.add_argument("--flood-rate", type=float, default=20_000.0)
    ap.add_argument("--part", choices=("all", "wire", "insider"), default="all",
                    help="wire: parts 1-4 (replay, flood); insider: part 5; all: both")
    ap.add_argument("--insider-area", type=int, default=4, help="the area whose measurements lie")
    ap.add_argument("--solve-insider-area", type=int, default=5,
                    help="the area whose solves lie (default 5: 10 PV units in the default case; area 4 has none)")
    ap.add_argument("--insider-parts", default="solve,measure", help="solve, measure or both (comma separated)")
    ap.add_argument("--day-config", default=str(REPO / "configs" / "ieee123_5area_day.toml"))
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if args.src:
        env["PYTHONPATH"] = str(Path(args.src).resolve()) + os.pathsep + env.get("PYTHONPATH", "")
    procs = Procs(out, env)
    result: dict[str, Any] = {"src": args.src or "installed", "areas": args.areas}
    try:
        config = write_config(Path(args.config), out, args.areas, 60.0)
        short = write_config(Path(args.config), out, args.areas, 10.0)
        keys = out / "keys"
        if not keys.exists():
            subprocess.run([sys.executable, "-c", "import sys; from extods.cli.main import main; sys.exit(main())",
                            "keys", "--config", str(config), "--out", str(keys)], env=env, check=True)

        if args.part in ("all", "insider"):
            result["insider"] = insider_part(procs, args, out, keys, config)
        if args.part == "insider":
            raise _Done
        # 1. the recording
        coord, port = coordinator(procs, config, keys, out / "recorded", "recorded-coordinator")
        relay = Relay(port)
        agent(procs, 1, relay.port, keys, "recorded-agent-1", "--setpoints-out", str(out / "recorded-agent-1.csv"))
        for a in range(2, args.areas + 1):
            agent(procs, a, port, keys, f"recorded-agent-{a}")
        coord.wait(300)
        relay.stop.set()
        relay.join(2)
        up, down = relay.up, relay.down
        hello = next(d for d in up if d[3] == 1)
        result["recorded"] = {"uplink_datagrams": len(up), "downlink_datagrams": len(down), "hello_bytes": len(hello),
                              "version": hello[2]}

        # 2. replay into a fresh agent
        fake = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        fake.bind(("127.0.0.1", 0))
        fake.settimeout(60)
        csv = out / "replayed-agent-1.csv"
        proc = agent(procs, 1, fake.getsockname()[1], keys, "replayed-agent-1", "--setpoints-out", str(csv))
        _, agent_addr = fake.recvfrom(65535)
        for data in down:
            fake.sendto(data, agent_addr)
            time.sleep(0.002)
        heard = drain(fake, 5.0)
        exited = proc.poll()
        if exited is None:
            proc.terminate()
            proc.wait(10)
        fake.close()
        recorded_csv = (out / "recorded-agent-1.csv").read_text() if (out / "recorded-agent-1.csv").exists() else None
        result["replay_into_agent"] = {
            "replayed_datagrams": len(down), "agent_exited_on_replayed_shutdown": exited == 0,
            "setpoints_written": csv.exists(),
            "setpoints_identical_to_recorded": csv.exists() and csv.read_text() == recorded_csv,
            "agent_reply_types": sorted({d[3] for d in heard})}

        # 3. replay into a new coordinator: the whole uplink, then one Hello alone
        for label, datagrams in (("all_uplink", up), ("one_hello", [hello])):
            coord, port2 = coordinator(procs, short, keys, out / f"replayed-{label}", f"replayed-{label}-coordinator")
            attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            attacker.bind(("127.0.0.1", 0))
            back: list[bytes] = []
            for data in datagrams:
                attacker.sendto(data, ("127.0.0.1", port2))
                back += drain(attacker, 0.002)
            while coord.poll() is None:
                back += drain(attacker, 0.2)
            back += drain(attacker, 0.5)
            attacker.close()
            bytes_in, bytes_out = sum(map(len, datagrams)), sum(map(len, back))
            result[f"replay_into_coordinator_{label}"] = {
                "datagrams_in": len(datagrams), "bytes_in": bytes_in, "datagrams_out": len(back),
                "bytes_out": bytes_out, "amplification": bytes_out / bytes_in,
                "types_out": sorted({d[3] for d in back}),
                "status": json.loads((out / f"replayed-{label}" / "summary.json").read_text())["status"]}

        # 4. flood
        header = hello[:4] + bytes(8) + hello[12:14] + bytes(12)  # area 1's Hello header, seq/iteration 0
        runs: dict[str, list[dict[str, Any]]] = {"clean": [], "flood": []}
        for rep in range(args.reps):
            for kind, rate in (("clean", 0.0), ("flood", args.flood_rate)):
                runs[kind].append(one_run(procs, config, keys, out / f"{kind}-{rep}", args.areas, rate, header,
                                          f"{kind}-{rep}"))
        med = {k: statistics.median(r["iterating_wall_s"] for r in v) for k, v in runs.items()}
        result["flood"] = {"rate_per_s": args.flood_rate, "reps": args.reps, "runs": runs,
                           "median_iterating_wall_s": med, "slowdown_ratio": med["flood"] / med["clean"],
                           "all_converged": all(r["converged"] for v in runs.values() for r in v)}
    except _Done:
        pass
    finally:
        procs.close()
    (out / "adversary.json").write_text(json.dumps(result, indent=2))
    short_view = {k: v for k, v in result.items() if k not in ("flood", "insider")}
    print(json.dumps(short_view, indent=2))
    if "flood" in result:
        f = result["flood"]
        print(f"flood {f['rate_per_s']:g}/s: median iterating wall {f['median_iterating_wall_s']}, "
              f"slowdown x{f['slowdown_ratio']:.2f}, all converged: {f['all_converged']}, "
              f"sent {[r['flood_sent'] for r in f['runs']['flood']]}")


    if "insider" in result:
        ins = result["insider"]
        print(f"insider: solve lies by area {ins['solve_area']}, measurement lies by area {ins['area']}")
        for lie, r in ins.get("solve_lies", {}).items():
            print(f"  {lie:14s} {r['status']:13s} iterations {r['iterations']:4d}  "
                  f"objective {r['objective_rel_to_clean']}  iterating {r['iterating_wall_s']} s  "
                  f"wrong_iteration {r['wrong_iteration']}")
        for lie, r in ins.get("measurement_lies", {}).items():
            print(f"  measure {lie:7s} exit {r['exit']} converged {r['converged_periods']}/{r['periods_run']}  "
                  f"objective {r['objective_rel_to_clean']}  bad_measurements {r['bad_measurements']}  "
                  f"traceback {r['traceback']}")


class _Done(Exception):
    """The parts asked for are done."""


if __name__ == "__main__":
    main()
