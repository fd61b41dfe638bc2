"""Fragments (docs/protocol.md section 18): messages over the sender's datagram limit, in process with a fake
clock: the size boundary, loss, reordering, duplication, expiry, forged and malformed pieces, the bounds, a
session proven by a piece, and a whole simulated run with every large message in pieces."""

from __future__ import annotations

import random
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest

from extods.case.config import load_config
from extods.case.prepared import prepare_case
from extods.impairment import Impairment
from extods.policy import make_policy
from extods.sim.runner import Simulation
from extods.wire import Broadcast, Codec, ConfigAck, FinalSetpoints, LocalUpdate, MsgType, Shutdown
from extods.wire.body import encode_body
from extods.wire.codec import HEADER, HEADER_SIZE, MAGIC, TAG_SIZE, VERSION, compute_tag
from extods.wire.fragments import DEFAULT_REASSEMBLY_TIMEOUT_S, MAX_FRAGMENTS, Fragment
from extods.wire.session import derive_session

K1 = bytes(range(32))
NA, NC = b"a" * 16, b"c" * 16
S1 = derive_session(K1, 1, NA, NC)
LIMIT = 300
T0 = 1000.0
ROOT = Path(__file__).resolve().parents[1]


def pair(limit: int = LIMIT, **kw: object) -> tuple[Codec, Codec]:
    """The coordinator and agent 1 with one open session, both sending at most ``limit`` bytes per datagram."""
    coord = Codec(sender_id=0, keys={1: K1}, max_send_bytes=limit, **kw)  # type: ignore[arg-type]
    agent = Codec(sender_id=1, keys={1: K1}, max_send_bytes=limit, **kw)  # type: ignore[arg-type]
    coord.open_session(1, NA, NC)
    agent.open_session(0, NA, NC)
    return coord, agent


def broadcast(n: int, iteration: int = 3) -> Broadcast:
    rng = np.random.default_rng(n)
    return Broadcast(iteration=iteration, tau=rng.normal(size=n), lam=rng.normal(size=n), t1=T0)


def deliver(codec: Codec, datagrams: list[bytes], now: float = T0) -> list:
    """Every datagram into ``codec``; the messages that came out."""
    return [got for d in datagrams if (got := codec.decode(d, now=now)) is not None]


def forged_piece(fragment: Fragment, seq: int, *, iteration: int = 3, sender: int = 0) -> bytes:
    """A Fragment datagram with a valid tag (what an insider holding the session key can send)."""
    key = S1.downlink_key if sender == 0 else S1.uplink_key
    body = [fragment.msg_type, fragment.index, fragment.count, fragment.data]  # as is: also what no encoder makes
    signed = HEADER.pack(MAGIC, VERSION, MsgType.FRAGMENT, S1.session_id, sender, seq, iteration) + msgpack.packb(
        body, use_bin_type=True)
    return signed + compute_tag(key, signed)


def test_a_message_at_the_limit_goes_whole_one_byte_over_goes_in_pieces() -> None:
    coord, _ = pair()
    fixed = HEADER_SIZE + TAG_SIZE + len(msgpack.packb(encode_body(broadcast(0)), use_bin_type=True))
    # find n with a whole datagram of exactly LIMIT bytes by padding the float arrays: sizes grow by 16 per entry
    n = next(n for n in range(40) if len(coord.encode(broadcast(n), to=1)) > LIMIT - 16) - 1
    below = coord.encode(broadcast(n), to=1)
    assert fixed < len(below) <= LIMIT
    for size_n in (n, n + 1):
        coord, agent = pair(limit=len(coord.encode(broadcast(n), to=1)))
        sent = coord.encode_datagrams(broadcast(size_n), to=1)
        assert len(sent) == (1 if size_n == n else 2)
        assert all(len(d) <= coord.max_send_bytes for d in sent)
        assert [d[3] for d in sent] == ([MsgType.BROADCAST] if size_n == n else [MsgType.FRAGMENT] * 2)
        (got,) = deliver(agent, sent)
        assert got.message == broadcast(size_n) and got.iteration == 3 and got.msg_type == MsgType.BROADCAST
        assert not agent.drops and agent.pending_messages() == 0


@pytest.mark.parametrize("direction", ["down", "up"])
def test_reordered_pieces_reassemble_in_both_directions(direction: str) -> None:
    coord, agent = pair()
    rng = random.Random(5)
    for iteration in range(1, 6):
        if direction == "down":
            msg, sender, receiver = broadcast(60, iteration), coord, agent
            sent = sender.encode_datagrams(msg, to=1)
        else:
            msg = LocalUpdate(iteration=iteration, gamma=np.arange(80.0), t2=T0, t3=T0, t_lo_s=0.1, status="Solved",
                              objective=1.0, pv=np.linspace(0, 1, 40))
            sender, receiver = agent, coord
            sent = sender.encode_datagrams(msg, to=0)
        assert len(sent) >= 4
        rng.shuffle(sent)
        (got,) = deliver(receiver, sent)
        assert got.message == msg and got.iteration == iteration
        assert sorted(got.datagram_sizes) == sorted(map(len, sent))  # what the drivers count as bytes in
    assert not receiver.drops and receiver.pending_messages(1 if direction == "up" else 0) == 0


