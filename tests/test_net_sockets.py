"""The live adapters' sockets on loopback: kernel receipt stamps, and the coordinator's connected sockets
that keep a flood from other addresses off the agents' path (extods.net.datagram, extods.net.peer_sockets)."""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Callable

import pytest

from extods.net.datagram import STAMPING_KERNEL, DatagramSocket
from extods.net.peer_sockets import LISTENER_BURST, SORTING_CONNECTED, PeerSockets


def _ipv6_loopback() -> bool:
    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False


async def _until(check: Callable[[], bool], timeout_s: float = 20.0) -> None:
    """Wait until ``check()`` holds (a generous limit against a hang, not a timed assertion)."""
    deadline = time.monotonic() + timeout_s
    while not check() and time.monotonic() < deadline:
        await asyncio.sleep(0.01)


def test_a_datagram_read_late_carries_the_kernel_s_stamp_of_its_arrival() -> None:
    """Linux turns its receive stamping on for the whole host a moment after the first socket asks (a deferred
    work item): until then a datagram is stamped when read. So a few tries, each read 50 ms after its send."""

    async def main() -> tuple[str, list[tuple[float, float, float]]]:
        loop = asyncio.get_running_loop()
        got: list[float] = []
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        reader = DatagramSocket(loop, rx, lambda data, addr, at: got.append(at), lambda exc: None)
        tries: list[tuple[float, float, float]] = []
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for _ in range(5):
                got.clear()
                before = loop.time()
                tx.sendto(b"x", rx.getsockname())
                after = loop.time()
                time.sleep(0.05)  # the loop is busy: the datagram waits in the kernel
                await _until(lambda: bool(got))
                tries.append((before, got[0], after))
                if before - 1e-3 <= got[0] <= after + 1e-3:
                    break
        reader.close()
        return reader.stamping, tries

    stamping, tries = asyncio.run(main())
    if stamping != STAMPING_KERNEL:
        pytest.skip("no SO_TIMESTAMPNS here: receipts are stamped when read")
    before, stamp, after = tries[-1]
    assert before - 1e-3 <= stamp <= after + 1e-3, tries  # the arrival, not the read 50 ms later


def _flood_sorting(host: str, flood_host: str, family: int) -> tuple[dict, list, tuple, int]:
    async def main() -> tuple[dict, list, tuple, int]:
        loop = asyncio.get_running_loop()
        got: list[tuple[bytes, tuple]] = []
        peers = PeerSockets(loop, lambda data, addr, at: got.append((data, addr)), lambda exc: None)
        _, port = await peers.open(host, 0)
        agent = socket.socket(family, socket.SOCK_DGRAM)
        agent.bind((host, 0))
        flood = socket.socket(family, socket.SOCK_DGRAM)
        flood.bind((flood_host, 0))
        agent.sendto(b"hello", (host, port))  # before its address is proven: by the listener
        await _until(lambda: len(got) == 1)
        peers.connect(1, got[0][1])
        for i in range(40):
            flood.sendto(b"junk %d" % i, (host, port))
            agent.sendto(b"update %d" % i, (host, port))
        await _until(lambda: len(got) == 81)
        stats = peers.stats()
        peers.close()
        agent_addr = agent.getsockname()
        agent.close()
        flood.close()
        return stats, got, agent_addr, port

    return asyncio.run(main())


@pytest.mark.parametrize("family", ["ipv4", "ipv6"])
def test_a_flood_from_another_address_lands_on_the_listener_not_on_the_agent_s_socket(family: str) -> None:
    if family == "ipv6":
        if not _ipv6_loopback():
            pytest.skip("no IPv6 loopback here")
        stats, got, agent_addr, _ = _flood_sorting("::1", "::1", socket.AF_INET6)  # another port of ::1
    else:
        stats, got, agent_addr, _ = _flood_sorting("127.0.0.1", "127.0.0.7", socket.AF_INET)
    if stats["sorting"] != SORTING_CONNECTED:
        pytest.skip("no SO_REUSEPORT here: one socket reads everything")
    assert stats["connected_sockets"] == 1
    assert stats["connected_datagrams"] == 40  # every update of the agent, and only those
    assert stats["listener_datagrams"] == 41  # its Hello, then the 40 junk datagrams
    # the handler sees every datagram with its own source address, whichever socket it came by
    from_agent = sorted(d for d, a in got if a[:2] == agent_addr[:2])
    assert from_agent == sorted([b"hello", *(b"update %d" % i for i in range(40))])
    assert sum(d.startswith(b"junk") for d, _ in got) == 40


def test_the_listener_is_read_at_a_bounded_rate_and_what_it_drops_is_counted() -> None:
    sent = 4000

    async def main() -> dict:
        loop = asyncio.get_running_loop()
        got: list[bytes] = []
        peers = PeerSockets(loop, lambda data, addr, at: got.append(data), lambda exc: None)
        host, port = await peers.open("127.0.0.1", 0)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as flood:
            flood.bind(("127.0.0.9", 0))
            for _ in range(sent):  # one burst, faster than the listener reads
                flood.sendto(bytes(600), (host, port))
        await _until(lambda: peers.stats()["listener_datagrams"] + peers.stats()["listener_kernel_drops"] >= sent)
        await asyncio.sleep(0.05)
        stats = peers.stats()
        peers.close()
        return stats | {"handled": len(got)}

    stats = asyncio.run(main())
    if stats["sorting"] != SORTING_CONNECTED:
        pytest.skip("no SO_REUSEPORT here: the listener is read unbounded")
    assert stats["listener_read_pauses"] >= 1  # more than a burst's worth came at once: reading paused
    assert stats["handled"] == stats["listener_datagrams"] > LISTENER_BURST
    assert stats["listener_datagrams"] + stats["listener_kernel_drops"] == sent  # every one read or counted


def test_a_second_coordinator_on_a_held_port_is_refused_despite_so_reuseport() -> None:
    async def main() -> str:
        loop = asyncio.get_running_loop()
        first = PeerSockets(loop, lambda data, addr, at: None, lambda exc: None)
        _, port = await first.open("127.0.0.1", 0)
        second = PeerSockets(loop, lambda data, addr, at: None, lambda exc: None)
        try:
            await second.open("127.0.0.1", port)
        except OSError as exc:
            return exc.strerror or str(exc)
        finally:
            first.close()
            second.close()
        return "bound"

    assert asyncio.run(main()) != "bound"  # as a plain socket would be: EADDRINUSE, not a shared port
