"""Attackers with real processes on loopback: every process is real (``extods-coordinator`` and
``extods-agent``), every datagram goes over UDP on 127.0.0.1, and every wait has a bound.

First part: protocol version 2 (session-bound handshake): datagrams recorded by a small UDP relay
inside the test and replayed, Hellos replayed for amplification, a keyless flood, an agent written
from docs/protocol.md alone. Then the insider tests (a valid key, lying values).
"""

from __future__ import annotations

import contextlib
import csv
import math
import re
import select
import socket
import sys
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from extods.net.launch import ChildProcess, agent_command, spawn
from extods.wire.body import MsgType
from extods.wire.codec import HEADER, MAGIC, VERSION, Codec
from extods.wire.keys import load_key
from extods.wire.messages import Challenge, Hello
from test_live import (
    AREAS,
    RUN_TIMEOUT_S,
    Live,
    count_rows,
    dump_toml,
    live,
    sim_reference,
    summary_of,
    wait_for,
    write_case,
)
from test_live_faults import Relay

pytestmark = pytest.mark.slow
__all__ = ["live"]  # the fixture, shared with test_live.py


def _drain(sock: socket.socket, seconds: float) -> list[bytes]:
    """Everything that arrives on ``sock`` within ``seconds``."""
    got: list[bytes] = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        ready, _, _ = select.select([sock], [], [], left)
        if ready:
            got.append(sock.recvfrom(65535)[0])
    return got


def _msg_type(datagram: bytes) -> int:
    return datagram[3]


def _record_a_run(tmp_path: Path, live: Live, config: Path) -> tuple[Relay, Path]:
    """A complete wait-all run with agent 1 behind a recording relay; returns the relay and the agent's CSV."""
    out = tmp_path / "recorded"
    coordinator, port = live.coordinator(config, out, "--policy", "wait-all", name="coordinator-recorded")
    relay = Relay(port)
    csv = tmp_path / "agent1-recorded.csv"
    live.agent(1, relay.port, "--setpoints-out", str(csv), tag="-recorded")
    for a in range(2, AREAS + 1):
        live.agent(a, port, tag="-recorded")
    assert coordinator.wait(RUN_TIMEOUT_S) == 0, coordinator.log_text()
    relay.close()
    assert summary_of(out)["converged"] and csv.exists()
    return relay, csv


def test_a_recorded_run_replayed_into_a_new_coordinator_and_a_fresh_agent_is_refused(
        tmp_path: Path, live: Live) -> None:
    config = write_case(tmp_path)
    live.make_keys(config)
    key1 = load_key(live.keys / "area-1.key")
    relay, _ = _record_a_run(tmp_path, live, config)
    up, down = relay.uplink, relay.downlink
    hellos = [d for d in up if _msg_type(d) == MsgType.HELLO]
    assert hellos and any(_msg_type(d) == MsgType.LOCAL_UPDATE for d in up)
    assert any(_msg_type(d) == MsgType.SHUTDOWN for d in down)

    # -- into a new coordinator (same keys): only Challenges come back, none larger than its Hello
    config2 = write_case(tmp_path, register_timeout_s=4.0, name="replay.toml")
    out2 = tmp_path / "replayed-coordinator"
    coordinator2, port2 = live.coordinator(config2, out2, "--policy", "wait-all", name="coordinator-replayed")
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    attacker.bind(("127.0.0.1", 0))
    replies: list[bytes] = []
    for data in up:
        attacker.sendto(data, ("127.0.0.1", port2))
        replies += _drain(attacker, 0.002)
    for _ in range(100):  # one Hello many times: the amplifier test
        attacker.sendto(hellos[0], ("127.0.0.1", port2))
    replies += _drain(attacker, 1.0)
    assert coordinator2.wait(RUN_TIMEOUT_S) == 1, coordinator2.log_text()
    attacker.close()
    decoder = Codec(sender_id=1, keys={1: key1})
    decoded = [decoder.decode(r) for r in replies]
    assert all(d is not None and isinstance(d.message, Challenge) for d in decoded), [type(d) for d in decoded]
    assert all(len(r) <= min(len(h) for h in hellos) for r in replies)
    hello_count = len(hellos) + 100
    assert len(replies) <= hello_count
    assert sum(map(len, replies)) <= len(hellos[0]) * hello_count  # bytes out <= bytes of the Hellos in
    summary2 = summary_of(out2)
    assert summary2["status"] == "registration_timeout" and summary2["iterations"] == 0
    assert summary2["agents"]["1"] is None  # no session, so no address for area 1
    counters = summary2["coordinator_counters"]
    assert counters.get("bad_cookie", 0) >= 1 and counters.get("challenge_rate_limited", 0) > 0
    session_datagrams = sum(1 for d in up if _msg_type(d) not in (MsgType.HELLO, MsgType.HELLO2))
    assert summary2["drops"].get("wrong_session", 0) == session_datagrams

    # -- into a freshly started agent (same key): it takes nothing and keeps saying Hello
    fake = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fake.bind(("127.0.0.1", 0))
    fake.settimeout(30.0)
    csv = tmp_path / "agent1-replayed.csv"
    agent = live.agent(1, fake.getsockname()[1], "--setpoints-out", str(csv), tag="-replayed")
    first, agent_addr = fake.recvfrom(65535)
    for data in down:
        fake.sendto(data, agent_addr)
        time.sleep(0.001)
    heard = [first, *_drain(fake, 2.0)]
    fake.close()
    assert agent.poll() is None, "the agent must not take the recorded Shutdown: " + agent.log_text()
    peer = Codec(sender_id=0, keys={1: key1})
    sent = [peer.decode(d) for d in heard]
    assert sent and all(s is not None and isinstance(s.message, Hello) for s in sent)  # no Hello2, ack, update
    assert len({s.message.nonce for s in sent}) == 1  # one registration attempt, a fresh nonce
    assert not any(s.message.nonce == peer.decode(hellos[0]).message.nonce for s in sent)  # type: ignore[union-attr]
    agent.stop(grace_s=2.0)
    log = agent.log_text()
    assert not csv.exists() and "registered with" not in log and "final setpoints" not in log
    assert "Traceback" not in log


