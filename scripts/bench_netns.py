"""The stamps benchmark across network namespaces: a coordinator and one agent per area, each in a namespace of
its own, joined by veth pairs, delays applied by the user-space delay line (issue 17's deployment).

Creates namespaces ``extods-bc`` (coordinator) and ``extods-ba1``.. (agents), one veth pair per area on
10.231.N.0/30 (coordinator .1, agent .2), runs ``extods-coordinator`` and ``extods-agent`` in them with the same
case, clocks and delays as ``bench_stamps.py``, prints the same tables and removes every namespace it made,
whatever happens. Needs root (``ip netns``); it touches no address outside the namespaces it creates.

    sudo PYTHONPATH=src python scripts/bench_netns.py [--areas 5] [--down 0.02] [--up 0.02] [--iterations 60]
        [--out out/bench_netns]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_stamps import measure, parse_args, samples_of, write_case

PREFIX = "extods-b"
PORT = 47_000


def ip(*args: str) -> None:
    res = subprocess.run(["ip", *args], check=False, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"bench_netns: ip {' '.join(args)}: {res.stderr.strip() or f'exit {res.returncode}'}")


def make_namespaces(areas: int, made: list[str]) -> None:
    """The coordinator's namespace and one per agent, each agent joined to the coordinator by its own veth pair;
    each is appended to ``made`` as soon as it exists, so that a failure half-way leaves nothing behind."""
    coord = f"{PREFIX}c"
    ip("netns", "add", coord)
    made.append(coord)
    ip("-n", coord, "link", "set", "lo", "up")
    for area in range(1, areas + 1):
        ns = f"{PREFIX}a{area}"
        ip("netns", "add", ns)
        made.append(ns)
        ip("-n", ns, "link", "set", "lo", "up")
        ip("link", "add", f"xbc{area}", "netns", coord, "type", "veth", "peer", "name", f"xba{area}", "netns", ns)
        ip("-n", coord, "addr", "add", f"10.231.{area}.1/30", "dev", f"xbc{area}")
        ip("-n", ns, "addr", "add", f"10.231.{area}.2/30", "dev", f"xba{area}")
        ip("-n", coord, "link", "set", f"xbc{area}", "up")
        ip("-n", ns, "link", "set", f"xba{area}", "up")


def run(out: Path, config: Path, areas: int, down_s: float, up_s: float) -> dict[int, dict[str, list[float]]]:
    """One run across the namespaces behind the delay line; per area the samples (ms) minus the applied delays."""
    imp = out / f"delays-{down_s:g}-{up_s:g}.toml"
    imp.write_text(f'[defaults]\ndownlink = {{ dist = "constant", value_s = {down_s!r} }}\n'
                   f'uplink = {{ dist = "constant", value_s = {up_s!r} }}\n', encoding="utf-8")
    run_dir, keys = out / f"run-{down_s:g}-{up_s:g}", out / "keys"
    coord = subprocess.Popen(["ip", "netns", "exec", f"{PREFIX}c", sys.executable, "-m", "extods.cli.coordinator",
                              "--config", str(config), "--host", "0.0.0.0", "--port", str(PORT), "--key-dir",
                              str(keys), "--impairment", str(imp), "--policy", "wait-all", "--out", str(run_dir),
                              "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    agents = [subprocess.Popen(["ip", "netns", "exec", f"{PREFIX}a{a}", sys.executable, "-m", "extods.cli.agent",
                                "--area", str(a), "--coordinator", f"10.231.{a}.1:{PORT}", "--key-file",
                                str(keys / f"area-{a}.key"), "--impairment", str(imp), "--quiet"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for a in range(1, areas + 1)]
    try:
        _, err = coord.communicate(timeout=600)
        if coord.returncode not in (0, 1):
            raise SystemExit(f"bench_netns: the coordinator failed ({coord.returncode}): {err.strip()[-500:]}")
    finally:
        for agent in agents:
            try:
                agent.wait(timeout=20)
            except subprocess.TimeoutExpired:
                agent.kill()
    summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    shim = summary.get("shim", {})
    print(f"  ({down_s * 1000:g}/{up_s * 1000:g} ms) receipts stamped: {summary.get('receive_stamps')}; "
          f"delay line: {shim.get('release_timer', 'loop')}, late {1000 * shim.get('late_mean_s', 0.0):.2f} ms "
          f"on average; {summary['iterations']} iterations, status {summary['status']}")
    return samples_of(run_dir, down_s, up_s)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv, __doc__.splitlines()[0], "bench_netns")
    if os.geteuid() != 0:
        raise SystemExit("bench_netns: needs root for ip netns (run it with sudo)")
    config = write_case(args.out, args.areas, args.iterations)
    if not (args.out / "keys").is_dir():
        subprocess.run([sys.executable, "-c", "import sys; from extods.cli.main import main; sys.exit(main())",
                        "keys", "--config", str(config), "--out", str(args.out / "keys")], check=True,
                       capture_output=True)
    made: list[str] = []
    try:
        make_namespaces(args.areas, made)
        measure(args, lambda down_s, up_s: run(args.out, config, args.areas, down_s, up_s))
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], check=False, capture_output=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
