"""What fragments cost (docs/protocol.md section 18): bytes per fragment, CPU per message, delivery under loss.

In process, the reference codec on both ends of one session (no sockets: the cost of the format itself). For
Broadcasts of several sizes (a generic large message: n shared entries are 16 n bytes of body), at the datagram
limit ``--limit`` (default 1200):

- fragments per message, bytes on the wire and the overhead against the same message in one datagram (what
  the format adds: 42 bytes of header and tag per extra datagram plus the Fragment's own few bytes);
- CPU per message, encode at the sender plus decode (and reassembly) at the receiver: this thread's CPU time
  (``time.thread_time``, so that time the process waits for a core on a loaded host is not counted), median of
  ``--reps`` repetitions, against the same message in one datagram (the baseline, measured in the same run) where one
  datagram can carry it (at most 65 507 bytes);
- the share of messages delivered when each datagram is lost independently with probability ``--loss``
  (``--trials`` messages; a lost fragment loses its message, so this is about (1 - loss) ** fragments).

With ``--sim``, also a whole run in the simulator (the default case, wait-all, 10 ms each way, random loss
``--sim-loss``) at the 1200-byte limit and at ``--sim-limit``: iterations, objective, datagrams sent, messages
lost incomplete and the run's virtual time.

    PYTHONPATH=src python scripts/bench_fragments.py [--limit 1200] [--reps 200] [--loss 0.01,0.05]
        [--trials 2000] [--sim] [--sim-limit 300] [--sim-loss 0.03] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import sys
import time

import numpy as np

from extods.wire import Broadcast, Codec

SIZES = (40, 96, 500, 2000, 4000, 16000)  # shared entries per Broadcast: 0.7 kB .. 256 kB of body
WHOLE_LIMIT = 65507
NA, NC, KEY = b"a" * 16, b"c" * 16, bytes(range(32))


def pair(limit: int) -> tuple[Codec, Codec]:
    coord = Codec(sender_id=0, keys={1: KEY}, max_send_bytes=limit)
    agent = Codec(sender_id=1, keys={1: KEY})
    coord.open_session(1, NA, NC)
    agent.open_session(0, NA, NC)
    return coord, agent


def cpu_per_message_s(limit: int, msg: Broadcast, reps: int) -> float:
    """Median CPU seconds to encode ``msg`` and decode every datagram of it, at datagram limit ``limit``."""
    coord, agent = pair(limit)
    times = []
    for k in range(reps):
        start = time.thread_time()
        datagrams = coord.encode_datagrams(msg, to=1)
        got = [g for d in datagrams if (g := agent.decode(d, now=float(k))) is not None]
        times.append(time.thread_time() - start)
        assert len(got) == 1 and got[0].message.iteration == msg.iteration
    return statistics.median(times)


def delivered_share(limit: int, msg: Broadcast, loss: float, trials: int, seed: int) -> float:
    """Share of ``trials`` copies of ``msg`` that arrive whole when each datagram is lost with ``loss``."""
    rng = random.Random(seed)
    coord, agent = pair(limit)
    arrived = 0
    for k in range(trials):
        datagrams = [d for d in coord.encode_datagrams(msg, to=1) if rng.random() >= loss]
        arrived += sum(1 for d in datagrams if agent.decode(d, now=float(k)) is not None)
    return arrived / trials


def row(n: int, args: argparse.Namespace, losses: list[float]) -> dict[str, object]:
    msg = Broadcast(iteration=7, tau=np.linspace(0, 1, n), lam=np.linspace(1, 2, n), t1=1.7e9)
    coord, _ = pair(args.limit)
    datagrams = coord.encode_datagrams(msg, to=1)
    whole = len(pair(WHOLE_LIMIT)[0].encode_datagrams(msg, to=1)[0]) if n * 16 < WHOLE_LIMIT - 100 else None
    body = sum(len(d) for d in datagrams) if len(datagrams) == 1 else None
    wire = sum(len(d) for d in datagrams)
    reps = max(30, args.reps * 40 // max(40, n))  # fewer repetitions of the big ones
    cpu = cpu_per_message_s(args.limit, msg, reps)
    base = cpu_per_message_s(WHOLE_LIMIT, msg, reps) if whole is not None else None
    out: dict[str, object] = {
        "shared_entries": n, "fragments": len(datagrams), "wire_bytes": wire,
        "whole_datagram_bytes": whole if whole is not None else body,
        "overhead_bytes_per_fragment": ((wire - whole) / (len(datagrams) - 1)
                                        if whole is not None and len(datagrams) > 1 else None),
        "overhead_percent": 100.0 * (wire - whole) / whole if whole is not None else None,
        "cpu_us_per_message": cpu * 1e6, "cpu_us_whole": base * 1e6 if base is not None else None,
        "cpu_ratio": cpu / base if base else None, "reps": reps,
    }
    for loss in losses:
        out[f"delivered_at_loss_{loss:g}"] = delivered_share(args.limit, msg, loss, args.trials, seed=n)
    return out


def sim_rows(limits: list[int], loss: float) -> list[dict[str, object]]:
    """One simulated wait-all run of the default case per datagram limit, over a path losing ``loss``."""
    from pathlib import Path

    from extods.case.config import load_config
    from extods.case.prepared import prepare_case
    from extods.impairment import Impairment
    from extods.policy import make_policy
    from extods.sim.runner import Simulation

    link = {"dist": "constant", "value_s": 0.01}
    impairment = Impairment.from_dict({"defaults": {"downlink": link, "uplink": link,
                                                    "loss": {"kind": "random", "p": loss}}})
    rows = []
    for limit in limits:
        cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "ieee123_5area.toml")
        cfg.network.max_datagram_bytes = limit
        s = Simulation(prepare_case(cfg), make_policy("wait-all"), impairment, seed=3).run()
        rows.append({"limit": limit, "loss": loss, "converged": s["converged"], "iterations": s["iterations"],
                     "objective": s["objective"], "virtual_time_s": s["virtual_time_s"],
                     "datagrams": sum(r["count"] for r in s["packet_bytes"].values()),
                     "lost_in_network": s["datagrams_lost_in_network"],
                     "incomplete_message": s["drops"].get("incomplete_message", 0)})
    return rows


def fmt(value: object, spec: str = ".1f") -> str:
    if value is None:  # one datagram carries it (no extra fragment), or none can (no baseline)
        return "-"
    return format(value, spec) if isinstance(value, float) else str(value)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--limit", type=int, default=1200, help="datagram limit in bytes (default 1200)")
    p.add_argument("--reps", type=int, default=200, help="repetitions per size for the CPU medians (default 200)")
    p.add_argument("--loss", default="0.01,0.05", help="per-datagram loss probabilities (default 0.01,0.05)")
    p.add_argument("--trials", type=int, default=2000, help="messages per loss probability (default 2000)")
    p.add_argument("--sim", action="store_true", help="also simulate a lossy run at 1200 B and at --sim-limit")
    p.add_argument("--sim-limit", type=int, default=300, help="the small datagram limit of --sim (default 300)")
    p.add_argument("--sim-loss", type=float, default=0.03, help="per-datagram loss of --sim (default 0.03)")
    p.add_argument("--json", help="also write the rows to this JSON file")
    args = p.parse_args()
    losses = [float(x) for x in args.loss.split(",") if x]
    rows = [row(n, args, losses) for n in SIZES]
    print(f"datagram limit {args.limit} B; load average {os.getloadavg()[0]:.1f} "
          "(CPU: this thread's CPU time, not wall time)")
    head = ["entries", "fragments", "wire B", "whole B", "B/extra fragment", "overhead %", "CPU us", "whole us",
            "ratio", *[f"delivered @ {x:g}" for x in losses]]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        cells = [r["shared_entries"], r["fragments"], r["wire_bytes"], fmt(r["whole_datagram_bytes"]),
                 fmt(r["overhead_bytes_per_fragment"]), fmt(r["overhead_percent"], ".2f"),
                 fmt(r["cpu_us_per_message"]), fmt(r["cpu_us_whole"]), fmt(r["cpu_ratio"], ".2f"),
                 *[fmt(r[f"delivered_at_loss_{x:g}"], ".3f") for x in losses]]
        print("| " + " | ".join(str(c) for c in cells) + " |")
    sims = sim_rows([1200, args.sim_limit], args.sim_loss) if args.sim else []
    if sims:
        print(f"\nsimulated: default case, wait-all, 10 ms each way, {args.sim_loss:g} random loss per datagram")
        print("| limit B | converged | iterations | objective | datagrams | lost in network | messages lost "
              "incomplete | virtual time s |")
        print("|---|---|---|---|---|---|---|---|")
        for r in sims:
            print(f"| {r['limit']} | {r['converged']} | {r['iterations']} | {r['objective']:.10g} | {r['datagrams']} "
                  f"| {r['lost_in_network']} | {r['incomplete_message']} | {r['virtual_time_s']:.2f} |")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"limit": args.limit, "rows": rows, "sim": sims}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
