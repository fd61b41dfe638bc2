"""Staying alive: a killed and restarted agent, junk on the coordinator's port, a restarted coordinator.

Every process is real (``extods-coordinator`` and ``extods-agent``), every datagram goes over UDP on
127.0.0.1, and every wait has a bound, so a hang fails the test instead of blocking the suite.
"""

from __future__ import annotations

import math
import os
import select
import socket
import threading
from pathlib import Path

import numpy as np
import pytest

from extods.wire.codec import Codec, padded_hello
from extods.wire.keys import load_key, make_key
from extods.wire.messages import LocalUpdate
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
    write_impairment,
)

pytestmark = pytest.mark.slow
__all__ = ["live"]  # the fixture, shared with test_live.py

# Every area computes for this long, so a run lasts a few seconds and can be disturbed in the middle.
COMPUTE = """
[defaults]
compute = {{ dist = "constant", value_s = {t_lo_s} }}
"""


def _iterations(out: Path) -> int:
    return count_rows(out / "iterations.csv")


def test_killed_agent_restarts_rejoins_and_the_run_converges(tmp_path: Path, live: Live) -> None:
    config = write_case(tmp_path)
    imp = write_impairment(tmp_path, COMPUTE.format(t_lo_s=0.03))
    live.make_keys(config)
    out = tmp_path / "out"
    coordinator, port = live.coordinator(config, out, "--threshold", "0.15", "--impairment", str(imp))
    for a in range(1, AREAS + 1):
        live.agent(a, port, impairment=imp)
    wait_for(lambda: _iterations(out) >= 5, 60, "the first iterations", children=live.children)
    killed = live.agents[3]
    assert killed.kill() is not None  # SIGKILL: no goodbye
    k_killed = _iterations(out)
    wait_for(lambda: _iterations(out) >= k_killed + 3, 30, "iterations without area 3", children=live.children)
    assert coordinator.poll() is None, "the run must not end while an area is missing"
    restarted = live.agent(3, port, impairment=imp, tag="-restarted")
    assert coordinator.wait(RUN_TIMEOUT_S) == 0, coordinator.log_text()
    summary = summary_of(out)
    assert summary["converged"]
    assert summary["coordinator_counters"].get("reregistered", 0) >= 1
    area3 = next(a for a in summary["areas"] if a["area"] == 3)
    assert area3["lost"] >= 3 and area3["lu_percent"] > 0
    assert "registered with" in restarted.log_text()
    assert restarted.wait(20) == 0 and "exiting (shutdown: converged)" in restarted.log_text()
    reference = sim_reference(config)
    assert math.isclose(summary["objective"], reference["objective"], rel_tol=1e-3)


class Relay:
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

    def replay(self, datagrams: list[bytes]) -> None:
        for data in datagrams:
            self.sock.sendto(data, self.target)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


def test_junk_on_the_coordinator_port_is_dropped_counted_and_harmless(tmp_path: Path, live: Live) -> None:
    config = write_case(tmp_path)
    imp = write_impairment(tmp_path, COMPUTE.format(t_lo_s=0.04))
    live.make_keys(config)
    out = tmp_path / "out"
    coordinator, port = live.coordinator(config, out, "--policy", "wait-all", "--impairment", str(imp))
    relay = Relay(port)
    try:
        live.agent(1, relay.port, impairment=imp)
        for a in range(2, AREAS + 1):
            live.agent(a, port, impairment=imp)
        wait_for(lambda: _iterations(out) >= 5, 60, "the first iterations", children=live.children)

        key1 = load_key(live.keys / "area-1.key")
        n = 9
        update = LocalUpdate(iteration=3, gamma=np.ones(n), t2=1.0, t3=1.0, t_lo_s=0.01, status="Solved",
                             objective=0.0, pv=np.zeros(0))
        junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        target = ("127.0.0.1", port)
        sent = {"bad_tag": 0, "truncated": 0, "duplicate": 0, "old_version": 0, "wrong_session": 0}
        # forged: a well-formed Hello tagged with a key the coordinator does not have
        forger = Codec(sender_id=1, keys={1: make_key()})
        for _ in range(5):
            junk.sendto(forger.encode(padded_hello(1, bytes(16), "x"), to=0), target)
            sent["bad_tag"] += 1
        # the right key but a session nobody opened
        other = Codec(sender_id=1, keys={1: key1})
        other.open_session(0, b"x" * 16, b"y" * 16)
        for _ in range(5):
            junk.sendto(other.encode(update, to=0), target)
            sent["wrong_session"] += 1
        # a protocol version 1 datagram (its header is all that is read)
        v1 = bytearray(forger.encode(padded_hello(1, bytes(16), "x"), to=0))
        v1[2] = 1
        for _ in range(5):
            junk.sendto(bytes(v1), target)
            sent["old_version"] += 1
        # real datagrams of agent 1, captured on the way and sent again (replayed), then cut short
        captured = list(relay.uplink[-8:])
        relay.replay(captured)
        sent["duplicate"] += len(captured)
        for data in captured[:4]:
            junk.sendto(data[:30], target)
            sent["truncated"] += 1
            junk.sendto(data[:-1], target)
            sent["bad_tag"] += 1
        # random bytes of every length class
        rng = np.random.default_rng(5)
        for size in (0, 1, 10, 42, 43, 100, 600, 1400, 9000):
            junk.sendto(os.urandom(size) if size else b"", target)
        for _ in range(50):
            junk.sendto(rng.bytes(int(rng.integers(1, 1500))), target)
        junk.close()
        assert coordinator.wait(RUN_TIMEOUT_S) == 0, coordinator.log_text()
    finally:
        relay.close()
    summary = summary_of(out)
    drops = summary["drops"]
    for reason, count in sent.items():
        assert drops.get(reason, 0) >= count, (reason, drops)
    assert sum(drops.values()) >= sum(sent.values()) + 50
    assert summary["runtime_counters"].get("receive_error", 0) == 0
    reference = sim_reference(config)
    assert summary["converged"] and summary["iterations"] == reference["iterations"]
    assert math.isclose(summary["objective"], reference["objective"], rel_tol=1e-6)
    assert "Traceback" not in coordinator.log_text()
    assert coordinator.log_text().count("older protocol version (1)") == 1  # one clear line


