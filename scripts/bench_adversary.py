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

5. Registration under floods from other loopback hosts (``registration``): the time from the coordinator's
   bind to its first broadcast (summary.json ``iterations_start_s``) of wait-all runs, clean, with each
   area's recorded first Hello replayed at ``--replay-rate`` per area (default 100/s) from 50 addresses
   127.0.2.x, and with keyless Hello-shaped datagrams at ``--keyless-rate`` per area (default 1000/s)
   from 100 addresses 127.0.3.x, both running from the coordinator's bind on.
6. Session-shaped keyless flood (``session-flood``): like 4, but the datagrams copy a live session
   datagram's header (area 1's session id, behind a relay) and come from 127.0.4.1, at ``--flood-rate``.
7. Oversized acks (``big-acks``): 65 000-byte ConfigAck-shaped datagrams in area 1's live session at
   ``--big-ack-rate`` (150/s) from the first iteration on. Keyless: protocol version 3 drops them by size
   before the tag, so an insider's (valid tag) would cost the same; a version 2 coordinator computes their
   tag over 65 kB and then drops them, which is cheaper than an insider's (whose body it decoded).
8. Configuration transfer (``transfer``): a 3800-chunk configuration (1100 bytes a chunk) through the
   coordinator's ConfigTransfer and an agent's ChunkAssembler in one process, every ack answered:
   coordinator CPU seconds (``time.process_time`` around its calls only) and ack bytes / configuration
   bytes (acks encoded as datagrams).

9. A restarted agent in ``--serve`` (``serve-rejoin``): ``configs/ieee123_5area_day.toml`` served with 10 s
   periods; after period 1 agent 3 is stopped and started again, clean or with the floods of 5 running
   from then on: its time from process start to registered (its log line), and the periods after the
   restart that fell back or did not converge.

