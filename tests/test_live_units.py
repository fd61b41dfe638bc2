"""The live runtime's parts in one process: timer, impairment shim, and coordinator plus agents on one loop.

Real sockets on 127.0.0.1; the processes, CLIs and faults are tested in the other tests/test_live_*.py.
"""

from __future__ import annotations

import asyncio
import socket
from pathlib import Path

import numpy as np
import pytest

from extods.net.shim import ImpairedSender
from extods.net.timer import DeadlineTimer
from extods.protocol.events import ApplySetpoints


class _FixedLink:
    """A stand-in for LinkModel.transmit: the same answer for every datagram."""

    def __init__(self, delays: list[float]) -> None:
        self.delays = delays

    def transmit(self, now_s: float, rng: np.random.Generator) -> list[float]:
        return list(self.delays)


class _Sink(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.got: list[tuple[float, bytes]] = []

    def datagram_received(self, data: bytes, addr: object) -> None:
        self.got.append((asyncio.get_running_loop().time(), data))


def test_shim_drops_duplicates_and_delays_as_the_link_says() -> None:
    async def main() -> tuple[list[bytes], list[float], dict[str, float]]:
        loop = asyncio.get_running_loop()
        sink_t, sink = await loop.create_datagram_endpoint(_Sink, local_addr=("127.0.0.1", 0))
        addr = sink_t.get_extra_info("sockname")
        send_t, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, local_addr=("127.0.0.1", 0))
        shim = ImpairedSender(loop, start_s=loop.time(), rng=np.random.default_rng(1))
        shim.attach(send_t)
        t0 = loop.time()
        shim.send(b"lost", addr, _FixedLink([]))  # type: ignore[arg-type]
        shim.send(b"twice", addr, _FixedLink([0.0, 0.05]))  # type: ignore[arg-type]
        shim.send(b"late", addr, _FixedLink([0.1]))  # type: ignore[arg-type]
        shim.send(b"ideal", addr, None)
        assert shim.pending == 2
        await shim.flush(2.0)
        await asyncio.sleep(0.05)
        send_t.close()
        sink_t.close()
        return [d for _, d in sink.got], [t - t0 for t, _ in sink.got], shim.stats.as_dict()

    order, times, stats = asyncio.run(main())
    assert order == [b"twice", b"ideal", b"twice", b"late"]
    assert times[2] >= 0.05 and times[3] >= 0.1  # never early
    late = {k: stats.pop(k) for k in ("late_mean_s", "late_max_s")}
    assert stats == {"offered": 4, "lost": 1, "copies": 4, "delayed": 2, "send_errors": 0}
    # what the host added to the delays, as the shim saw it (the sink read each copy after the shim sent it)
    assert 0.0 <= late["late_mean_s"] <= late["late_max_s"] <= max(times[2] - 0.05, times[3] - 0.1) + 1e-6, late


def test_timer_keeps_one_handle_and_does_not_spin_on_a_stuck_deadline() -> None:
    async def main() -> tuple[int, int]:
        loop = asyncio.get_running_loop()
        fired: list[float] = []
        stuck_at = loop.time() + 0.01

        def fire(now: float) -> None:
            fired.append(now)
            assert now >= stuck_at
            timer.arm(stuck_at)  # a machine that had nothing to do: the same (past) deadline again

        timer = DeadlineTimer(loop, fire)
        for _ in range(100):
            timer.arm(stuck_at)  # re-arming for the same deadline is free
        await asyncio.sleep(0.2)
        timer.cancel()
        return len(fired), timer.spins

    fired, spins = asyncio.run(main())
    # retried every millisecond or so instead of thousands of times in 0.2 s
    assert 2 <= fired <= 400 and spins == fired


def test_timer_heartbeat_fires_before_a_far_deadline() -> None:
    async def main() -> list[float]:
        loop = asyncio.get_running_loop()
        fired: list[float] = []
        far = loop.time() + 100.0
        timer = DeadlineTimer(loop, lambda now: (fired.append(now), timer.arm(far, max_sleep_s=0.02)))
        timer.arm(far, max_sleep_s=0.02)
        await asyncio.sleep(0.15)
        timer.cancel()
        return fired

    fired = asyncio.run(main())
    assert 3 <= len(fired) <= 10