def test_duplicated_pieces_are_dropped_by_the_replay_window_and_deliver_once() -> None:
    coord, agent = pair()
    sent = coord.encode_datagrams(broadcast(60), to=1)
    got = deliver(agent, [d for d in sent for _ in range(3)])
    assert len(got) == 1 and got[0].message == broadcast(60)
    assert agent.drops == Counter({"duplicate": 2 * len(sent)})
    assert deliver(agent, sent) == [] and agent.drops["duplicate"] == 3 * len(sent)  # a replay later: nothing


def test_a_lost_piece_loses_the_message_and_the_retransmission_reassembles() -> None:
    coord, agent = pair()
    first = coord.encode_datagrams(broadcast(60), to=1)
    again = coord.encode_datagrams(broadcast(60), to=1)  # the protocol's resend: a new message, new seqs
    assert deliver(agent, first[:2] + first[3:]) == []  # piece 2 lost
    assert agent.pending_messages() == 1 and not agent.drops
    (got,) = deliver(agent, again, now=T0 + 0.5)
    assert got.message == broadcast(60)
    # the incomplete first copy is dropped and counted once it has expired (at the next piece after 3 s)
    later = coord.encode_datagrams(broadcast(61), to=1)
    deliver(agent, later[:1], now=T0 + DEFAULT_REASSEMBLY_TIMEOUT_S + 0.1)
    assert agent.drops == Counter({"incomplete_message": 1})
    assert agent.pending_messages() == 1  # only the new one's first piece is held
    assert deliver(agent, first[2:3], now=T0 + 3.2) == []  # the lost piece turns up late: refused, not a new entry
    assert agent.drops["late_fragment"] == 1 and agent.pending_messages() == 1
    (got,) = deliver(agent, later[1:], now=T0 + 3.3)
    assert got.message == broadcast(61)


def test_pieces_of_two_messages_never_mix() -> None:
    """Two copies of one message, each missing another piece: neither completes; no message is made of both."""
    coord, agent = pair()
    a = coord.encode_datagrams(broadcast(60), to=1)
    b = coord.encode_datagrams(broadcast(60), to=1)
    assert deliver(agent, a[1:] + b[:1] + b[2:]) == []
    assert agent.pending_messages() == 2 and not agent.drops


def test_at_most_max_pending_messages_in_reassembly_the_oldest_pushed_out() -> None:
    coord, agent = pair(max_pending_messages=4)
    messages = [coord.encode_datagrams(broadcast(60, k), to=1) for k in range(1, 7)]
    for pieces in messages:
        deliver(agent, pieces[:-1])  # every message misses its last piece
    assert agent.pending_messages() == 4 and agent.drops == Counter({"incomplete_message": 2})
    got = deliver(agent, [messages[0][-1], messages[5][-1]])  # the oldest was pushed out, the newest completes
    assert [g.iteration for g in got] == [6] and agent.drops["late_fragment"] == 1


def test_a_forged_or_tampered_piece_is_dropped_at_the_tag_and_the_message_still_completes() -> None:
    coord, agent = pair()
    sent = coord.encode_datagrams(broadcast(60), to=1)
    tampered = bytearray(sent[1])
    tampered[HEADER_SIZE + 6] ^= 0x01
    outsider = Codec(sender_id=0, keys={1: bytes(32)})  # another link key: another session id as well
    outsider.open_session(1, NA, NC)
    keyless = outsider.encode_datagrams(broadcast(60), to=1)
    assert deliver(agent, [bytes(tampered), *keyless]) == []
    assert agent.drops == Counter({"bad_tag": 1, "wrong_session": len(keyless)}) and agent.pending_messages() == 0
    (got,) = deliver(agent, sent)
    assert got.message == broadcast(60)