def _flood(port: int, stop: threading.Event, rate_per_s: float, max_datagrams: int, max_s: float,
           sent: list[int]) -> None:
    """Keyless datagrams shaped as area 1's Hello (each costs the coordinator an HMAC) at ``rate_per_s``."""
    rng = np.random.default_rng(1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    header = HEADER.pack(MAGIC, VERSION, MsgType.HELLO, 0, 1, 0, 0)
    junk = [header + rng.bytes(102) for _ in range(256)]
    start = time.monotonic()
    n = 0
    while not stop.is_set() and n < max_datagrams and (now := time.monotonic()) - start < max_s:
        due = int((now - start) * rate_per_s)
        while n < min(due, max_datagrams):
            with contextlib.suppress(OSError):
                sock.sendto(junk[n % 256], ("127.0.0.1", port))
            n += 1
        time.sleep(0.001)
    sent.append(n)
    sock.close()


def test_a_keyless_flood_slows_a_run_but_it_converges_to_the_same_result(tmp_path: Path, live: Live) -> None:
    config = write_case(tmp_path)
    live.make_keys(config)
    out = tmp_path / "flooded"
    coordinator, port = live.coordinator(config, out, "--policy", "wait-all")
    stop, sent = threading.Event(), []
    flood = threading.Thread(target=_flood, args=(port, stop, 20_000.0, 200_000, 20.0, sent), daemon=True)
    for a in range(1, AREAS + 1):
        live.agent(a, port)
    wait_for(lambda: count_rows(out / "iterations.csv") >= 1, 90, "the first iteration", children=live.children)
    flood.start()
    try:
        assert coordinator.wait(RUN_TIMEOUT_S) == 0, coordinator.log_text()
    finally:
        stop.set()
        flood.join(5)
    summary = summary_of(out)
    reference = sim_reference(config)
    assert summary["converged"] and summary["iterations"] == reference["iterations"]
    assert math.isclose(summary["objective"], reference["objective"], rel_tol=1e-6)
    drops = summary["drops"]
    assert sent and sent[0] > 0 and drops.get("handshake_rate", 0) + drops.get("bad_tag", 0) > 0
    assert "Traceback" not in coordinator.log_text()


# -- an agent written from docs/protocol.md alone ------------------------------------------------
# msgpack, numpy, clarabel (whose Python API takes scipy sparse matrices), hashlib/hmac and the standard
# library; no extods import (it checks that before it exits). It solves the QP of the payload's qp map and,
# to an ALADIN Broadcast (flags = 1), answers with the gradient and curvature section 9.5 defines.
MINIMAL_AGENT = r'''"""A minimal extods agent written from docs/protocol.md alone: msgpack, numpy, clarabel
(with the scipy sparse matrices its Python API takes), hashlib/hmac and the standard library.
Usage: AREA KEYFILE HOST:PORT [MAX_DATAGRAM_BYTES]"""

import hashlib
import hmac
import secrets
import select
import socket
import struct
import sys
import time

import clarabel
import msgpack
import numpy as np
import scipy.sparse as sp

HEADER = struct.Struct("!2sBBQHQI")
VERSION = 4
HELLO, CHUNK, ACK, PROBE, REPLY, BCAST, UPDATE, FINAL, FACK, SHUTDOWN, CHALLENGE, HELLO2 = (
    1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12)
FRAGMENT, MAX_PIECES, MAX_PENDING, REASSEMBLY_S = 17, 512, 4, 3.0
STIFFNESS_CAP, HESSIAN_REG, CONSTRAINT_REG, ACTIVE_SLACK = 1e3, 1e-9, 1e-10, 1e-7  # section 9.5
DOWNLINK_SESSION_TYPES = {CHUNK, PROBE, BCAST, FINAL, SHUTDOWN, 13, 15}  # section 3: what the coordinator sends


def mac(key, data):
    return hmac.new(key, data, hashlib.sha256).digest()[:16]


def hkdf(ikm, salt, info, length):
    prk = hmac.new(salt, ikm, hashlib.sha256).digest()
    okm, block, i = b"", b"", 1
    while len(okm) < length:
        block = hmac.new(prk, block + info + bytes([i]), hashlib.sha256).digest()
        okm += block
        i += 1
    return okm[:length]


def f8(values):
    return np.asarray(values, dtype="<f8").tobytes()


def stiffness(z, s):
    """Section 9.5: an inequality row's z / s, capped (0 for z <= 0, the cap where s = 0)."""
    return np.minimum(np.maximum(z, 0.0) / np.maximum(s, 1e-300), STIFFNESS_CAP)


def arr(data, dtype):
    return np.frombuffer(data, dtype=dtype).astype(np.float64 if dtype == "<f8" else np.int64)


class QP:
    """The payload's qp map with the ADMM terms of docs/protocol.md section 9.3 (and ALADIN's answer, 9.5)."""

    def __init__(self, qp, rho):
        n = qp["n"]
        self.rho = rho
        self.p_diag, self.q0, self.const = arr(qp["p_diag"], "<f8"), arr(qp["q0"], "<f8"), qp["const"]
        a = qp["a_eq"]
        a_eq = sp.csr_matrix((arr(a["val"], "<f8"), (arr(a["row"], "<u4"), arr(a["col"], "<u4"))), shape=(a["m"], n))
        lb, ub = arr(qp["lb"], "<f8"), arr(qp["ub"], "<f8")
        s, cp, cq = arr(qp["soc"]["s"], "<f8"), arr(qp["soc"]["p"], "<u4"), arr(qp["soc"]["q"], "<u4")
        self.shared = arr(qp["shared"], "<u4")
        self.cp, self.cq, self.s_base_kw = cp, cq, qp["s_base_kw"]
        self.a_eq, self.soc_s = a_eq, s
        eye = sp.identity(n, format="csr")
        fl, fu = np.flatnonzero(np.isfinite(lb)), np.flatnonzero(np.isfinite(ub))
        rows = [a_eq, -eye[fl], eye[fu]]
        b = [arr(qp["b_eq"], "<f8"), -lb[fl], ub[fu]]
        cones = [clarabel.ZeroConeT(a_eq.shape[0]), clarabel.NonnegativeConeT(len(fl) + len(fu))]
        for j in range(len(s)):
            rows.append(sp.csr_matrix(([-1.0, -1.0], ([1, 2], [cp[j], cq[j]])), shape=(3, n)))
            b.append(np.array([s[j], 0.0, 0.0]))
            cones.append(clarabel.SecondOrderConeT(3))
        self.a, self.b, self.cones = sp.vstack(rows, format="csc"), np.concatenate(b), cones
        self.fl, self.fu = fl, fu  # the variables of the lower- and upper-bound rows, in row order
        self.last = None  # (x, s, z, P's diagonal) of the last solve: for ALADIN's answer

    def solve(self, tau, lam, rho):
        p = self.p_diag.copy()
        p[self.shared] += rho
        q = self.q0.copy()
        q[self.shared] += lam - rho * tau
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        start = time.perf_counter()
        sol = clarabel.DefaultSolver(sp.diags(p, format="csc"), q, self.a, self.b, self.cones, settings).solve()
        t_lo = time.perf_counter() - start
        status = str(sol.status)
        x = np.asarray(sol.x)
        if status not in ("Solved", "AlmostSolved"):
            return tau, float("nan"), status, t_lo, np.zeros(0)
        self.last = (x, np.asarray(sol.s), np.asarray(sol.z), p)
        objective = float(0.5 * np.sum(self.p_diag * x * x) + self.q0 @ x + self.const)
        pv = np.concatenate([x[self.cp], x[self.cq]]) * self.s_base_kw
        return x[self.shared], objective, status, t_lo, pv

    def answer(self, tau, lam, rho):
        """Section 9.5 for the last solve: [gradient, packed curvature W, active-set digest]."""
        x, s, z, p = self.last
        n, k, o, nl, nu = len(x), len(self.shared), self.a_eq.shape[0], len(self.fl), len(self.fu)
        gradient = rho * (tau - x[self.shared]) - lam
        h = np.diag(p + HESSIAN_REG)  # P of the local problem (rho on the shared entries) plus B
        h[self.fl, self.fl] += stiffness(z[o:o + nl], s[o:o + nl])  # fl, fu: no repeats, so += is exact
        h[self.fu, self.fu] += stiffness(z[o + nl:o + nl + nu], s[o + nl:o + nl + nu])
        rows = np.concatenate([s[o:o + nl + nu], z[o:o + nl + nu]]).reshape(2, -1)
        held = np.unique(np.concatenate([self.fl, self.fu])[(rows[1] > rows[0]) & (rows[0] <= ACTIVE_SLACK)])
        cones_held = []
        for j in range(len(self.soc_s)):
            s0, xp, xq = s[o + nl + nu + 3 * j:o + nl + nu + 3 * j + 3]
            z0, r = z[o + nl + nu + 3 * j], float(np.hypot(xp, xq))
            if z0 > 0 and r > 1e-12:
                u = np.array([xp, xq]) / r
                block = z0 / r * (np.eye(2) - np.outer(u, u))
                block += min(z0 / max(s0 - r, 1e-300), STIFFNESS_CAP) * np.outer(u, u)
                ij = [self.cp[j], self.cq[j]]
                h[np.ix_(ij, ij)] += block
            if z0 > s0 - r and s0 - r <= ACTIVE_SLACK * max(1.0, s0):
                cones_held.append(j)
        a = self.a_eq.toarray()
        kkt = np.block([[h, a.T], [a, -CONSTRAINT_REG * np.eye(o)]])
        rhs = np.zeros((n + o, k))
        rhs[self.shared, np.arange(k)] = 1.0
        w = np.linalg.solve(kkt, rhs)[self.shared]
        w = 0.5 * (w + w.T)
        digest = hashlib.sha256(repr((held.tolist(), cones_held)).encode()).digest()
        return [f8(gradient), f8(w[np.triu_indices(k)]), int.from_bytes(digest[:8], "big")]


class Agent:
    def __init__(self, area, key, coordinator, max_datagram=1200):
        self.area, self.key, self.coordinator = area, key, coordinator
        self.max_datagram = max_datagram  # section 18: a larger message goes in fragments
        self.partial, self.finished = {}, []  # messages in reassembly by id = seq - index; ids done with
        self.reassembled = self.fragmented = self.answers = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.nonce_a = secrets.token_bytes(16)
        self.challenge = None
        self.session = None  # (session_id, up key, down key)
        self.seq = 0
        self.seen, self.top = set(), 0
        self.heard = False
        self.chunks, self.config_id, self.count, self.qp = {}, None, None, None
        self.below = 0  # every chunk index below this is held
        self.fresh = b""  # the freshness token of the Challenge taken, echoed in Hellos
        self.newest, self.last_update, self.applied = -1, None, None

    def handshake(self, msg_type, body):
        data = HEADER.pack(b"XD", VERSION, msg_type, 0, self.area, 0, 0) + msgpack.packb(body, use_bin_type=True)
        self.sock.sendto(data + mac(self.key, data), self.coordinator)

    def hello(self):
        body = [self.area, self.nonce_a, "minimal-agent 1", self.fresh, b""]
        size = 26 + len(msgpack.packb(body, use_bin_type=True)) + 16
        body[4] = bytes(max(0, 128 - size))
        self.handshake(HELLO, body)

    def send(self, msg_type, body, iteration=0):
        packed = msgpack.packb(body, use_bin_type=True)
        if 26 + len(packed) + 16 <= self.max_datagram or msg_type == ACK:  # acks are never fragmented
            self.send_datagram(msg_type, packed, iteration)
            return
        piece = self.max_datagram - 54  # header 26, tag 16, at most 12 of the Fragment's own msgpack
        count = -(-len(packed) // piece)
        for i in range(count):  # consecutive sequence numbers, piece 0 first
            self.send_datagram(FRAGMENT, msgpack.packb([msg_type, i, count, packed[i * piece:(i + 1) * piece]],
                                                       use_bin_type=True), iteration)
        self.fragmented += 1

    def send_datagram(self, msg_type, packed, iteration):
        self.seq += 1
        sid, up, _ = self.session
        data = HEADER.pack(b"XD", VERSION, msg_type, sid, self.area, self.seq, iteration) + packed
        self.sock.sendto(data + mac(up, data), self.coordinator)

    @staticmethod
    def fragment_fits(seq, body):
        """Section 18, step 1 (before the replay window takes the seq)."""
        inner, index, count, data = body
        return (inner in DOWNLINK_SESSION_TYPES and 1 <= count <= MAX_PIECES and 0 <= index < count and data
                and seq - index >= 1)

    def reassemble(self, seq, iteration, body):
        """A Fragment's body: (msg_type, whole body) once its message is complete, else None (section 18)."""
        inner, index, count, data = body
        now, message_id = time.monotonic(), seq - index
        for old in [m for m, p in self.partial.items() if now - p["t"] > REASSEMBLY_S]:
            del self.partial[old]
            self.finished.append(old)
        if message_id in self.finished:
            return None
        entry = self.partial.get(message_id)
        if entry is None:
            if len(self.partial) >= MAX_PENDING:
                oldest = min(self.partial, key=lambda m: self.partial[m]["t"])
                del self.partial[oldest]
                self.finished.append(oldest)
            entry = self.partial[message_id] = {"t": now, "key": (inner, count, iteration), "pieces": {}}
        elif entry["key"] != (inner, count, iteration):
            del self.partial[message_id]
            self.finished.append(message_id)
            return None
        entry["pieces"][index] = data
        if len(entry["pieces"]) < count:
            return None
        del self.partial[message_id]
        self.finished = self.finished[-63:] + [message_id]
        self.reassembled += 1
        return inner, msgpack.unpackb(b"".join(entry["pieces"][i] for i in range(count)), raw=False)

    def on_datagram(self, data):
        if len(data) < 43:
            return
        magic, version, msg_type, sid, sender, seq, iteration = HEADER.unpack_from(data)
        if magic != b"XD" or version != VERSION or sender != 0:
            return
        signed, tag = data[:-16], data[-16:]
        if msg_type == CHALLENGE:
            if sid != 0 or not hmac.compare_digest(mac(self.key, signed), tag) or self.heard:
                return
            nonce_a, nonce_c, cookie, fresh = msgpack.unpackb(signed[26:], raw=False)
            if nonce_a != self.nonce_a:
                return
            self.fresh = fresh
            info = b"extods v2" + struct.pack("!H", self.area)
            okm = hkdf(self.key, nonce_a + nonce_c, info, 72)
            self.session = (struct.unpack("!Q", okm[64:72])[0] or 1, okm[0:32], okm[32:64])
            self.seq, self.seen, self.top = 0, set(), 0
            self.challenge = [nonce_a, nonce_c, cookie]
            self.handshake(HELLO2, self.challenge)
            return
        if self.session is None or sid != self.session[0] or not hmac.compare_digest(mac(self.session[2], signed), tag):
            return
        if seq in self.seen or (self.top - seq) >= 1024:
            return
        body = msgpack.unpackb(signed[26:], raw=False)
        if msg_type == FRAGMENT and not self.fragment_fits(seq, body):
            return
        self.seen.add(seq)
        self.top = max(self.top, seq)
        self.heard = True
        if msg_type == FRAGMENT:
            whole = self.reassemble(seq, iteration, body)
            if whole is None:
                return
            msg_type, body = whole
        if msg_type == CHUNK:
            config_id, index, count, chunk = body
            if config_id != self.config_id:
                self.config_id, self.count, self.chunks, self.qp, self.below = config_id, count, {}, None, 0
            self.chunks[index] = chunk
            while self.below in self.chunks:
                self.below += 1
            if len(self.chunks) == self.count and self.qp is None:
                payload = msgpack.unpackb(b"".join(self.chunks[i] for i in range(self.count)), raw=False)
                self.qp = QP(payload["qp"], payload["rho"])
                k = len(self.qp.shared)
                assert self.qp.solve(np.zeros(k), np.zeros(k), np.full(k, self.qp.rho))[2] == "Solved"
            above = sorted(i for i in self.chunks if i > self.below)[:64]
            self.send(ACK, [config_id, self.below, above, self.qp is not None])
        elif msg_type == PROBE:
            now = time.time()
            self.send(REPLY, [body[0], now, now])
        elif msg_type == BCAST:
            t2 = time.time()
            if iteration == self.newest and self.last_update is not None:
                self.send(UPDATE, self.last_update, iteration)  # the same body, a new seq
                return
            if iteration <= self.newest:
                return
            if len(body) > 4 and body[4] != 1:
                return  # section 4: any other flags value is malformed
            self.newest = iteration
            tau, lam = arr(body[0], "<f8"), arr(body[1], "<f8")
            rho = arr(body[3], "<f8") if len(body) > 3 and body[3] else np.full(len(tau), self.qp.rho)
            gamma, objective, status, t_lo, pv = self.qp.solve(tau, lam, rho)
            self.last_update = [f8(gamma), t2, time.time(), t_lo, status, objective, f8(pv)]
            if len(body) > 4 and status in ("Solved", "AlmostSolved"):  # ALADIN: section 9.5
                self.last_update += [{}, self.qp.answer(tau, lam, rho)]
                self.answers += 1
            self.last_update[2] = time.time()  # t3: just before sending
            self.send(UPDATE, self.last_update, iteration)
        elif msg_type == FINAL:
            converged, rows, period = body
            self.applied = period  # a resend carries the same period: applied once, acked every time
            self.send(FACK, [len(rows)])
        elif msg_type == SHUTDOWN:
            assert not [m for m in sys.modules if m.split(".")[0] == "extods"], "no extods import"
            print(f"minimal agent {self.area}: shutdown ({body[0]}), last iteration {self.newest}, "
                  f"reassembled {self.reassembled}, fragmented {self.fragmented}, aladin answers {self.answers}",
                  flush=True)
            sys.exit(0)

    def run(self):
        next_hello = 0.0
        while True:
            now = time.monotonic()
            if now >= next_hello and not self.heard:
                self.handshake(HELLO2, self.challenge) if self.challenge else self.hello()
                next_hello = now + 0.3
            ready, _, _ = select.select([self.sock], [], [], 0.05)
            if ready:
                self.on_datagram(self.sock.recvfrom(65535)[0])


if __name__ == "__main__":
    area, key_file, where = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    host, port = where.rsplit(":", 1)
    key = bytes.fromhex(open(key_file).read().strip())
    Agent(area, key, (host, int(port)), *[int(a) for a in sys.argv[4:5]]).run()
'''


SMALL_DATAGRAM_BYTES = 200  # every configuration chunk, broadcast and update goes in fragments (section 18)


@pytest.mark.parametrize("algorithm", ["admm", "aladin"])
def test_an_agent_written_from_the_protocol_doc_converges_with_the_project_agents(
        tmp_path: Path, live: Live, algorithm: str) -> None:
    """The minimal agent beside two project agents, with a 200-byte datagram limit on the coordinator and on
    the minimal agent: configuration chunks, broadcasts and its updates all travel in fragments, both ways.
    Under ALADIN its updates carry the gradient and curvature it computes from docs/protocol.md section 9.5."""
    config = write_case(tmp_path)
    data = tomllib.loads(config.read_text(encoding="utf-8"))
    data["network"]["max_datagram_bytes"] = SMALL_DATAGRAM_BYTES
    data.setdefault("dopf", {})["algorithm"] = algorithm  # the coordinator and the reference both read it
    config.write_text(dump_toml(data), encoding="utf-8")
    live.make_keys(config)
    script = tmp_path / "minimal_agent.py"
    script.write_text(MINIMAL_AGENT, encoding="utf-8")
    assert not re.search(r"^\s*(import|from)\s+extods", MINIMAL_AGENT, re.MULTILINE)
    out = tmp_path / "mixed"
    coordinator, port = live.coordinator(config, out, "--policy", "wait-all")
    live.agent(1, port)
    live.agent(2, port)
    minimal = spawn([sys.executable, str(script), "3", str(live.keys / "area-3.key"), f"127.0.0.1:{port}",
                     str(SMALL_DATAGRAM_BYTES)], name="minimal-agent-3", log_path=tmp_path / "minimal-agent-3.log")
    live.children.append(minimal)
    assert coordinator.wait(RUN_TIMEOUT_S) == 0, coordinator.log_text() + minimal.log_text()
    assert minimal.wait(30.0) == 0, minimal.log_text()
    assert "minimal agent 3: shutdown (converged)" in minimal.log_text()
    pieces = re.search(r"reassembled (\d+), fragmented (\d+), aladin answers (\d+)", minimal.log_text())
    assert pieces and int(pieces[1]) > 0 and int(pieces[2]) > 0, minimal.log_text()  # both ways
    summary = summary_of(out)
    assert summary["algorithm"] == algorithm
    assert not {"bad_fragment", "incomplete_message", "malformed"} & set(summary["drops"]), summary["drops"]
    reference = sim_reference(config)  # every area a project agent, wait-all
    assert summary["converged"] and reference["converged"] and reference["algorithm"] == algorithm
    area3 = next(a for a in summary["areas"] if a["area"] == 3)
    assert area3["pvs"] > 0 and area3["lu_percent"] == 100.0 and area3["implausible"] == 0
    if algorithm == "aladin":  # every round the minimal agent answered carried a curvature the coordinator took
        assert int(pieces[3]) >= summary["iterations"], minimal.log_text()
    else:
        assert int(pieces[3]) == 0
    # the same QP solved by another code path (a new Clarabel solver per iteration, default settings):
    # single solves agree to about 1e-5 in the weakly determined tie flows, so the objectives agree to
    # the method's tolerance, not to the last digit (measured, ADMM: 1.1e-6 relative, the same iteration
    # count). ALADIN's damping is a yes/no decision on each round's active-set digests and residual, so
    # those small differences change its rounds a little (measured: 14 against 11; W within 1e-4 of the
    # project agent's at the same broadcast, 0.6 % of its scale; a few bounds near the 1e-7 slack threshold
    # counted held by one and not the other), not its result
    print(f"{algorithm}: {summary['iterations']} rounds, reference {reference['iterations']}; objective "
          f"{summary['objective']:.10g}, reference {reference['objective']:.10g}")
    if algorithm == "admm":
        assert abs(summary["iterations"] - reference["iterations"]) <= 2
    else:
        assert summary["iterations"] <= 1.5 * reference["iterations"]
    assert math.isclose(summary["objective"], reference["objective"], rel_tol=1e-5)


def test_the_protocol_docs_curvature_is_the_project_agents(tmp_path: Path) -> None:
    """Section 9.5 as the minimal agent implements it gives the project agent's W (in process, area 3)."""
    import msgpack

    from extods.aladin.sensitivity import unpack_symmetric
    from extods.area.worker import AreaWorker
    from extods.case.config import load_config
    from extods.case.prepared import prepare_case

    case = prepare_case(load_config(write_case(tmp_path)))
    worker = AreaWorker()
    assert worker.build(case.payloads[3]) is None
    names: dict[str, Any] = {"__name__": "minimal_agent"}
    exec(compile(MINIMAL_AGENT, "minimal_agent.py", "exec"), names)  # the test's own agent code, not run: no __main__
    payload = msgpack.unpackb(case.payloads[3], raw=False)
    qp = names["QP"](payload["qp"], payload["rho"])
    k = len(qp.shared)
    rho, tau0 = np.full(k, qp.rho), case.tau0[case.index[3]]
    rng = np.random.default_rng(0)
    for step in range(3):
        tau, lam = tau0 + 0.01 * step * rng.standard_normal(k), 0.05 * step * rng.standard_normal(k)
        project = worker.solve(tau, lam, curvature=True)
        assert qp.solve(tau, lam, rho)[2] == "Solved"
        gradient, packed, _ = qp.answer(tau, lam, rho)
        w_doc = unpack_symmetric(np.frombuffer(packed, "<f8"), k)
        w_project = unpack_symmetric(project.curvature, k)
        # gamma agrees within the audit's solver accuracy (4e-5 at rho = 50; measured 3e-6), so rho times that
        assert np.allclose(np.frombuffer(gradient, "<f8"), project.gradient, rtol=0.0, atol=qp.rho * 4e-5)
        eig = np.linalg.eigvalsh(w_doc)
        assert eig[0] > -1e-3 / qp.rho and eig[-1] < 1.001 / qp.rho
        print(f"step {step}: W off by {np.abs(w_doc - w_project).max() * qp.rho:.2g} / rho")
        # measured 1e-4 .. 4e-4 / rho here, up to 6e-3 / rho at other broadcasts (gamma differs by ~1e-6)
        assert np.abs(w_doc - w_project).max() < 0.02 / qp.rho, np.abs(w_doc - w_project).max()


# ==================================================================================================
# Insiders: an agent with a valid key that lies in what it reports (issue 8, "the coordinator
# verifies, not trusts"). The insider is tests/insider_agent.py: the real agent CLI with its solve
# output patched (test-only; nothing in the package can make an agent lie). In the 3-area case area 3
# sits between areas 1 and 2 and holds 12 PV units.
# ==================================================================================================
INSIDER_SCRIPT = Path(__file__).resolve().parent / "insider_agent.py"
INSIDER_AREA = 3
IMPLAUSIBLE_LIMIT = 5  # the [verify] default


def insider_case(tmp_path: Path, *, epsilon: float | None = None) -> Path:
    path = write_case(tmp_path)
    if epsilon is not None:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
        data["admm"]["epsilon"] = epsilon
        path.write_text(dump_toml(data), encoding="utf-8")
    return path


def start_insider(live: Live, port: int, lie: str) -> ChildProcess:
    honest = agent_command(INSIDER_AREA, f"127.0.0.1:{port}", live.keys / f"area-{INSIDER_AREA}.key",
                           seed=INSIDER_AREA, hello_interval_s=0.3)
    assert honest[1:3] == ["-m", "extods.cli.agent"]
    cmd = [sys.executable, str(INSIDER_SCRIPT), lie, *honest[3:]]
    child = spawn(cmd, name="insider", log_path=live.tmp / "insider.log")
    live.children.append(child)
    live.agents[INSIDER_AREA] = child
    return child


def run_with_insider(tmp_path: Path, live: Live, lie: str, config: Path, *coordinator_args: str
                     ) -> tuple[int | None, dict[str, Any], Path]:
    live.make_keys(config)
    out = tmp_path / "out"
    coordinator, port = live.coordinator(config, out, *coordinator_args)
    for a in range(1, AREAS + 1):
        if a == INSIDER_AREA:
            start_insider(live, port, lie)
        else:
            live.agent(a, port, "--setpoints-out", str(tmp_path / f"agent-{a}.csv"))
    rc = coordinator.wait(RUN_TIMEOUT_S)
    assert rc is not None, "the coordinator did not end:\n" + coordinator.log_text()[-3000:]
    assert "TEST-ONLY" in live.agents[INSIDER_AREA].log_text()
    return rc, summary_of(out), out


def read_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize(
    ("lie", "status"),
    [
        ("bias", "inconsistent"),  # plausible values, consensus reached: the final audit names it
        ("objective", "implausible"),  # +1 is above what the area's QP can reach inside the band
        ("setpoints", "implausible"),  # 1e9 kW for units rated 50-500 kVA
        ("huge", "implausible"),  # gamma 1e300: never reaches the other areas' solves
    ],
)
def test_an_insider_never_yields_converged_with_a_wrong_result(tmp_path: Path, live: Live, lie: str,
                                                               status: str) -> None:
    rc, summary, out = run_with_insider(tmp_path, live, lie, insider_case(tmp_path))
    assert rc == 1 and not summary["converged"], summary["message"]
    assert summary["status"] == status
    assert f"area {INSIDER_AREA}" in summary["message"]
    by_area = {a["area"]: a for a in summary["areas"]}
    assert all(by_area[a]["implausible"] == 0 for a in by_area if a != INSIDER_AREA)
    if status == "implausible":
        assert by_area[INSIDER_AREA]["implausible"] == IMPLAUSIBLE_LIMIT
        rows = read_rows(out / "area_iterations.csv")
        assert [r["outcome"] for r in rows if r["area"] == str(INSIDER_AREA)] == ["implausible"] * IMPLAUSIBLE_LIMIT
    else:  # the audit: the insider's gamma is 0.01 off its own problem's solution; the others agree
        check = summary["final_check"]
        assert check["disagreeing_areas"] == [INSIDER_AREA] and not check["agrees"]
        assert math.isclose(check["audit"][str(INSIDER_AREA)]["gamma"], 0.01, rel_tol=1e-6)
    # nothing absurd is written or applied, and nobody is told the run converged
    for row in read_rows(out / "setpoints.csv"):
        assert abs(float(row["p_kw"])) < 1e3 and abs(float(row["q_kvar"])) < 1e3
    applied_rows = 0
    for a in range(1, AREAS + 1):
        if a != INSIDER_AREA:
            assert live.agents[a].wait(30) == 0, live.agents[a].log_text()[-2000:]  # it has applied them
            applied = read_rows(tmp_path / f"agent-{a}.csv")
            assert all(r["converged"] == "0" for r in applied)
            applied_rows += len(applied)
    assert applied_rows > 0  # area 1's 8 units got their (not converged) setpoints


def test_a_rejected_lie_costs_nothing_once_the_insider_recovers(tmp_path: Path, live: Live) -> None:
    """Gamma 1e300 in iterations 3..6 (4 in a row, under the limit): dropped, then the area is honest.

    At epsilon 1e-6 the run converges to the clean run's objective within 1e-6 (measured: ~1e-10).
    """
    config = insider_case(tmp_path, epsilon=1e-6)
    rc, summary, out = run_with_insider(tmp_path, live, "huge:3-6", config)
    assert rc == 0 and summary["converged"] and summary["final_check"]["agrees"], summary["message"]
    by_area = {a["area"]: a for a in summary["areas"]}
    assert by_area[INSIDER_AREA]["implausible"] == 4
    rows = [r for r in read_rows(out / "area_iterations.csv") if r["area"] == str(INSIDER_AREA)]
    assert [int(r["k"]) for r in rows if r["outcome"] == "implausible"] == [3, 4, 5, 6]
    clean = sim_reference(config)
    assert clean["converged"]
    assert math.isclose(summary["objective"], clean["objective"], rel_tol=1e-6)


# ==================================================================================================
# A relay on one agent's path, without a key (issue 18 item 4): it holds back the first Challenge of
# the agent's registration and injects it into the quiet session later, dropping the Hello2 that
# answers it (as an expired cookie would). Version 2 agents forgot their working session for it and
# were locked out (their Hellos kept the old nonce, which the coordinator takes as keepalives).
# ==================================================================================================
SMARTDS = Path(__file__).resolve().parents[1] / "configs" / "smartds_4area.toml"
NONCE_C = slice(47, 63)  # nonce_c in a Challenge or Hello2 datagram: header 26, array 1, bin16 of nonce_a 18, c4 10


class HoldAndInjectRelay:
    """Agent <-> relay <-> coordinator on loopback. Holds the first Challenge; once ``armed``, sends it to the
    agent right after each Hello the agent says (when the agent waits for a Challenge), and drops every Hello2
    that answers it."""

    def __init__(self, coordinator_port: int) -> None:
        self.target = ("127.0.0.1", coordinator_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.agent_addr: tuple[str, int] | None = None
        self.held: bytes | None = None
        self.armed = threading.Event()
        self.injected = self.dropped_hello2 = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        while not self._stop.is_set():
            if not select.select([self.sock], [], [], 0.05)[0]:
                continue
            data, addr = self.sock.recvfrom(65535)
            if addr == self.target:
                if _msg_type(data) == MsgType.CHALLENGE and self.held is None:
                    self.held = data  # never delivered now
                elif self.agent_addr is not None:
                    self.sock.sendto(data, self.agent_addr)
                continue
            self.agent_addr = addr
            if (_msg_type(data) == MsgType.HELLO2 and self.held is not None
                    and data[NONCE_C] == self.held[NONCE_C]):
                self.dropped_hello2 += 1
                continue
            self.sock.sendto(data, self.target)
            if _msg_type(data) == MsgType.HELLO and self.armed.is_set() and self.held is not None:
                self.sock.sendto(self.held, addr)
                self.injected += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


def test_a_relay_injecting_a_held_challenge_cannot_cut_an_area_off_in_serve(tmp_path: Path) -> None:
    from extods.cli.main import main
    from extods.results.operation import read_periods_csv

    keys, out = tmp_path / "keys", tmp_path / "out"
    assert main(["keys", "--config", str(SMARTDS), "--out", str(keys)]) == 0  # in this process: no start-up
    # period 1 holds the Challenge; the relay is armed once it is written, so the gaps 1-2 and 2-3 see injections and
    # period 3 shows the area was not cut off
    periods = 3
    coord = spawn([sys.executable, "-m", "extods.cli.coordinator", "--config", str(SMARTDS), "--serve",
                   "--periods", str(periods), "--period", "12s", "--key-dir", str(keys), "--out", str(out),
                   "--port", "0", "--host", "127.0.0.1", "--quiet"],
                  name="coordinator", log_path=tmp_path / "coordinator.log")
    children, relay = [coord], None
    try:
        port = _port_of(coord)
        relay = HoldAndInjectRelay(port)
        for a in (1, 2, 3, 4):  # area 1 says keepalive Hellos in every quiet gap between periods (silence 1 s)
            extra = ["--silence", "1.0"] if a == 1 else []
            cmd = agent_command(a, f"127.0.0.1:{relay.port if a == 1 else port}", keys / f"area-{a}.key", seed=a,
                                hello_interval_s=0.3) + extra
            children.append(spawn(cmd, name=f"agent-{a}", log_path=tmp_path / f"agent-{a}.log"))
        wait_for(lambda: (out / "periods.csv").is_file() and len(read_periods_csv(out / "periods.csv")) >= 1,
                 RUN_TIMEOUT_S, "the first period", children=children)
        assert relay.held is not None, "the relay held the first Challenge"
        relay.armed.set()
        assert coord.wait(RUN_TIMEOUT_S) == 0, coord.log_text()
    finally:
        for child in children:
            child.stop(grace_s=2.0)
        if relay is not None:
            relay.close()
    rows = read_periods_csv(out / "periods.csv")
    assert relay.injected > 0 and relay.dropped_hello2 > 0, (relay.injected, relay.dropped_hello2)
    assert len(rows) == periods
    assert all(r["converged"] == "1" and r["missing_areas"] == "" for r in rows), rows
    assert "Traceback" not in children[1].log_text()


def _port_of(coord: ChildProcess, timeout_s: float = 120.0) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for line in coord.log_text().splitlines():
            if "listening on udp " in line:
                return int(line.split("listening on udp ", 1)[1].split(";")[0].rsplit(":", 1)[1])
        assert coord.poll() is None, coord.log_text()
        time.sleep(0.05)
    raise AssertionError("the coordinator did not listen: " + coord.log_text())


def test_a_sub_tolerance_insider_ends_inconsistent_and_its_pv_report_is_never_applied(
        tmp_path: Path, live: Live) -> None:
    """Gamma + 9e-5 on every shared entry and every PV p and q 1.9 % of its rating off (inside the audit's old
    fixed tolerances of 1e-4 and 0.01 kW + 2 %, which called this "converged" 0.23 % above the honest objective):
    the gamma tolerance from the solver's accuracy (4e-5 at rho 50) names the area, and the setpoints written and
    sent are the coordinator's own solve's, not the agent's report."""
    config = insider_case(tmp_path)
    rc, summary, out = run_with_insider(tmp_path, live, "subtol", config)
    assert rc == 1 and summary["status"] == "inconsistent", summary["message"]
    check = summary["final_check"]
    assert check["disagreeing_areas"] == [INSIDER_AREA]
    audit = check["audit"][str(INSIDER_AREA)]
    assert math.isclose(audit["gamma"], 9e-5, rel_tol=1e-6) and audit["gamma"] > audit["gamma_tol"]
    assert audit["pv"] > 0.5  # the report was off by 1.9 % of a rating (kW) ...
    clean = sim_reference(config)
    # ... and none of that reached the result: the power flow at the written setpoints is the honest one's
    # up to the small shift the biased gamma gave the consensus (measured 6.5e-5 relative; the agent's own PV
    # gave 5.8e-3)
    assert math.isclose(summary["objective"], clean["objective"], rel_tol=5e-4)
    assert read_rows(out / "setpoints.csv")


def test_wrong_iteration_headers_cost_no_stall(tmp_path: Path, live: Live) -> None:
    """The insider's updates of iterations 3..6 claim iteration k + 1000 in their header: each is counted and
    ends the wait for the area at once (its last used update stands in), so the run converges as before. The
    wait-all ceiling is an hour here: a window that waited for it would not end within the test's bound."""
    config = insider_case(tmp_path, epsilon=1e-6)
    rc, summary, out = run_with_insider(tmp_path, live, "iteration:3-6", config, "--policy", "wait-all:ceiling_s=3600")
    assert rc == 0 and summary["converged"] and summary["final_check"]["agrees"], summary["message"]
    assert summary["coordinator_counters"]["wrong_iteration"] == 4
    rows = [r for r in read_rows(out / "area_iterations.csv") if r["area"] == str(INSIDER_AREA)]
    assert [int(r["k"]) for r in rows if r["outcome"] == "implausible"] == [3, 4, 5, 6]
    clean = sim_reference(config)
    assert math.isclose(summary["objective"], clean["objective"], rel_tol=1e-6)