10. Insiders (``insider``; ``--part insider`` runs only this, ``--part wire`` everything else; an agent holding
   one area's key, run as tests/insider_agent.py: the real agent with its output patched). Solve lies
   (``--solve-insider-area``, default 5) on the default case, wait-all, one run each: clean, ``subtol``
   (gamma + 9e-5 on every shared entry, every PV p and q 1.9 % of its rating off), ``iteration:3-6`` (the
   headers of its updates of iterations 3..6, and of their repeats, claim iteration k + 1000): status,
   objective against the clean run's, iterations, convergence wall time. Measurement lies
   (``--insider-area``, default 4) on the IEEE 123 day in ``extods-coordinator --serve --replay --periods 3``
   with ``"agent"`` first in the precedence (and a 30 s period deadline), every agent reading a local
   profile and the insider adding the other areas' loads at x1.5, x10, -1000 kW or 1e300 kW per leg: the
   coordinator's exit status, converged periods, the day's mean objective against the clean day's,
   ``bad_measurements``, and whether its log holds a traceback (``--insider-parts solve,measure``). The
   insider agent is this checkout's tests/insider_agent.py, which patches the other version's agent.

Every flood is sent by a process of its own (``Flooder``: this script run as ``--flood-child``, started before
the run it floods), a batch of up to 64 datagrams per sendmmsg(2) call, waking only when the next batch is due
(every 3.2 ms at 20 000/s, at each datagram at 150/s), so it shares no interpreter lock with the relay of area 1
and costs the 2-core host as little as a flood of that rate can (about 12 % of a core at 20 000/s of 150-byte
datagrams on loopback, most of it the kernel's delivery).

``--scenarios`` picks some (comma-separated; default all, or what ``--part`` says). The script imports
nothing from extods (``--src`` puts another checkout's code first on the path of every process it starts;
the transfer runs in such a process), so the same measurement runs against any version. Writes
``adversary.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import os
import re
import select
import signal
import socket
import statistics
import struct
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


FLOOD_BATCH = 64  # datagrams per sendmmsg call at most
FLOOD_MAX_SLEEP_S = 0.005  # the flooder sleeps at most this long between batches (fewer: a smaller batch)


class _Iovec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


class _Msghdr(ctypes.Structure):
    _fields_ = [("msg_name", ctypes.c_void_p), ("msg_namelen", ctypes.c_uint32), ("msg_iov", ctypes.POINTER(_Iovec)),
                ("msg_iovlen", ctypes.c_size_t), ("msg_control", ctypes.c_void_p), ("msg_controllen", ctypes.c_size_t),
                ("msg_flags", ctypes.c_int)]


class _Mmsghdr(ctypes.Structure):
    _fields_ = [("msg_hdr", _Msghdr), ("msg_len", ctypes.c_uint)]


def mmsg_sender(socks: list[socket.socket], datagrams: list[bytes], port: int) -> Any:
    """A function (socket index, first datagram, count) -> sent, one sendmmsg(2) call for the whole batch
    (Linux, through ctypes); None where there is no sendmmsg (then one sendto per datagram)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        sendmmsg = libc.sendmmsg
    except (OSError, AttributeError):
        return None
    sendmmsg.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int]
    dest = ctypes.create_string_buffer(struct.pack("=H", socket.AF_INET) + struct.pack("!H", port)
                                       + socket.inet_aton("127.0.0.1") + bytes(8), 16)
    buffers = [ctypes.create_string_buffer(d, len(d)) for d in datagrams]
    count = len(datagrams) + FLOOD_BATCH  # entry i holds datagram i % len: any batch is one contiguous run
    iovs = (_Iovec * count)()
    msgs = (_Mmsghdr * count)()
    for k in range(count):
        buf = buffers[k % len(buffers)]
        iovs[k].iov_base, iovs[k].iov_len = ctypes.addressof(buf), len(datagrams[k % len(datagrams)])
        hdr = msgs[k].msg_hdr
        hdr.msg_name, hdr.msg_namelen = ctypes.addressof(dest), 16
        hdr.msg_iov, hdr.msg_iovlen = ctypes.pointer(iovs[k]), 1
    size = ctypes.sizeof(_Mmsghdr)
    keep = (buffers, iovs, msgs, dest)

    def send(sock_index: int, first: int, n: int) -> int:
        assert keep
        return max(0, sendmmsg(socks[sock_index].fileno(), ctypes.addressof(msgs) + (first % len(datagrams)) * size,
                               n, 0))

    return send


def flood_child(argv: list[str]) -> None:
    """The flooder's own process: ``PORT RATE HOSTS``; reads the datagrams (each 4-byte length first, then a
    zero length) from stdin, floods until SIGTERM, then prints how many it offered."""
    port, rate, hosts = int(argv[0]), float(argv[1]), argv[2].split(",")
    stopped = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stopped.set())
    socks = []
    for host in hosts:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((host, 0))
        socks.append(sock)
    datagrams = []
    while size := int.from_bytes(sys.stdin.buffer.read(4) or bytes(4), "big"):
        datagrams.append(sys.stdin.buffer.read(size))
    if not datagrams:
        print(0, flush=True)
        return
    batch = mmsg_sender(socks, datagrams, port)
    start, n, batches = time.monotonic(), 0, 0
    while not stopped.is_set():
        due = int((time.monotonic() - start) * rate)
        while n < due:
            count = min(due - n, FLOOD_BATCH)
            if batch is not None:
                batch(batches % len(socks), n, count)
            else:
                for k in range(n, n + count):
                    with contextlib.suppress(OSError):
                        socks[batches % len(socks)].sendto(datagrams[k % len(datagrams)], ("127.0.0.1", port))
            n += count
            batches += 1
        # wake when the next batch is due (a full one, or one datagram at a low rate), not every millisecond:
        # each wake-up of the flooder is a context switch the agents and the coordinator pay for
        per_wake = max(1, min(FLOOD_BATCH, int(rate * FLOOD_MAX_SLEEP_S)))
        time.sleep(max(0.0005, start + (n + per_wake) / rate - time.monotonic()))
    print(n, flush=True)


class Flooder:
    """A flood at ``rate``/s into 127.0.0.1:``port``, a batch at a time from the next of ``hosts`` (loopback), sent
    by a process of its own (``flood_child``: no interpreter lock shared with this script's relay, one sendmmsg
    call per batch, so the flood costs the host as little CPU as it can). The process is started at once and
    floods from ``go(datagrams)`` on (round robin), so its start-up is not charged to the run it floods."""

    def __init__(self, port: int, rate: float, hosts: list[str]) -> None:
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--flood-child", str(port),
                                      repr(rate), ",".join(hosts)], stdin=subprocess.PIPE, stdout=subprocess.PIPE)

    def go(self, datagrams: list[bytes]) -> Flooder:
        assert self.proc.stdin is not None
        self.proc.stdin.write(b"".join(len(d).to_bytes(4, "big") + d for d in datagrams) + bytes(4))
        self.proc.stdin.flush()
        return self

    def stop(self) -> int:
        """Stop it; the number of datagrams it offered."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            out, _ = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        lines = (out or b"").split()
        return int(lines[-1]) if lines else 0


def one_run(procs: Procs, config: Path, keys: Path, out: Path, areas: int, rate: float, header: bytes,
            name: str, *, junk_bytes: int = 102, from_start: bool = False, relay: bool = False,
            datagrams: list[bytes] | None = None, hosts: list[str] | None = None) -> dict[str, Any]:
    """One wait-all run; a flood of ``rate``/s from the first iteration on (``from_start``: from the bind on).

    The flood is ``header`` + random bytes (``junk_bytes``), or ``datagrams`` as given; ``header`` may be a
    function of the relay (area 1 behind it, ``relay``) returning the header once a session datagram passed.
    """
    coord, port = coordinator(procs, config, keys, out, f"{name}-coordinator")
    rel = Relay(port) if relay else None
    sent = []
    flooder = Flooder(port, rate, hosts or ["127.0.0.1"]) if rate > 0 else None

    def flood_now() -> None:
        head = header(rel) if callable(header) else header
        assert flooder is not None
        flooder.go(datagrams or [head + os.urandom(junk_bytes) for _ in range(256)])

    if flooder is not None and from_start:
        flood_now()
    agents = [agent(procs, a, rel.port if (rel and a == 1) else port, keys, f"{name}-agent-{a}")
              for a in range(1, areas + 1)]
    if flooder is not None and not from_start:
        while iterations_done(out) < 1 and coord.poll() is None:
            time.sleep(0.01)
        flood_now()
    coord.wait(600)
    if flooder is not None:
        sent.append(flooder.stop())
    for proc in agents:
        proc.wait(30)
    if rel is not None:
        rel.stop.set()
        rel.join(2)
    summary = json.loads((out / "summary.json").read_text())
    return {"converged": summary["converged"], "iterations": summary["iterations"],
            "objective": summary["objective"], "iterating_wall_s": summary.get("iterating_wall_s"),
            "registered_s": summary.get("iterations_start_s"), "status": summary.get("status"),
            "flood_sent": sent[0] if sent else 0, "drops": summary.get("drops", {}),
            "coordinator_counters": summary.get("coordinator_counters", {})}


def medians(runs: dict[str, list[dict[str, Any]]], key: str) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for kind, rows in runs.items():
        values = [r[key] for r in rows if r[key] is not None]
        out[kind] = statistics.median(values) if values else None
    return out


def interleaved(reps: int, kinds: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """``kinds``: name -> a function of (rep) running one run; run them interleaved, ``reps`` of each."""
    runs: dict[str, list[dict[str, Any]]] = {k: [] for k in kinds}
    for rep in range(reps):
        for kind, run in kinds.items():
            runs[kind].append(run(rep))
    return runs


def capture_hellos(procs: Procs, keys: Path, areas: int) -> dict[int, bytes]:
    """Each area's first Hello, from an agent process pointed at a socket of this script."""
    socks, procs_started, hellos = {}, [], {}
    for a in range(1, areas + 1):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(60)
        socks[a] = sock
        procs_started.append(agent(procs, a, sock.getsockname()[1], keys, f"hello-capture-{a}"))
    for a, sock in socks.items():
        hellos[a] = sock.recvfrom(65535)[0]
        sock.close()
    for proc in procs_started:
        proc.terminate()
        proc.wait(10)
    return hellos


def session_header(msg_type: int) -> Any:
    """A function of the relay: a header copying area 1's live session (id, sender), of ``msg_type``."""
    def make(rel: Relay | None) -> bytes:
        assert rel is not None
        while True:
            live = [d for d in rel.up if d[3] not in (1, 12) and d[4:12] != bytes(8)]
            if live:
                d = live[-1]
                return d[:3] + bytes([msg_type]) + d[4:14] + (2**40).to_bytes(8, "big") + bytes(4)
            time.sleep(0.01)
    return make


def serve_rejoin(procs: Procs, keys: Path, out: Path, name: str, flood: tuple[float, list[bytes], list[str]] | None,
                 periods: int = 6) -> dict[str, Any]:
    """One ``--serve`` day with agent 3 restarted after period 1 (under ``flood``: rate, datagrams, hosts)."""
    day = REPO / "configs" / "ieee123_5area_day.toml"
    run_out = out / name
    proc = procs.start(f"{name}-coordinator", "-m", "extods.cli.coordinator", "--config", str(day), "--serve",
                       "--periods", str(periods), "--period", "10s", "--key-dir", str(keys), "--out", str(run_out),
                       "--port", "0", "--host", "127.0.0.1", "--quiet")
    port = port_of(procs.out / f"{name}-coordinator.log")
    agents = {a: agent(procs, a, port, keys, f"{name}-agent-{a}") for a in range(1, 6)}
    rows_file = run_out / "periods.csv"

    def rows() -> list[str]:
        return rows_file.read_text().splitlines()[1:] if rows_file.exists() else []

    while len(rows()) < 2 and proc.poll() is None:
        time.sleep(0.1)
    agents[3].terminate()
    agents[3].wait(10)
    sent = []
    thread = Flooder(port, flood[0], flood[2]).go(flood[1]) if flood is not None else None
    restarted_after = len(rows())
    agent(procs, 3, port, keys, f"{name}-agent-3-again")
    proc.wait(600)
    if thread is not None:
        sent.append(thread.stop())
    log = (procs.out / f"{name}-agent-3-again.log").read_text()
    m = re.search(r"registered with .*?, ([0-9.]+) s after process start", log)
    header = rows_file.read_text().splitlines()[0].split(",")
    later = [dict(zip(header, r.split(","), strict=False)) for r in rows()[restarted_after:]]
    return {"rejoin_s": float(m.group(1)) if m else None, "periods_after_restart": len(later),
            "fell_back_or_not_converged": sum(1 for r in later if r.get("converged") != "1" or r.get("fallback_used")),
            "flood_sent": sent[0] if sent else 0}


TRANSFER_SNIPPET = r"""
import json, sys, time, collections
import numpy as np
from extods.protocol.config_transfer import ConfigTransfer
from extods.protocol.settings import CoordinatorSettings
from extods.wire.chunks import ChunkAssembler
from extods.wire.codec import Codec
from extods.wire.messages import ConfigAck, Hello2
chunks = int(sys.argv[1])
payload = np.random.default_rng(1).bytes(chunks * 1100)
v3 = "below" in ConfigAck.__dataclass_fields__
transfer = ConfigTransfer({1: payload}, CoordinatorSettings(), counters=collections.Counter())
asm = ChunkAssembler(max_chunks=1 << 20, max_bytes=1 << 30)
codec = Codec(sender_id=1, keys={1: bytes(32)})
codec.open_session(0, b"a" * 16, b"c" * 16)
cpu = 0.0
t = time.process_time()
queue = [a.message for a in transfer.open_session(0.0, 1, Hello2(b"a" * 16, b"c" * 16, b"k" * 16))]
cpu += time.process_time() - t
ack_bytes, acks, got = 0, 0, None
while got is None:
    chunk = queue.pop(0)
    done = asm.add(chunk)
    got = done if done is not None else got
    if v3:
        below, selective = asm.ack_state()
        ack = ConfigAck(chunk.config_id, below, selective)
    else:
        ack = ConfigAck(chunk.config_id, asm.received())
    ack_bytes += len(codec.encode(ack, to=0))
    acks += 1
    t = time.process_time()
    more, _ = transfer.on_ack(0.0, 1, ack)
    cpu += time.process_time() - t
    queue += [a.message for a in more]
assert got == payload
print(json.dumps({"chunks": chunks, "config_bytes": len(payload), "acks": acks, "ack_bytes": ack_bytes,
                  "ack_bytes_ratio": ack_bytes / len(payload), "coordinator_cpu_s": cpu,
                  "largest_ack_bytes_possible": "v3: 381" if v3 else "v2: grows with the chunks"}))
"""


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




SCENARIOS = ("replay", "flood", "registration", "session-flood", "big-acks", "transfer", "serve-rejoin", "insider")
WIRE_SCENARIOS = SCENARIOS[:-1]


def replay_scenarios(procs: Procs, config: Path, short: Path, keys: Path, out: Path, areas: int) -> dict[str, Any]:
    """1-3: the recording, replayed into a fresh agent and into new coordinators."""
    result: dict[str, Any] = {}
    coord, port = coordinator(procs, config, keys, out / "recorded", "recorded-coordinator")
    relay = Relay(port)
    agent(procs, 1, relay.port, keys, "recorded-agent-1", "--setpoints-out", str(out / "recorded-agent-1.csv"))
    for a in range(2, areas + 1):
        agent(procs, a, port, keys, f"recorded-agent-{a}")
    coord.wait(300)
    relay.stop.set()
    relay.join(2)
    up, down = relay.up, relay.down
    hello = next(d for d in up if d[3] == 1)
    result["recorded"] = {"uplink_datagrams": len(up), "downlink_datagrams": len(down), "hello_bytes": len(hello),
                          "version": hello[2]}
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
    return result


def summarize(runs: dict[str, list[dict[str, Any]]], key: str, base: str = "clean") -> dict[str, Any]:
    med = medians(runs, key)
    ratio = {k: (v / med[base] if v is not None and med[base] else None) for k, v in med.items() if k != base}
    return {"runs": runs, f"median_{key}": med, "ratio_to_clean": ratio,
            "all_converged": all(r["converged"] for v in runs.values() for r in v)}


def parse_args() -> tuple[argparse.Namespace, list[str]]:
    """The command line, and the scenarios it chose."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(REPO / "configs" / "ieee123_5area.toml"))
    ap.add_argument("--areas", type=int, default=5)
    ap.add_argument("--src", help="run this checkout's src/ instead of the installed extods")
    ap.add_argument("--reps", type=int, default=3, help="flood: runs of each kind (default 3)")
    ap.add_argument("--flood-rate", type=float, default=20_000.0)
    ap.add_argument("--replay-rate", type=float, default=100.0, help="replayed Hellos per area and second")
    ap.add_argument("--keyless-rate", type=float, default=1000.0, help="keyless Hellos per area and second")
    ap.add_argument("--big-ack-rate", type=float, default=150.0, help="65 kB ConfigAcks per second")
    ap.add_argument("--transfer-chunks", type=int, default=3800)
    ap.add_argument("--scenarios", help=f"comma-separated: {', '.join(SCENARIOS)} (default: what --part says)")
    ap.add_argument("--part", choices=("all", "wire", "insider"), default="all",
                    help="wire: every scenario but insider; insider: only it; all: both")
    ap.add_argument("--insider-area", type=int, default=4, help="the area whose measurements lie")
    ap.add_argument("--solve-insider-area", type=int, default=5,
                    help="the area whose solves lie (default 5: 10 PV units in the default case; area 4 has none)")
    ap.add_argument("--insider-parts", default="solve,measure", help="solve, measure or both (comma separated)")
    ap.add_argument("--day-config", default=str(REPO / "configs" / "ieee123_5area_day.toml"))
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    by_part = {"all": SCENARIOS, "wire": WIRE_SCENARIOS, "insider": ("insider",)}[args.part]
    chosen = [x.strip() for x in args.scenarios.split(",") if x.strip()] if args.scenarios else list(by_part)
    if bad := [x for x in chosen if x not in SCENARIOS]:
        ap.error(f"--scenarios: unknown {', '.join(bad)} (known: {', '.join(SCENARIOS)})")
    return args, chosen


def main() -> None:
    if sys.argv[1:2] == ["--flood-child"]:
        flood_child(sys.argv[2:])
        return
    args, chosen = parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if args.src:
        env["PYTHONPATH"] = str(Path(args.src).resolve()) + os.pathsep + env.get("PYTHONPATH", "")
    procs = Procs(out, env)
    result: dict[str, Any] = {"src": args.src or "installed", "areas": args.areas, "scenarios": chosen}
    try:
        config = write_config(Path(args.config), out, args.areas, 60.0)
        short = write_config(Path(args.config), out, args.areas, 10.0)
        keys = out / "keys"
        if not keys.exists():
            subprocess.run([sys.executable, "-c", "import sys; from extods.cli.main import main; sys.exit(main())",
                            "keys", "--config", str(config), "--out", str(keys)], env=env, check=True)
        if "insider" in chosen:
            result["insider"] = insider_part(procs, args, out, keys, config)
        if "replay" in chosen:
            result |= replay_scenarios(procs, config, short, keys, out, args.areas)
        hellos = (capture_hellos(procs, keys, args.areas) if {"flood", "registration", "serve-rejoin"} & set(chosen)
                  else {})
        reps = args.reps

        def run(kind: str, rate: float, header: Any = b"", **kw: Any) -> Any:
            return lambda rep: one_run(procs, config, keys, out / f"{kind}-{rep}", args.areas, rate, header,
                                       f"{kind}-{rep}", **kw)

        if "flood" in chosen:
            h = hellos[1]
            header = h[:4] + bytes(8) + h[12:14] + bytes(12)  # area 1's Hello header, seq/iteration 0
            runs = interleaved(reps, {"clean": run("clean", 0.0), "flood": run("flood", args.flood_rate, header)})
            result["flood"] = {"rate_per_s": args.flood_rate} | summarize(runs, "iterating_wall_s")
        if "registration" in chosen:
            replayed = list(hellos.values())
            keyless = [h[:26] + os.urandom(len(h) - 26) for h in replayed for _ in range(50)]
            replay_hosts = [f"127.0.2.{i}" for i in range(1, 51)]
            keyless_hosts = [f"127.0.3.{i}" for i in range(1, 101)]
            runs = interleaved(reps, {
                "clean": run("reg-clean", 0.0),
                "replayed": run("reg-replayed", args.replay_rate * args.areas, from_start=True, datagrams=replayed,
                                hosts=replay_hosts),
                "keyless": run("reg-keyless", args.keyless_rate * args.areas, from_start=True, datagrams=keyless,
                               hosts=keyless_hosts)})
            result["registration"] = {"replay_rate_per_area_s": args.replay_rate,
                                      "keyless_rate_per_area_s": args.keyless_rate} | summarize(runs, "registered_s")
        if "session-flood" in chosen:
            runs = interleaved(reps, {
                "clean": run("sess-clean", 0.0, relay=True),
                "flood": run("sess-flood", args.flood_rate, session_header(7), relay=True, hosts=["127.0.4.1"])})
            result["session_flood"] = {"rate_per_s": args.flood_rate} | summarize(runs, "iterating_wall_s")
        if "big-acks" in chosen:
            runs = interleaved(reps, {
                "clean": run("acks-clean", 0.0, relay=True),
                "big_acks": run("acks-big", args.big_ack_rate, session_header(3), relay=True,
                                junk_bytes=65_000 - 26)})
            result["big_acks"] = ({"rate_per_s": args.big_ack_rate, "bytes": 65_000}
                                  | summarize(runs, "iterating_wall_s"))
        if "serve-rejoin" in chosen:
            replayed = list(hellos.values())
            keyless = [h[:26] + os.urandom(len(h) - 26) for h in replayed for _ in range(50)]
            floods: dict[str, Any] = {
                "clean": None,
                "replayed": (args.replay_rate * args.areas, replayed, [f"127.0.2.{i}" for i in range(1, 51)]),
                "keyless": (args.keyless_rate * args.areas, keyless, [f"127.0.3.{i}" for i in range(1, 101)])}
            result["serve_rejoin"] = {kind: [serve_rejoin(procs, keys, out, f"serve-{kind}-{rep}", fl)
                                             for rep in range(reps)] for kind, fl in floods.items()}
        if "transfer" in chosen:
            res = subprocess.run([sys.executable, "-c", TRANSFER_SNIPPET, str(args.transfer_chunks)], env=env,
                                 capture_output=True, text=True, check=True, timeout=1200)
            result["transfer"] = json.loads(res.stdout.strip().splitlines()[-1])
    finally:
        procs.close()
    (out / "adversary.json").write_text(json.dumps(result, indent=2))
    for key, value in result.items():
        if isinstance(value, dict) and "runs" in value:
            view = {k: v for k, v in value.items() if k != "runs"}
            print(f"{key}: {json.dumps(view)}")
        else:
            print(f"{key}: {json.dumps(value)}")


if __name__ == "__main__":
    main()