@pytest.mark.slow
def test_coordinator_and_agents_on_one_loop_converge_and_apply_setpoints(tmp_path: Path) -> None:
    from extods.case.config import load_config
    from extods.case.prepared import prepare_case
    from extods.net.agent import LiveAgent
    from extods.policy import make_policy
    from extods.runtime.live_run import run_coordinator
    from extods.wire.keys import make_key
    from test_live import sim_reference, write_case

    config = write_case(tmp_path)
    case = prepare_case(load_config(config))
    keys = {a: make_key() for a in case.payloads}
    applied: dict[int, list[ApplySetpoints]] = {a: [] for a in keys}

    def hook(area: int, action: ApplySetpoints) -> None:
        applied[area].append(action)
        if area == 2:
            raise RuntimeError("inverter unreachable")  # must not disturb anything

    async def main() -> tuple[dict, list[str]]:
        agents: list[LiveAgent] = []
        tasks: list[asyncio.Task[str]] = []

        def start_agents(node) -> None:
            host, port = node.address
            for a in sorted(keys):
                agent = LiveAgent(a, keys[a], (host, port), hook=hook, log_fn=lambda line: None, seed=a)
                agents.append(agent)
                tasks.append(asyncio.get_running_loop().create_task(agent.run()))

        summary = await asyncio.wait_for(
            run_coordinator(case, make_policy("wait-all"), keys, out_dir=tmp_path / "out", on_listening=start_agents),
            60)
        reasons = await asyncio.wait_for(asyncio.gather(*tasks), 20)
        assert agents[1].counters["hook_error"] == 1
        return summary, reasons

    summary, reasons = asyncio.run(main())
    reference = sim_reference(config)
    assert summary["converged"] and summary["iterations"] == reference["iterations"]
    assert reasons == ["shutdown: converged"] * len(keys)
    for actions in applied.values():
        assert len(actions) == 1 and actions[0].converged  # once, although FinalSetpoints may come twice
    assert sum(len(actions[0].setpoints) for actions in applied.values()) == sum(
        len(v) for v in case.pv_phases.values())


def test_agent_stays_quiet_on_junk_and_keeps_saying_hello(caplog: pytest.LogCaptureFixture) -> None:
    from extods.net.agent import LiveAgent
    from extods.wire.codec import Codec
    from extods.wire.keys import make_key
    from extods.wire.messages import Hello

    key = make_key()

    async def main() -> tuple[list[bytes], LiveAgent]:
        loop = asyncio.get_running_loop()
        sink_t, sink = await loop.create_datagram_endpoint(_Sink, local_addr=("127.0.0.1", 0))
        host, port = sink_t.get_extra_info("sockname")
        agent = LiveAgent(4, key, (host, port), hello_interval_s=0.05, log_fn=lambda line: None)
        task = loop.create_task(agent.run())
        await asyncio.sleep(0.1)
        assert sink.got, "the agent says Hello at once"
        agent_port = agent.local_address[1]  # type: ignore[index]
        junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for size in (0, 5, 60, 700):
            junk.sendto(bytes(size), ("127.0.0.1", agent_port))
        v1 = bytes.fromhex("5844010a") + bytes(40)  # a version 1 header: dropped, counted, logged once
        for _ in range(3):
            junk.sendto(v1, ("127.0.0.1", agent_port))
        junk.close()
        await asyncio.sleep(0.2)
        agent.stop()
        assert await asyncio.wait_for(task, 5) == "stopped"
        sink_t.close()
        return [d for _, d in sink.got], agent

    datagrams, agent = asyncio.run(main())
    peer = Codec(sender_id=0, keys={4: key})
    decoded = [peer.decode(d) for d in datagrams]
    assert len(decoded) >= 4 and all(d is not None and isinstance(d.message, Hello) for d in decoded)
    assert sum(agent.codec.drops.values()) == 7 and agent.counters["internal_error"] == 0
    assert agent.codec.drops["old_version"] == 3
    assert sum("protocol version 1" in r.getMessage() for r in caplog.records) == 1


@pytest.mark.slow
def test_local_run_ends_early_when_an_agent_process_dies(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import argparse
    import sys

    import extods.net.launch
    from extods.cli.coordinator import prepare_live
    from extods.cli.run_cmds import run_local
    from test_live import write_case

    real = extods.net.launch.agent_command

    def broken_area_2(area: int, *args, **kwargs) -> list[str]:
        if area == 2:
            return [sys.executable, "-c", "import sys; print('cannot start'); sys.exit(3)"]
        return real(area, *args, **kwargs)

    monkeypatch.setattr(extods.net.launch, "agent_command", broken_area_2)
    ns = argparse.Namespace(config=str(write_case(tmp_path, register_timeout_s=60.0)), feeder=None, areas=None,
                            policy="wait-all", threshold=None, impairment=None, seed=None, max_time=None)
    result = run_local(prepare_live(ns), tmp_path / "out")
    summary = result.summary
    assert summary["status"] == "aborted" and not summary["converged"]
    assert "area 2 exited with status 3" in summary["message"] and "agent-2.log" in summary["message"]
    assert summary["wall_time_s"] < 60  # it did not sit out the registration timeout
    assert all(child.poll() is not None for child in result.agents.children.values())


def test_agent_resources_read_from_agent_logs() -> None:
    from extods.cli.run_cmds import agent_resources

    logs = {
        1: "extods-agent: area 1: registered with 127.0.0.1:4000 (session ab); area problem: 41 buses, "
           "6 shared values, built in 12.0 ms, 1.250 s after process start\n"
           "extods-agent: area 1: exiting (shutdown: converged); 1 registration(s), dropped datagrams: none, "
           "peak RSS 83.9 MiB\n",
        2: "extods-agent: area 2: starting\n",  # killed before it registered: absent
    }
    assert agent_resources(logs) == {"agent_peak_rss_mib": {"1": 83.9}, "agent_startup_s": {"1": 1.25}}