@pytest.mark.parametrize(
    ("fragment", "sender"),
    [
        (Fragment(msg_type=MsgType.BROADCAST, index=2, count=2, data=b"x"), 0),  # index not below count
        (Fragment(msg_type=MsgType.BROADCAST, index=0, count=0, data=b"x"), 0),
        (Fragment(msg_type=MsgType.BROADCAST, index=0, count=MAX_FRAGMENTS + 1, data=b"x"), 0),
        (Fragment(msg_type=MsgType.BROADCAST, index=0, count=2, data=b""), 0),  # no data
        (Fragment(msg_type=MsgType.FRAGMENT, index=0, count=2, data=b"x"), 0),  # a fragment of a fragment
        (Fragment(msg_type=MsgType.HELLO, index=0, count=2, data=b"x"), 1),  # the handshake is never in pieces
        (Fragment(msg_type=MsgType.CONFIG_ACK, index=0, count=2, data=b"x"), 1),  # nor the acks (their size rule)
        (Fragment(msg_type=MsgType.LOCAL_UPDATE, index=0, count=2, data=b"x"), 0),  # uplink type from downlink
        (Fragment(msg_type=99, index=0, count=2, data=b"x"), 0),  # no such type
        (Fragment(msg_type=MsgType.BROADCAST, index=7, count=9, data=b"x"), 0),  # seq 5 - index 7: no message id
    ],
)
def test_malformed_pieces_are_dropped_and_counted_before_the_window(fragment: Fragment, sender: int) -> None:
    coord, agent = pair()
    receiver = agent if sender == 0 else coord
    datagram = forged_piece(fragment, 5, sender=sender)
    assert receiver.decode(datagram, now=T0) is None
    assert receiver.drops == Counter({"bad_fragment": 1})
    assert receiver.pending_messages(sender) == 0
    # the replay window did not move: an honest datagram of that seq is still taken
    honest = forged_piece(Fragment(msg_type=MsgType.SHUTDOWN, index=0, count=1,
                                   data=msgpack.packb(encode_body(Shutdown(reason="x")))), 5, sender=sender)
    got = receiver.decode(honest, now=T0)
    assert got is not None and got.message == Shutdown(reason="x") and got.seq == 5


def test_pieces_that_disagree_or_a_body_that_does_not_decode_are_dropped_never_delivered() -> None:
    _, agent = pair()
    body = msgpack.packb(encode_body(broadcast(20)), use_bin_type=True)
    half = len(body) // 2
    # count differs between the pieces of one message (id 10): the message is dropped
    agent.decode(forged_piece(Fragment(MsgType.BROADCAST, 0, 2, body[:half]), 10), now=T0)
    assert agent.decode(forged_piece(Fragment(MsgType.BROADCAST, 1, 3, body[half:]), 11), now=T0) is None
    # the header iteration differs (id 20)
    agent.decode(forged_piece(Fragment(MsgType.BROADCAST, 0, 2, body[:half]), 20), now=T0)
    assert agent.decode(forged_piece(Fragment(MsgType.BROADCAST, 1, 2, body[half:]), 21, iteration=4), now=T0) is None
    # the pieces are authentic and consistent, but their body is not a Broadcast's (id 30)
    agent.decode(forged_piece(Fragment(MsgType.BROADCAST, 0, 2, b"\x93\xc4"), 30), now=T0)
    assert agent.decode(forged_piece(Fragment(MsgType.BROADCAST, 1, 2, b"\x00"), 31), now=T0) is None
    assert agent.drops == Counter({"bad_fragment": 2, "malformed": 1}) and agent.pending_messages() == 0


def test_a_message_over_the_reassembly_size_limit_is_dropped() -> None:
    coord, _ = pair()
    agent = Codec(sender_id=1, keys={1: K1}, max_message_bytes=1000)
    agent.open_session(0, NA, NC)
    assert deliver(agent, coord.encode_datagrams(broadcast(100), to=1)) == []  # a body of about 1.6 kB
    assert agent.drops["oversize_message"] == 1 and agent.pending_messages() == 0
    (got,) = deliver(agent, coord.encode_datagrams(broadcast(40), to=1))  # 650 B: taken
    assert got.message == broadcast(40)
    before = coord.next_seq(1)
    with pytest.raises(ValueError, match="fragments"):  # and a sender refuses a message of too many pieces
        coord.encode_datagrams(broadcast(MAX_FRAGMENTS * 20), to=1)
    assert coord.next_seq(1) == before  # nothing sent, no sequence number used


def test_the_handshake_and_the_acks_go_whole_whatever_the_limit() -> None:
    coord, agent = pair(limit=128)
    ack = ConfigAck(config_id=1, below=100_000, selective=tuple(range(100_001, 100_065)))  # the largest: 381 B
    (datagram,) = agent.encode_datagrams(ack, to=0)
    assert len(datagram) > 128 and coord.decode(datagram).message == ack
    final = FinalSetpoints(converged=True, setpoints=tuple((f"pv{i}", "a", 1.0, 2.0) for i in range(20)), period=3)
    sent = coord.encode_datagrams(final, to=1, iteration=171)
    assert len(sent) > 1 and all(len(d) <= 128 for d in sent)
    (got,) = deliver(agent, sent)
    assert got.message == final and got.iteration == 171


