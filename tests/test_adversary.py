"""The system under attack: real coordinator and agent processes on 127.0.0.1, datagrams recorded by a
small UDP relay inside the test and replayed, Hellos replayed for amplification, a keyless flood.

First part: protocol version 2 (session-bound handshake). Insider tests (a valid key, lying values)
follow in the section at the end.
"""

from __future__ import annotations

import contextlib
import math
import select
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from extods.wire.body import MsgType
from extods.wire.codec import HEADER, MAGIC, VERSION, Codec
from extods.wire.keys import load_key
from extods.wire.messages import Challenge, Hello
from test_live import (
    AREAS,
    RUN_TIMEOUT_S,
    Live,
    count_rows,
    live,
    sim_reference,
    summary_of,
    wait_for,
    write_case,
)

pytestmark = pytest.mark.slow
__all__ = ["live"]  # the fixture, shared with test_live.py


class RecordingRelay:
    """A loopback UDP relay between one agent and the coordinator that records both directions."""

    def __init__(self, coordinator_port: int) -> None:
        self.target = ("127.0.0.1", coordinator_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.agent_addr: tuple[str, int] | None = None
        self.uplink: list[bytes] = []  # agent -> coordinator, in arrival order
        self.downlink: list[bytes] = []  # coordinator -> agent
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.sock], [], [], 0.05)
            if not ready:
                continue
            data, addr = self.sock.recvfrom(65535)
            if addr == self.target:
                self.downlink.append(data)
                if self.agent_addr is not None:
                    self.sock.sendto(data, self.agent_addr)
            else:
                self.agent_addr = addr
                self.uplink.append(data)
                self.sock.sendto(data, self.target)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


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


def _record_a_run(tmp_path: Path, live: Live, config: Path) -> tuple[RecordingRelay, Path]:
    """A complete wait-all run with agent 1 behind a recording relay; returns the relay and the agent's CSV."""
    out = tmp_path / "recorded"
    coordinator, port = live.coordinator(config, out, "--policy", "wait-all", name="coordinator-recorded")
    relay = RecordingRelay(port)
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
    assert sent and sent[0] > 0 and summary["drops"].get("bad_tag", 0) > 0
    assert "Traceback" not in coordinator.log_text()


# =================================================================================================
# Insider tests (an agent with a valid key that lies) go below this line.
# =================================================================================================