def test_restarted_coordinator_is_found_by_agents_that_stay(tmp_path: Path, live: Live) -> None:
    config = write_case(tmp_path)
    imp = write_impairment(tmp_path, COMPUTE.format(t_lo_s=0.05))
    live.make_keys(config)
    first_out = tmp_path / "first"
    first, port = live.coordinator(config, first_out, "--policy", "wait-all", "--impairment", str(imp),
                                   name="coordinator-1")
    agents = [live.agent(a, port, impairment=imp, stay=True, silence_s=1.0) for a in range(1, AREAS + 1)]
    wait_for(lambda: _iterations(first_out) >= 5, 60, "the first iterations", children=live.children)
    first.kill()  # the agents hear nothing more, say Hello again after 1 s of silence
    second_out = tmp_path / "second"
    second, second_port = live.coordinator(config, second_out, "--policy", "wait-all", "--impairment", str(imp),
                                           port=port, name="coordinator-2")
    assert second_port == port
    assert second.wait(RUN_TIMEOUT_S) == 0, second.log_text()
    summary = summary_of(second_out)
    reference = sim_reference(config)
    assert summary["converged"] and summary["iterations"] == reference["iterations"]
    assert math.isclose(summary["objective"], reference["objective"], rel_tol=1e-6)
    for agent in agents:
        wait_for(lambda agent=agent: "waiting for the next one" in agent.log_text(), 20,
                 f"{agent.name} to finish its run", children=[agent])
        assert agent.poll() is None  # --stay: still there for the next run
        assert agent.log_text().count("registered with") == 2


def _processes_mentioning(text: str) -> list[int]:
    """PIDs of live processes whose command line contains ``text`` (Linux /proc)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = next((ln for ln in (entry / "status").read_text().splitlines() if ln.startswith("State:")), "")
        except OSError:
            continue
        if text in cmdline and "zombie" not in state:
            pids.append(int(entry.name))
    return pids


def test_interrupted_run_stops_every_agent_it_started(tmp_path: Path) -> None:
    import signal

    from extods.net.launch import spawn
    from test_live import extods

    config = write_case(tmp_path)
    # every area is late for the 10 ms window, so the run would go on for 1000 iterations
    imp = write_impairment(tmp_path, COMPUTE.format(t_lo_s=0.05))
    out = tmp_path / "out"
    run = spawn(extods("run", "--config", str(config), "--threshold", "0.01", "--impairment", str(imp),
                       "--out", str(out), "--no-plots"), name="extods-run", log_path=tmp_path / "run.log")
    try:
        wait_for(lambda: _iterations(out) >= 3, 60, "the run to iterate", children=[run])
        assert len(_processes_mentioning(str(out / "keys"))) == AREAS  # one agent per area
        os.kill(run.pid, signal.SIGINT)  # Ctrl-C
        assert run.wait(30) == 130, run.log_text()
    finally:
        run.stop()
    wait_for(lambda: not _processes_mentioning(str(out / "keys")), 10, "the agents to be gone")
    assert "Traceback" not in run.log_text()
    summary = summary_of(out)  # what was done so far, and why it ended
    assert summary["status"] == "interrupted" and summary["iterations"] >= 3 and "SIGINT" in summary["message"]