def test_a_piece_proves_a_pending_session_and_the_message_says_new_session() -> None:
    coord = Codec(sender_id=0, keys={1: K1}, max_send_bytes=LIMIT)
    agent = Codec(sender_id=1, keys={1: K1})
    agent.open_session(0, NA, b"o" * 16)  # the working session
    coord.open_session(1, NA, NC)
    agent.open_session(0, NA, NC, pending=True)  # the one being proven
    old_session = agent.session_id()
    sent = coord.encode_datagrams(broadcast(60), to=1)
    assert agent.decode(sent[0], now=T0) is None
    assert agent.session_id() == S1.session_id != old_session  # proven by its first piece
    got = deliver(agent, sent[1:])
    assert len(got) == 1 and got[0].new_session and got[0].message == broadcast(60)
    assert not deliver(agent, coord.encode_datagrams(broadcast(60), to=1))[0].new_session  # said once


def test_a_session_replaced_mid_message_counts_it_lost() -> None:
    coord, agent = pair()
    deliver(agent, coord.encode_datagrams(broadcast(60), to=1)[:2])
    agent.open_session(0, NA, b"n" * 16)
    assert agent.drops == Counter({"incomplete_message": 1})


def test_a_simulated_run_with_every_large_message_in_pieces_equals_the_unfragmented_run() -> None:
    """The default case's configuration chunks, broadcasts and updates all in 128-byte pieces (both ways), the
    real machines and solves: the same iterations, objective and setpoints as at the 1200-byte default. Then
    300-byte pieces over a path losing 3 % of the datagrams, each piece on its own: messages are lost whole
    (counted), the protocol's resends repair them, and wait-all ends where the clean run ends."""
    results = []
    for limit in (1200, 128):
        cfg = load_config(ROOT / "configs" / "ieee123_5area.toml")
        cfg.network.max_datagram_bytes = limit
        sim = Simulation(prepare_case(cfg), make_policy("wait-all"))
        results.append((sim.run(), sim.setpoint_rows(), sim))
    (whole, rows_whole, _), (pieces, rows_pieces, sim) = results
    assert whole["converged"] and pieces["converged"]
    assert pieces["iterations"] == whole["iterations"] and pieces["objective"] == whole["objective"]
    assert rows_pieces == rows_whole
    assert not pieces["drops"]
    assert max(r["max_bytes"] for r in pieces["packet_bytes"].values()) <= 128
    assert sum(r["count"] for r in pieces["packet_bytes"].values()) > 2 * sum(
        r["count"] for r in whole["packet_bytes"].values())
    assert all(ep.codec.pending_messages(peer) == 0 for ident, ep in sim.endpoints.items()
               for peer in ([1, 2, 3, 4, 5] if ident == 0 else [0]))
    lossy = Impairment.from_dict({"defaults": {"downlink": {"dist": "constant", "value_s": 0.01},
                                               "uplink": {"dist": "constant", "value_s": 0.01},
                                               "loss": {"kind": "random", "p": 0.03}}})
    cfg = load_config(ROOT / "configs" / "ieee123_5area.toml")
    cfg.network.max_datagram_bytes = 300
    lost = Simulation(prepare_case(cfg), make_policy("wait-all"), lossy, seed=3).run()
    assert lost["converged"] and lost["datagrams_lost_in_network"] > 0
    assert lost["drops"].get("incomplete_message", 0) > 0 and set(lost["drops"]) == {"incomplete_message"}
    assert lost["iterations"] == whole["iterations"] and lost["objective"] == whole["objective"]


def test_a_datagram_limit_out_of_range_is_refused_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                               ) -> None:
    from extods.case.config import ConfigError
    from extods.cli.agent import main as agent_main

    key = tmp_path / "area-1.key"
    key.write_text(K1.hex() + "\n", encoding="utf-8")
    key.chmod(0o600)
    rc = agent_main(["--area", "1", "--coordinator", "127.0.0.1:1", "--key-file", str(key),
                     "--max-datagram-bytes", "100"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--max-datagram-bytes 100: must be 128..65507" in err[0]
    config = tmp_path / "case.toml"
    base = (ROOT / "configs" / "ieee123_5area.toml").read_text(encoding="utf-8")
    config.write_text(base.replace('feeder = "', f'feeder = "{ROOT / "configs"}/') + "\n", encoding="utf-8")
    data = config.read_text(encoding="utf-8")
    config.write_text(data.replace("[network]", "[network]\nmax_datagram_bytes = 70000", 1), encoding="utf-8")
    with pytest.raises(ConfigError, match="max_datagram_bytes") as info:
        load_config(config)
    assert "\n" not in str(info.value) and str(config) in str(info.value)
    with pytest.raises(ValueError, match="max_send_bytes"):
        Codec(sender_id=0, keys={1: K1}, max_send_bytes=64)
