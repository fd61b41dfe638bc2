"""Wire format (version 2): round trips, sizes, every drop reason, replay window, sessions, HKDF, chunking, keys."""

from __future__ import annotations

import random
import socket
import stat
import time
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest

from extods.wire import (
    DROP_REASONS,
    Broadcast,
    Challenge,
    ChunkAssembler,
    ClockProbe,
    ClockReply,
    Codec,
    ConfigAck,
    ConfigChunk,
    FinalSetpoints,
    Hello,
    Hello2,
    KeyFileError,
    LocalUpdate,
    MsgType,
    PayloadError,
    PeriodAck,
    Received,
    ReplayWindow,
    SetpointsAck,
    Shutdown,
    load_key,
    make_key,
    pack_payload,
    save_key,
    split_payload,
    unpack_payload,
)
from extods.wire.codec import HEADER, HEADER_SIZE, HELLO_MIN_BYTES, MAGIC, TAG_SIZE, VERSION, compute_tag, padded_hello
from extods.wire.session import CookieJar, derive_session, hkdf_sha256

K1 = bytes(range(32))
K2 = bytes(range(100, 132))
NA = {1: b"a" * 16, 2: b"A" * 16}  # the agents' handshake nonces
NC = b"c" * 16  # the coordinator's
S1 = derive_session(K1, 1, NA[1], NC)
SESSION = S1.session_id
T0 = 1_700_000_000.0


def coordinator(**kw: object) -> Codec:
    codec = Codec(sender_id=0, keys={1: K1, 2: K2}, **kw)  # type: ignore[arg-type]
    for area in (1, 2):
        codec.open_session(area, NA[area], NC, initial_seq=1000)
    return codec


def agent(area: int = 1, key: bytes = K1, initial_seq: int = 5000, **kw: object) -> Codec:
    codec = Codec(sender_id=area, keys={area: key}, **kw)  # type: ignore[arg-type]
    codec.open_session(0, NA[area], NC, initial_seq=initial_seq)
    return codec


def forge(
    key: bytes,
    body: bytes,
    *,
    msg_type: int = MsgType.SHUTDOWN,
    sender: int = 0,
    seq: int = 1,
    session: int = SESSION,
    iteration: int = 0,
    magic: bytes = MAGIC,
    version: int = VERSION,
) -> bytes:
    """A datagram with a valid tag around arbitrary header fields and body bytes. ``K1`` stands for the
    key datagrams of link 1 use: in session 0 the link key, else the session key of the sender's direction."""
    if key == K1 and session != 0:
        key = S1.downlink_key if sender == 0 else S1.uplink_key
    signed = HEADER.pack(magic, version, msg_type, session, sender, seq, iteration) + body
    return signed + compute_tag(key, signed)


COORD_TO_AGENT = [
    Challenge(nonce_a=NA[1], nonce_c=NC, cookie=b"k" * 16, fresh=b"f" * 16),
    ConfigChunk(config_id=77, index=2, count=5, data=b"\x00\x01chunk bytes\xff"),
    ClockProbe(t1=T0 + 0.125),
    Broadcast(iteration=12, tau=np.linspace(0.9, 1.1, 9), lam=-np.arange(9) / 7.0, t1=T0 + 1.5),
    Broadcast(iteration=0, tau=np.array([]), lam=np.array([]), t1=0.0),
    FinalSetpoints(converged=True, setpoints=(("pv1", "a", 12.5, -3.25), ("pv7", "abc", 0.0, 1e-3))),
    FinalSetpoints(converged=False, setpoints=(), period=4_000_000_000),
    Shutdown(reason="converged"),
]
AGENT_TO_COORD = [
    Hello(area=1, nonce=NA[1], agent_version="extods 0.1.0 ünïcode", padding=bytes(40)),
    Hello(area=1, nonce=NA[1], agent_version="", fresh=b"f" * 16),
    Hello2(nonce_a=NA[1], nonce_c=NC, cookie=b"k" * 16),
    ConfigAck(config_id=77, below=2, selective=(4,)),
    ConfigAck(config_id=77, below=5, ready=True),
    ConfigAck(config_id=0, below=0),
    PeriodAck(period=3, below=1, selective=tuple(range(2, 66)), ready=False),
    ClockReply(t1=T0, t2=T0 + 3.000_01, t3=T0 + 3.000_02),
    LocalUpdate(
        iteration=12,
        gamma=np.array([1.0, np.nan, np.inf, -0.0, 5e-324]),
        t2=T0 + 0.01,
        t3=T0 + 0.2,
        t_lo_s=0.19,
        status="optimal",
        objective=0.0123,
        pv=np.array([10.0, 0.0, -2.5, 3.0]),
    ),
    LocalUpdate(iteration=1, gamma=np.zeros(3), t2=0.0, t3=0.0, t_lo_s=0.0, status="", objective=0.0),
    SetpointsAck(count=2),
    SetpointsAck(count=2, drops=(("bad_tag", 3), ("duplicate", 1))),
    Shutdown(reason="agent leaving"),
]


# ---------------------------------------------------------------- round trips


@pytest.mark.parametrize("msg", COORD_TO_AGENT, ids=lambda m: type(m).__name__)
def test_round_trip_coordinator_to_agent(msg: object) -> None:
    coord, ag = coordinator(), agent()
    got = ag.decode(coord.encode(msg, to=1))  # type: ignore[arg-type]
    assert isinstance(got, Received)
    assert got.message == msg
    assert type(got.message) is type(msg)
    handshake = isinstance(msg, Challenge)
    assert (got.session_id, got.sender_id, got.seq) == ((0, 0, 0) if handshake else (SESSION, 0, 1000))
    assert got.iteration == getattr(msg, "iteration", 0)
    assert not ag.drops


@pytest.mark.parametrize("msg", AGENT_TO_COORD, ids=lambda m: type(m).__name__)
def test_round_trip_agent_to_coordinator(msg: object) -> None:
    coord, ag = coordinator(), agent()
    got = coord.decode(ag.encode(msg, to=0))  # type: ignore[arg-type]
    assert got is not None
    assert got.message == msg
    handshake = isinstance(msg, Hello | Hello2)
    assert (got.sender_id, got.seq, got.session_id) == ((1, 0, 0) if handshake else (1, 5000, SESSION))
    assert not coord.drops


def test_msg_type_codes_are_distinct_and_reported() -> None:
    coord, ag = coordinator(), agent()
    seen = {}
    for msg in COORD_TO_AGENT:
        got = ag.decode(coord.encode(msg, to=1))
        assert got is not None
        seen[type(msg)] = got.msg_type
    for msg in AGENT_TO_COORD:
        got = coord.decode(ag.encode(msg, to=0))
        assert got is not None
        seen[type(msg)] = got.msg_type
    assert len(seen) == 13
    assert len(set(seen.values())) == 13
    assert seen[Broadcast] == MsgType.BROADCAST


def test_decoded_arrays_are_float64_and_read_only() -> None:
    coord, ag = coordinator(), agent()
    got = ag.decode(coord.encode(COORD_TO_AGENT[3], to=1))
    assert got is not None
    tau = got.message.tau  # type: ignore[union-attr]
    assert tau.dtype == np.float64 and tau.ndim == 1
    with pytest.raises(ValueError):
        tau[0] = 5.0


def test_message_copies_its_arrays_and_rejects_2d() -> None:
    src = np.array([1.0, 2.0])
    msg = Broadcast(iteration=1, tau=src, lam=[3, 4], t1=0.0)  # type: ignore[arg-type]
    src[0] = 99.0
    assert msg.tau[0] == 1.0
    assert msg.lam.dtype == np.float64
    with pytest.raises(ValueError, match="1-D"):
        LocalUpdate(iteration=1, gamma=np.zeros((2, 2)), t2=0, t3=0, t_lo_s=0, status="", objective=0)


def test_array_message_equality() -> None:
    a = Broadcast(iteration=1, tau=np.array([1.0, np.nan]), lam=np.array([2.0, 3.0]), t1=0.5)
    assert a == Broadcast(iteration=1, tau=np.array([1.0, np.nan]), lam=np.array([2.0, 3.0]), t1=0.5)
    assert a != Broadcast(iteration=1, tau=np.array([1.0, 0.0]), lam=np.array([2.0, 3.0]), t1=0.5)
    assert a != Broadcast(iteration=2, tau=np.array([1.0, np.nan]), lam=np.array([2.0, 3.0]), t1=0.5)
    assert a != Broadcast(iteration=1, tau=np.array([1.0, np.nan]), lam=np.array([2.0]), t1=0.5)
    assert a != "not a message"


def test_sequence_numbers_count_up_per_session() -> None:
    coord, a1, a2 = coordinator(), agent(), agent(2, K2)
    seqs = []
    for to, ag in [(1, a1), (2, a2), (1, a1), (2, a2)]:
        got = ag.decode(coord.encode(ClockProbe(t1=1.0), to=to))
        assert got is not None
        seqs.append(got.seq)
    assert seqs == [1000, 1000, 1001, 1001]
    assert coord.next_seq(1) == 1002 and coord.next_seq(2) == 1002
    assert Codec(sender_id=0, keys={1: K1}).next_seq(1) == 0  # no session: no numbers


def test_sessions_start_at_seq_1_and_a_new_session_is_never_taken_for_a_replay() -> None:
    """The clock-behind restart: a new coordinator process's session starts at seq 1, far below what a
    long-running agent accepted before, and it is accepted (its window is the new session's)."""
    old = Codec(sender_id=0, keys={1: K1})
    old.open_session(1, NA[1], NC, initial_seq=10**15)  # e.g. a wall-clock counter of a version 1 process
    ag = Codec(sender_id=1, keys={1: K1})
    ag.open_session(0, NA[1], NC)
    for _ in range(50):
        assert ag.decode(old.encode(ClockProbe(t1=1.0), to=1)) is not None
    restarted = Codec(sender_id=0, keys={1: K1})
    restarted.open_session(1, NA[1], b"n" * 16)  # a new handshake: a new nonce_c
    assert restarted.next_seq(1) == 1
    ag.open_session(0, NA[1], b"n" * 16)
    got = ag.decode(restarted.encode(ClockProbe(t1=2.0), to=1))
    assert got is not None and got.seq == 1
    assert not ag.drops


def test_sessions_never_read_the_clock(monkeypatch: pytest.MonkeyPatch) -> None:
    """Nothing in sequence numbering or replay protection depends on a clock, so a coordinator restarted
    on a host whose clock is behind (or an agent booted without a real-time clock) is never refused."""

    def no_clock() -> float:
        raise AssertionError("the codec read the clock")

    for name in ("time", "time_ns", "monotonic", "monotonic_ns"):
        monkeypatch.setattr(time, name, no_clock)
    coord, ag = Codec(sender_id=0, keys={1: K1}), Codec(sender_id=1, keys={1: K1})
    assert coord.decode(ag.encode(padded_hello(1, NA[1], "v"), to=0)) is not None
    coord.open_session(1, NA[1], NC)
    ag.open_session(0, NA[1], NC)
    assert ag.decode(coord.encode(ClockProbe(t1=1.0), to=1)) is not None
    assert coord.decode(ag.encode(ClockReply(t1=1.0, t2=2.0, t3=3.0), to=0)) is not None


def test_a_recorded_session_is_useless_in_any_later_session() -> None:
    coord, ag = coordinator(), agent()
    recorded = [coord.encode(ClockProbe(t1=float(i)), to=1) for i in range(5)]
    recorded_up = [ag.encode(ClockReply(t1=1.0, t2=2.0, t3=3.0), to=0) for _ in range(5)]
    fresh_agent = Codec(sender_id=1, keys={1: K1})
    fresh_agent.open_session(0, b"f" * 16, NC)  # same coordinator nonce even: the agent's nonce is new
    fresh_coord = Codec(sender_id=0, keys={1: K1})
    fresh_coord.open_session(1, NA[1], b"g" * 16)
    assert all(fresh_agent.decode(d) is None for d in recorded)
    assert all(fresh_coord.decode(d) is None for d in recorded_up)
    assert fresh_agent.drops == Counter({"wrong_session": 5}) and fresh_coord.drops == Counter({"wrong_session": 5})


def test_session_keys_differ_by_direction_area_and_nonces() -> None:
    s = derive_session(K1, 1, NA[1], NC)
    assert len(s.uplink_key) == len(s.downlink_key) == 32 and s.uplink_key != s.downlink_key
    assert derive_session(K1, 2, NA[1], NC).uplink_key != s.uplink_key
    assert derive_session(K1, 1, NA[2], NC).session_id != s.session_id
    assert derive_session(K1, 1, NA[1], b"d" * 16).downlink_key != s.downlink_key
    assert derive_session(K1, 1, NA[1], NC) == s
    with pytest.raises(ValueError, match="16 bytes"):
        derive_session(K1, 1, b"short", NC)


@pytest.mark.parametrize(
    ("ikm", "salt", "info", "length", "okm"),
    [  # RFC 5869 appendix A, test cases 1 and 3
        ("0b" * 22, "000102030405060708090a0b0c", "f0f1f2f3f4f5f6f7f8f9", 42,
         "3cb25f25faacd57a90434f64d0362f2a2d2d0a90cf1a5a4c5db02d56ecc4c5bf34007208d5b887185865"),
        ("0b" * 22, "", "", 42,
         "8da4e775a563c18f715f802a063c5a31b8a11f5c5ee1879ec3454e5f3c738d2d9d201395faa4b61a96c8"),
    ],
)
def test_hkdf_matches_rfc_5869(ikm: str, salt: str, info: str, length: int, okm: str) -> None:
    got = hkdf_sha256(bytes.fromhex(ikm), salt=bytes.fromhex(salt), info=bytes.fromhex(info), length=length)
    assert got.hex() == okm


def test_cookie_binds_address_area_and_nonces_and_expires() -> None:
    jar = CookieJar(epoch_s=60.0)
    cookie = jar.issue(10.0, ("127.0.0.1", 5000), 1, NA[1], NC)
    assert jar.check(70.0, ("127.0.0.1", 5000), 1, NA[1], NC, cookie)  # the next epoch still takes it
    assert not jar.check(10.0, ("127.0.0.1", 5001), 1, NA[1], NC, cookie)
    assert not jar.check(10.0, ("127.0.0.1", 5000), 2, NA[1], NC, cookie)
    assert not jar.check(10.0, ("127.0.0.1", 5000), 1, NA[2], NC, cookie)
    assert not jar.check(10.0, ("127.0.0.1", 5000), 1, NA[1], b"x" * 16, cookie)
    jar.issue(130.0, "x", 1, NA[1], NC)
    assert not jar.check(130.0, ("127.0.0.1", 5000), 1, NA[1], NC, cookie)  # two epochs later: dead
    assert not CookieJar().check(10.0, ("127.0.0.1", 5000), 1, NA[1], NC, cookie)  # another process


def test_hello_is_padded_and_a_challenge_is_never_larger() -> None:
    ag = Codec(sender_id=1, keys={1: K1})
    hello = ag.encode(padded_hello(1, NA[1], "extods 0.1.0"), to=0)
    assert len(hello) == HELLO_MIN_BYTES
    assert len(ag.encode(padded_hello(1, NA[1], "v" * 300), to=0)) > HELLO_MIN_BYTES  # long enough already
    coord = Codec(sender_id=0, keys={1: K1})
    challenge = coord.encode(Challenge(nonce_a=NA[1], nonce_c=NC, cookie=b"k" * 16), to=1)
    assert len(challenge) <= HELLO_MIN_BYTES
    assert coord.decode(hello) is not None


def test_header_iteration() -> None:
    coord, ag = coordinator(), agent()
    got = ag.decode(coord.encode(Shutdown(reason="x"), to=1, iteration=41))
    assert got is not None and got.iteration == 41
    got = ag.decode(coord.encode(COORD_TO_AGENT[3], to=1, iteration=12))
    assert got is not None and got.iteration == 12
    with pytest.raises(ValueError, match="contradicts"):
        coord.encode(COORD_TO_AGENT[3], to=1, iteration=13)
    # the iteration is carried once, in the header: the body does not repeat it
    datagram = coord.encode(COORD_TO_AGENT[3], to=1)
    body = msgpack.unpackb(datagram[HEADER_SIZE:-TAG_SIZE])
    assert len(body) == 3 and 12 not in body


# ---------------------------------------------------------------- sizes


def _sizes(n: int) -> tuple[int, int]:
    coord, ag = coordinator(), agent()
    rng = np.random.default_rng(n)
    b = Broadcast(iteration=171, tau=rng.normal(size=n), lam=rng.normal(size=n), t1=time.time())
    u = LocalUpdate(
        iteration=171, gamma=rng.normal(size=n), t2=time.time(), t3=time.time(), t_lo_s=0.12, status="optimal",
        objective=1.02,
    )  # fmt: skip
    return len(coord.encode(b, to=1)), len(ag.encode(u, to=0))


def test_iteration_messages_with_40_entries_fit_1400_bytes() -> None:
    b, u = _sizes(40)
    assert b < 1400 and u < 1400


@pytest.mark.parametrize("n", [6, 24, 40, 48, 96])
def test_iteration_message_sizes(n: int) -> None:
    """Exact sizes: header 26 + tag 16 + msgpack (bin header 2 or 3 bytes, float64 = 9 bytes)."""
    b, u = _sizes(n)
    bin_hdr = 2 if 8 * n < 256 else 3
    assert b == 26 + 16 + 1 + 2 * (bin_hdr + 8 * n) + 9
    assert u == 26 + 16 + 1 + (bin_hdr + 8 * n) + 3 * 9 + (1 + len("optimal")) + 9 + 2  # + empty pv bin
    print(f"\n{n} shared entries: Broadcast {b} B, LocalUpdate {u} B")


def test_encode_refuses_a_datagram_over_the_limit() -> None:
    coord = coordinator(max_datagram=1200)
    big = Broadcast(iteration=1, tau=np.zeros(96), lam=np.zeros(96), t1=0.0)
    with pytest.raises(ValueError, match="over the 1200-byte limit"):
        coord.encode(big, to=1)
    assert coord.next_seq(1) == 1000  # nothing was sent


# ---------------------------------------------------------------- drop reasons


def _only(codec: Codec, reason: str) -> None:
    assert reason in DROP_REASONS
    assert codec.drops == Counter({reason: 1})


def test_drop_forged_tag() -> None:
    coord, ag = coordinator(), agent()
    datagram = bytearray(coord.encode(ClockProbe(t1=1.0), to=1))
    datagram[-1] ^= 0x01
    assert ag.decode(bytes(datagram)) is None
    _only(ag, "bad_tag")


def test_drop_tampered_body() -> None:
    coord, ag = coordinator(), agent()
    datagram = bytearray(coord.encode(ClockProbe(t1=1.0), to=1))
    datagram[HEADER_SIZE + 2] ^= 0x40
    assert ag.decode(bytes(datagram)) is None
    _only(ag, "bad_tag")


def test_drop_wrong_key() -> None:
    impostor = Codec(sender_id=0, keys={1: make_key()})
    ag = agent()
    assert ag.decode(impostor.encode(Challenge(nonce_a=NA[1], nonce_c=NC, cookie=bytes(16)), to=1)) is None
    _only(ag, "bad_tag")
    # the same nonces under another link key make another session: dropped before any tag is computed
    impostor.open_session(1, NA[1], NC)
    assert ag.decode(impostor.encode(ClockProbe(t1=1.0), to=1)) is None
    assert ag.drops["wrong_session"] == 1


def test_datagram_for_one_agent_fails_at_another() -> None:
    coord = coordinator()
    a2 = agent(2, K2)
    assert a2.decode(coord.encode(Challenge(nonce_a=NA[1], nonce_c=NC, cookie=bytes(16)), to=1)) is None
    _only(a2, "bad_tag")  # tagged with K1
    assert a2.decode(coord.encode(ClockProbe(t1=1.0), to=1)) is None
    assert a2.drops["wrong_session"] == 1


def test_drop_replayed_datagram() -> None:
    coord, ag = coordinator(), agent()
    datagram = coord.encode(ClockProbe(t1=1.0), to=1)
    assert ag.decode(datagram) is not None
    assert ag.decode(datagram) is None
    _only(ag, "duplicate")


def test_drop_truncated() -> None:
    coord, ag = coordinator(), agent()
    datagram = coord.encode(ClockProbe(t1=1.0), to=1)
    assert ag.decode(datagram[:30]) is None
    assert ag.decode(b"") is None
    assert ag.drops == Counter({"truncated": 2})
    # cut short but still long enough to carry a tag: the tag no longer matches
    assert ag.decode(datagram[:-1]) is None
    assert ag.drops["bad_tag"] == 1


def test_drop_oversize() -> None:
    coord, ag = coordinator(), agent(max_datagram=1000)
    big = coord.encode(Broadcast(iteration=1, tau=np.zeros(96), lam=np.zeros(96), t1=0.0), to=1)
    assert len(big) > 1000
    assert ag.decode(big) is None
    _only(ag, "oversize")
    assert agent().decode(big) is not None  # the default limit (65507) takes it


def test_drop_random_bytes() -> None:
    rng = random.Random(7)
    coord = coordinator()
    for _ in range(200):
        junk = rng.randbytes(rng.randrange(0, 300))
        assert coord.decode(junk) is None
    assert sum(coord.drops.values()) == 200
    assert set(coord.drops) <= {"truncated", "bad_version"}
    # random bytes behind a valid Hello header of a known sender still fail at the tag
    junk = bytearray(rng.randbytes(100))
    junk[0:26] = HEADER.pack(MAGIC, VERSION, MsgType.HELLO, 0, 1, 0, 0)
    fresh = coordinator()
    assert fresh.decode(bytes(junk)) is None
    _only(fresh, "bad_tag")


def test_drop_unknown_sender() -> None:
    coord = coordinator()
    a3 = Codec(sender_id=3, keys={3: make_key()})
    assert coord.decode(a3.encode(Hello(area=3, nonce=NA[1], agent_version="x"), to=0)) is None
    _only(coord, "unknown_sender")
    # an agent only hears the coordinator
    a1, a2 = agent(), agent(2, K2)
    assert a1.decode(a2.encode(Shutdown(reason="x"), to=0)) is None
    _only(a1, "unknown_sender")


def test_reflected_datagram_is_dropped() -> None:
    """A datagram sent back to its sender (same link key) names the sender itself: unknown_sender."""
    coord, ag = coordinator(), agent()
    to_agent = coord.encode(ClockProbe(t1=1.0), to=1)
    assert coord.decode(to_agent) is None
    _only(coord, "unknown_sender")
    to_coord = ag.encode(ClockReply(t1=1.0, t2=2.0, t3=3.0), to=0)
    assert ag.decode(to_coord) is None
    _only(ag, "unknown_sender")


def test_drop_wrong_session() -> None:
    coord, ag = coordinator(), agent()
    ag.open_session(0, NA[1], b"z" * 16)  # the agent has moved on to another session
    assert ag.decode(coord.encode(ClockProbe(t1=1.0), to=1)) is None
    _only(ag, "wrong_session")
    ag.close_session(0)
    assert ag.decode(coord.encode(ClockProbe(t1=1.0), to=1)) is None
    assert ag.drops["wrong_session"] == 2


def test_handshake_passes_without_a_session_and_nothing_else_does() -> None:
    coord = Codec(sender_id=0, keys={1: K1})
    fresh_agent = Codec(sender_id=1, keys={1: K1})  # knows no session yet
    got = coord.decode(fresh_agent.encode(padded_hello(1, NA[1], "v"), to=0))
    assert got is not None and (got.session_id, got.seq) == (0, 0)
    with pytest.raises(ValueError, match="no session"):
        fresh_agent.encode(ClockReply(t1=0, t2=0, t3=0), to=0)
    assert coord.decode(forge(K1, msgpack.packb([1, [], True]), msg_type=MsgType.CONFIG_ACK, sender=1,
                              session=0)) is None
    _only(coord, "wrong_session")  # a session message in session 0
    hello_in_session = forge(K1, msgpack.packb([1, NA[1], "v", b"", b""], use_bin_type=True), msg_type=MsgType.HELLO,
                             sender=1, session=SESSION)
    assert coord.decode(hello_in_session) is None
    assert coord.drops["wrong_session"] == 2  # a handshake message outside session 0


def test_handshake_tag_checks_are_rate_limited_per_source_host_when_asked() -> None:
    coord = Codec(sender_id=0, keys={1: K1, 2: K2}, handshake_rate_per_s=5.0)
    hello1 = Codec(sender_id=1, keys={1: K1}).encode(padded_hello(1, NA[1], "v"), to=0)
    hello2 = Codec(sender_id=2, keys={2: K2}).encode(padded_hello(2, NA[2], "v"), to=0)
    attacker, other = ("127.0.0.9", 4000), ("127.0.0.1", 5000)
    got = [coord.decode(hello1, now=10.0, addr=attacker) for _ in range(8)]
    assert sum(g is not None for g in got) == 5 and coord.drops == Counter({"handshake_rate": 3})
    assert coord.decode(hello1, now=10.0, addr=("127.0.0.9", 4001)) is None  # another port: the same host's budget
    assert coord.decode(hello1, now=10.0, addr=other) is not None  # another host has its own
    assert coord.decode(hello2, now=10.0, addr=attacker) is not None  # and so has another area of the same host
    assert coord.decode(hello1, now=10.25, addr=attacker) is not None  # a token back after 0.2 s
    assert coord.decode(hello1, addr=attacker) is not None  # without a clock: no limit
    with pytest.raises(ValueError, match="positive"):
        Codec(sender_id=0, keys={1: K1}, handshake_rate_per_s=0.0)


def test_session_datagrams_from_their_address_cost_no_budget_and_others_are_checked_at_its_rate() -> None:
    home, elsewhere = ("127.0.0.1", 4000), ("127.0.0.2", 4000)
    coord = Codec(sender_id=0, keys={1: K1}, handshake_rate_per_s=3.0)
    coord.open_session(1, NA[1], NC, addr=home)
    ag = agent()
    datagrams = [ag.encode(ClockReply(t1=1.0, t2=2.0, t3=3.0), to=0) for _ in range(12)]
    assert all(coord.decode(d, now=1.0, addr=home) for d in datagrams[:8])  # never limited from its address
    # a keyless flood that copies the session id from another host: dropped before any HMAC beyond 3/s
    forged = [forge(b"x" * 32, b"\x91\xa0", sender=1, session=SESSION, seq=9000 + i) for i in range(10)]
    assert all(coord.decode(d, now=1.0, addr=elsewhere) is None for d in forged)
    assert coord.drops == Counter({"bad_tag": 3, "address_rate": 7})
    # a valid datagram of the session from a new address moves the session there (within that budget)
    assert coord.decode(datagrams[8], now=2.0, addr=elsewhere) is not None
    assert coord.decode(datagrams[9], now=2.0, addr=elsewhere) is not None
    assert coord.decode(datagrams[10], now=2.0, addr=home) is not None  # home is now a foreign address ...
    assert coord.drops["address_rate"] == 7  # ... with a budget of its own


def test_an_ack_larger_than_any_version_3_ack_is_dropped_unread() -> None:
    coord, ag = coordinator(), agent()
    biggest = ag.encode(ConfigAck(config_id=2**64 - 1, below=2**32 - 100, selective=tuple(range(2**32 - 64, 2**32)),
                                  ready=True), to=0)
    assert len(biggest) <= 512 and coord.decode(biggest) is not None
    body = msgpack.packb([1, 0, list(range(10_000)), False], use_bin_type=True)
    assert coord.decode(forge(K1, body, msg_type=MsgType.PERIOD_ACK, sender=1, session=SESSION)) is None
    assert coord.drops == Counter({"oversize_ack": 1})


def test_an_agent_keeps_its_session_until_the_pending_one_proves_itself() -> None:
    coord, ag = coordinator(), agent()
    nc2 = b"d" * 16
    ag.open_session(0, NA[1], nc2, pending=True)
    assert ag.session_id() == SESSION  # sends still go in the open session ...
    old = ag.decode(coord.encode(ClockProbe(t1=1.0), to=1))
    assert old is not None and not old.new_session  # ... and its datagrams are still taken
    new_coord = Codec(sender_id=0, keys={1: K1})
    new_id = new_coord.open_session(1, NA[1], nc2)
    first = ag.decode(new_coord.encode(ClockProbe(t1=2.0), to=1))
    assert first is not None and first.new_session and ag.session_id() == new_id
    assert ag.decode(coord.encode(ClockProbe(t1=3.0), to=1)) is None and ag.drops["wrong_session"] == 1
    ag.open_session(0, NA[1], b"e" * 16, pending=True)
    ag.cancel_pending()  # its Hello2 went unanswered: the open session stays, the pending one is gone
    assert ag.session_id() == new_id


def test_both_ends_of_a_handshake_open_the_same_session() -> None:
    coord, ag = Codec(sender_id=0, keys={1: K1}), Codec(sender_id=1, keys={1: K1})
    assert ag.decode(coord.encode(ClockProbe(t1=1.0), to=1) if coord.open_session(1, NA[1], NC) else b"") is None
    assert ag.open_session(0, NA[1], NC) == coord.session_id(1) == SESSION
    assert ag.decode(coord.encode(ClockProbe(t1=1.0), to=1)) is not None
    assert coord.decode(ag.encode(ClockReply(t1=1.0, t2=2.0, t3=3.0), to=0)) is not None
    assert ag.drops == Counter({"wrong_session": 1})


def test_drop_old_seq_beyond_window() -> None:
    ag = agent()
    late, now = Codec(sender_id=0, keys={1: K1}), Codec(sender_id=0, keys={1: K1})
    late.open_session(1, NA[1], NC, initial_seq=10_000)
    now.open_session(1, NA[1], NC, initial_seq=10_000 + 1024)
    old = late.encode(ClockProbe(t1=1.0), to=1)
    assert ag.decode(now.encode(ClockProbe(t1=2.0), to=1)) is not None
    assert ag.decode(old) is None
    _only(ag, "stale")


def test_late_datagram_inside_window_is_accepted() -> None:
    coord, ag = coordinator(), agent()
    datagrams = [coord.encode(ClockProbe(t1=float(i)), to=1) for i in range(300)]
    order = list(range(300))
    random.Random(3).shuffle(order)
    got = [ag.decode(datagrams[i]) for i in order]
    assert all(g is not None for g in got)
    assert not ag.drops
    assert all(ag.decode(d) is None for d in datagrams)
    assert ag.drops == Counter({"duplicate": 300})


def test_drop_bad_type() -> None:
    ag = agent()
    assert ag.decode(forge(K1, msgpack.packb(["x"]), msg_type=99)) is None
    _only(ag, "bad_type")


@pytest.mark.parametrize(("magic", "version"), [(b"ZZ", VERSION), (MAGIC, VERSION + 1), (MAGIC, 0)])
def test_drop_bad_version(magic: bytes, version: int) -> None:
    ag = agent()
    assert ag.decode(forge(K1, msgpack.packb(["x"]), magic=magic, version=version)) is None
    _only(ag, "bad_version")


def test_version_1_datagrams_get_their_own_drop_reason() -> None:
    ag, coord = agent(), coordinator()
    v1_hello = bytes.fromhex(
        "584401010000000000000000000200064" "5d96c739d8000000000930" "2cf1122334455667788ac657874"
        "6f647320302e312e30cdbf981d4fd805d42d819819dae235cd")  # docs of version 1, example "hello"
    assert coord.decode(v1_hello) is None
    _only(coord, "old_version")
    assert ag.decode(forge(K1, msgpack.packb(["x"]), version=1)) is None
    _only(ag, "old_version")


@pytest.mark.parametrize(
    ("msg_type", "body"),
    [
        (MsgType.SHUTDOWN, b"\xc1"),  # a byte msgpack never uses
        (MsgType.SHUTDOWN, msgpack.packb(["bye"]) + b"\x00"),  # trailing bytes
        (MsgType.SHUTDOWN, msgpack.packb({"reason": "bye"})),  # map, not array
        (MsgType.SHUTDOWN, msgpack.packb(["bye", "extra"])),
        (MsgType.SHUTDOWN, msgpack.packb([b"bytes, not str"], use_bin_type=True)),
        (MsgType.SHUTDOWN, b"\xa3\xff\xfe\xfd"),  # str that is not UTF-8
        (MsgType.CLOCK_PROBE, msgpack.packb(["1.0"])),
        (MsgType.CLOCK_PROBE, msgpack.packb([True])),
        (MsgType.BROADCAST, msgpack.packb([b"\x00" * 7, b"", 1.0], use_bin_type=True)),  # not whole float64s
        (MsgType.CONFIG_CHUNK, msgpack.packb([1, 5, 5, b"x"], use_bin_type=True)),  # index >= count
        (MsgType.CONFIG_CHUNK, msgpack.packb([-1, 0, 1, b"x"], use_bin_type=True)),
        (MsgType.CONFIG_ACK, msgpack.packb([1, [0, 2**32]])),
        (MsgType.FINAL_SETPOINTS, msgpack.packb([1, []])),  # int, not bool
        (MsgType.FINAL_SETPOINTS, msgpack.packb([True, [["pv", "a", 1.0]]])),
        (MsgType.SETPOINTS_ACK, msgpack.packb([msgpack.ExtType(5, b"x")])),
        (MsgType.SETPOINTS_ACK, msgpack.packb([2, []])),  # drop counters: an empty list is left out instead
        (MsgType.SETPOINTS_ACK, msgpack.packb([2, [["bad_tag", -1]]])),
        (MsgType.SETPOINTS_ACK, msgpack.packb([2, [["x" * 33, 1]]])),  # a reason longer than 32 characters
        (MsgType.SETPOINTS_ACK, msgpack.packb([2, [["bad_tag", 1]] * 33])),  # more than 32 reasons
        (MsgType.SHUTDOWN, b"\x91" * 2000 + b"\xc0"),  # deeply nested arrays
    ],
)
def test_drop_malformed_body_with_valid_tag(msg_type: int, body: bytes) -> None:
    uplink = msg_type in (MsgType.CONFIG_ACK, MsgType.SETPOINTS_ACK)
    sender, receiver = (1, coordinator()) if uplink else (0, agent())
    assert receiver.decode(forge(K1, body, msg_type=msg_type, sender=sender, seq=7)) is None
    _only(receiver, "malformed")
    # the drop left the replay window alone: a good datagram with the same seq still goes through
    assert receiver.decode(forge(K1, msgpack.packb(["ok"]), sender=sender, seq=7)) is not None


def test_message_in_the_wrong_direction_is_bad_type() -> None:
    coord, ag = coordinator(), agent()
    # a Broadcast signed by agent 1, a LocalUpdate signed by the coordinator
    bcast = forge(K1, msgpack.packb([b"", b"", 1.0], use_bin_type=True), msg_type=MsgType.BROADCAST, sender=1)
    assert coord.decode(bcast) is None
    _only(coord, "bad_type")
    lu = msgpack.packb([b"", 1.0, 1.0, 1.0, "optimal", 1.0, b""], use_bin_type=True)
    assert ag.decode(forge(K1, lu, msg_type=MsgType.LOCAL_UPDATE, sender=0)) is None
    _only(ag, "bad_type")
    with pytest.raises(ValueError, match="not sent by the coordinator"):
        coord.encode(SetpointsAck(count=1), to=1)
    with pytest.raises(ValueError, match="not sent by an agent"):
        ag.encode(ClockProbe(t1=1.0), to=0)


def test_hello_must_name_its_sender() -> None:
    coord = coordinator()
    body = msgpack.packb([2, NA[1], "v", b""], use_bin_type=True)  # claims area 2, signed with agent 1's key
    assert coord.decode(forge(K1, body, msg_type=MsgType.HELLO, sender=1, session=0)) is None
    _only(coord, "malformed")
    with pytest.raises(ValueError, match="differs from sender_id"):
        agent().encode(Hello(area=2, nonce=NA[1], agent_version="v"), to=0)


def test_peer_may_send_integers_for_floats() -> None:
    ag = agent()
    got = ag.decode(forge(K1, msgpack.packb([7]), msg_type=MsgType.CLOCK_PROBE))
    assert got is not None and got.message == ClockProbe(t1=7.0)
    assert type(got.message.t1) is float  # type: ignore[union-attr]


def test_drops_leave_state_alone() -> None:
    """Drops of every kind never advance the replay window nor touch the session."""
    coord, ag = coordinator(), agent()
    good = coord.encode(ClockProbe(t1=1.0), to=1)
    seq = int.from_bytes(good[14:22], "big")
    for bad in [
        good[:-1] + bytes([good[-1] ^ 1]),
        forge(K1, b"\xc1", msg_type=MsgType.CLOCK_PROBE, seq=seq),
        forge(K1, msgpack.packb([1.0]), msg_type=MsgType.CLOCK_PROBE, seq=seq, session=1),
        forge(K1, msgpack.packb([1.0]), msg_type=42, seq=seq),
    ]:
        assert ag.decode(bad) is None
    assert sum(ag.drops.values()) == 4
    assert ag.session_id() == SESSION
    assert ag.decode(good) is not None


# ---------------------------------------------------------------- replay window unit


def test_replay_window_bitmap() -> None:
    w = ReplayWindow(64)
    assert w.check(100) is None
    w.accept(100)
    assert w.check(100) == "duplicate"
    assert w.check(37) is None  # a window of 64 covers 100 down to 37
    assert w.check(36) == "stale"
    w.accept(99)
    assert w.check(99) == "duplicate"
    assert w.check(98) is None
    w.accept(300)  # jump far ahead: everything old is now stale
    assert w.check(100) == "stale"
    assert w.check(237) is None
    assert w.check(236) == "stale"
    assert w.check(300) == "duplicate"
    with pytest.raises(ValueError):
        ReplayWindow(32)


def test_replay_window_edge() -> None:
    w = ReplayWindow(64)
    w.accept(1000)
    assert w.check(1000 - 63) is None  # the oldest number the window still covers
    assert w.check(1000 - 64) == "stale"
    w.accept(1000 - 63)
    w.accept(1001)  # slides by one: 1000 - 63 falls out
    assert w.check(1000 - 63) == "stale"
    assert w.check(1000) == "duplicate"


# ---------------------------------------------------------------- encode errors


def test_encode_errors() -> None:
    coord, ag = coordinator(), agent()
    with pytest.raises(ValueError, match="no link"):
        coord.encode(ClockProbe(t1=1.0), to=3)
    with pytest.raises(ValueError, match="no link"):
        ag.encode(ClockReply(t1=1.0, t2=1.0, t3=1.0), to=2)
    with pytest.raises(ValueError, match="index"):
        coord.encode(ConfigChunk(config_id=1, index=3, count=3, data=b""), to=1)
    with pytest.raises(ValueError, match="nonce"):
        ag.encode(Hello(area=1, nonce=b"short", agent_version=""), to=0)
    with pytest.raises(ValueError, match="cookie"):
        coord.encode(Challenge(nonce_a=NA[1], nonce_c=NC, cookie=b""), to=1)
    with pytest.raises(ValueError, match="iteration"):
        coord.encode(Broadcast(iteration=2**32, tau=[], lam=[], t1=0.0), to=1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="number"):
        coord.encode(ClockProbe(t1="soon"), to=1)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        coord.encode("hello", to=1)  # type: ignore[arg-type]
    assert coord.next_seq(1) == 1000 and ag.next_seq() == 5000


def test_numpy_scalars_encode() -> None:
    coord, ag = coordinator(), agent()
    msg = FinalSetpoints(converged=np.bool_(True), setpoints=[("pv", "b", np.float64(1.5), np.float32(2.0))])  # type: ignore[arg-type]
    got = ag.decode(coord.encode(msg, to=1))
    assert got is not None
    assert got.message == FinalSetpoints(converged=True, setpoints=(("pv", "b", 1.5, 2.0),))
    chunk = ConfigChunk(config_id=np.uint64(5), index=np.int64(0), count=1, data=b"")  # type: ignore[arg-type]
    assert ag.decode(coord.encode(chunk, to=1)) is not None


def test_codec_constructor_validation() -> None:
    with pytest.raises(ValueError, match="own key"):
        Codec(sender_id=1, keys={1: K1, 2: K2})
    with pytest.raises(ValueError, match="at least 16 bytes"):
        Codec(sender_id=0, keys={1: b"short"})
    codec = coordinator()
    with pytest.raises(ValueError, match="no link"):
        codec.open_session(3, NA[1], NC)
    with pytest.raises(ValueError, match="u64"):
        codec.open_session(1, NA[1], NC, initial_seq=2**64)


# ---------------------------------------------------------------- real socket


def test_datagram_over_loopback_udp() -> None:
    coord, ag = coordinator(), agent()
    msg = Broadcast(iteration=5, tau=np.arange(40.0), lam=np.ones(40), t1=time.time())
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(5.0)
        tx.sendto(coord.encode(msg, to=1), rx.getsockname())
        data, _ = rx.recvfrom(65535)
    got = ag.decode(data)
    assert got is not None and got.message == msg


# ---------------------------------------------------------------- keys


def test_make_key() -> None:
    a, b = make_key(), make_key()
    assert len(a) == 32 and a != b


def test_save_and_load_key(tmp_path: Path) -> None:
    path = tmp_path / "agent1.key"
    key = make_key()
    save_key(path, key)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert path.read_text().strip() == key.hex()
    assert load_key(path) == key
    path.chmod(0o644)  # an existing, too-open file is tightened on overwrite
    save_key(path, K1)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert load_key(path) == K1


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("not hex at all\n", "not one line of hex"),
        ("abc\n", "not one line of hex"),  # odd number of digits
        ("00" * 32 + "\n" + "00" * 32 + "\n", "not one line of hex"),
        ("0011\n", "need at least 16"),
        (b"\xff\xfe\x00".decode("latin-1"), "not"),
    ],
)
def test_load_key_errors_are_one_line_naming_the_file(tmp_path: Path, content: str, message: str) -> None:
    path = tmp_path / "bad.key"
    path.write_text(content, encoding="latin-1")
    with pytest.raises(KeyFileError, match=message) as info:
        load_key(path)
    text = str(info.value)
    assert str(path) in text and "\n" not in text


def test_load_key_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.key"
    with pytest.raises(KeyFileError, match="cannot read") as info:
        load_key(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


# ---------------------------------------------------------------- chunks and payload


def test_split_and_assemble_out_of_order_with_duplicates() -> None:
    payload = random.Random(1).randbytes(10_000)
    chunks = split_payload(payload, config_id=42, chunk_size=1100)
    assert len(chunks) == 10
    assert all(c.count == 10 and c.config_id == 42 for c in chunks)
    assert [len(c.data) for c in chunks] == [1100] * 9 + [100]
    order = chunks + chunks[3:7]
    random.Random(2).shuffle(order)
    asm = ChunkAssembler()
    results = [asm.add(c) for c in order]
    done = [r for r in results if r is not None]
    assert done == [payload]  # returned exactly once, on the completing chunk
    assert asm.complete and asm.payload == payload
    assert asm.received() == tuple(range(10))
    assert asm.add(chunks[0]) is None


def test_received_reports_progress() -> None:
    chunks = split_payload(b"x" * 50, config_id=1, chunk_size=10)
    asm = ChunkAssembler(config_id=1)
    assert asm.received() == ()
    asm.add(chunks[3])
    asm.add(chunks[1])
    assert asm.received() == (1, 3)
    assert not asm.complete
    assert asm.ack_state() == (0, (1, 3))
    asm.add(chunks[0])
    assert asm.ack_state() == (2, (3,))  # cumulative: 0 and 1 are "below 2"


def test_ack_state_is_bounded_and_lists_the_latest_arrivals() -> None:
    chunks = split_payload(bytes(300), config_id=1, chunk_size=1)
    asm = ChunkAssembler(config_id=1)
    for c in chunks[1:]:  # chunk 0 lost: nothing is below it
        asm.add(c)
    below, selective = asm.ack_state()
    assert below == 0 and len(selective) == 64 and selective == tuple(range(236, 300))
    asm.add(chunks[0])
    assert asm.ack_state() == (300, ())


def test_empty_payload_is_one_chunk() -> None:
    chunks = split_payload(b"", config_id=3)
    assert chunks == [ConfigChunk(config_id=3, index=0, count=1, data=b"")]
    assert ChunkAssembler().add(chunks[0]) == b""


def test_assembler_rejects_inconsistent_chunks() -> None:
    asm = ChunkAssembler()
    asm.add(ConfigChunk(config_id=1, index=0, count=3, data=b"a"))
    with pytest.raises(ValueError, match="count 4"):
        asm.add(ConfigChunk(config_id=1, index=1, count=4, data=b"b"))
    with pytest.raises(ValueError, match="config 2"):
        asm.add(ConfigChunk(config_id=2, index=1, count=3, data=b"b"))
    with pytest.raises(ValueError, match="different data"):
        asm.add(ConfigChunk(config_id=1, index=0, count=3, data=b"z"))
    assert asm.received() == (0,)  # the rejected chunks left nothing behind
    with pytest.raises(ValueError, match="chunk_size"):
        split_payload(b"abc", config_id=1, chunk_size=0)


def test_payload_round_trip_with_arrays() -> None:
    obj = {
        "area": 3,
        "name": "area-3",
        "rho": 50.0,
        "flags": [True, False, None],
        "nested": {"deep": [{"x": 1}, [1, 2.5, "s"]], 7: "int key"},
        "vec": np.linspace(0, 1, 5),
        "mat": np.arange(12, dtype=np.int32).reshape(3, 4),
        "big_endian": np.array([1.5, -2.0], dtype=">f8"),
        "mask": np.array([True, False]),
        "empty": np.zeros((0, 3)),
        "cplx": np.array([1 + 2j]),
        "scalar": np.int64(9),
        "blob": b"\x00\x01",
        "tuple": (1, 2),
    }
    back = unpack_payload(pack_payload(obj))
    assert isinstance(back, dict)
    for name in ("vec", "mat", "big_endian", "mask", "empty", "cplx"):
        got, want = back[name], obj[name]
        assert isinstance(got, np.ndarray)
        assert got.shape == want.shape and got.dtype.kind == want.dtype.kind  # type: ignore[union-attr]
        assert np.array_equal(got, want)
        assert got.flags.writeable
    assert back["big_endian"].dtype == np.float64
    assert back["nested"] == {"deep": [{"x": 1}, [1, 2.5, "s"]], 7: "int key"}
    assert back["flags"] == [True, False, None]
    assert back["scalar"] == 9 and back["tuple"] == [1, 2] and back["blob"] == b"\x00\x01"
    assert (back["area"], back["name"], back["rho"]) == (3, "area-3", 50.0)


def test_payload_errors() -> None:
    with pytest.raises(PayloadError, match="dtype object"):
        pack_payload({"x": np.array([object()])})
    with pytest.raises(PayloadError, match="set"):
        pack_payload({"x": {1, 2}})
    with pytest.raises(PayloadError, match="extension type 9"):
        unpack_payload(msgpack.packb(msgpack.ExtType(9, b"")))
    bad_array = msgpack.ExtType(1, msgpack.packb(["<f8", [3], b"\x00" * 16]))
    with pytest.raises(PayloadError, match="does not fit"):
        unpack_payload(msgpack.packb(bad_array))
    with pytest.raises(PayloadError, match="not a little-endian number"):
        unpack_payload(msgpack.packb(msgpack.ExtType(1, msgpack.packb(["|O", [0], b""]))))
    with pytest.raises(PayloadError):
        unpack_payload(b"\xc1")
    with pytest.raises(PayloadError):
        unpack_payload(b"\x92\x01")  # truncated


def test_200kB_config_through_a_20_percent_loss_link() -> None:
    """The coordinator resends what the agent's acks do not list until the agent acks everything."""
    rng = np.random.default_rng(11)
    config = {"area": 1, "matrix": rng.normal(size=(160, 160)), "names": [f"bus{i}" for i in range(500)]}
    payload = pack_payload(config)
    assert len(payload) > 200_000
    chunks = split_payload(payload, config_id=9, chunk_size=1100)
    coord = coordinator()
    ag = agent()
    loss = random.Random(5)

    def link(datagram: bytes) -> bytes | None:
        assert len(datagram) < 1400
        return None if loss.random() < 0.2 else datagram

    acked: set[int] = set()
    asm = ChunkAssembler()
    got: bytes | None = None
    rounds = 0
    sent = 0
    while len(acked) < len(chunks):
        rounds += 1
        assert rounds < 60, "retransmission did not converge"
        for chunk in chunks:
            if chunk.index in acked:
                continue
            sent += 1
            datagram = link(coord.encode(chunk, to=1))
            if datagram is None:
                continue
            rec = ag.decode(datagram)
            assert rec is not None
            done = asm.add(rec.message)  # type: ignore[arg-type]
            got = done if done is not None else got
        # one ack per round, listing everything held so far (itself subject to loss)
        below, selective = asm.ack_state()
        ack = link(ag.encode(ConfigAck(config_id=9, below=below, selective=selective), to=0))
        if ack is not None:
            rec = coord.decode(ack)
            assert rec is not None
            acked.update(range(rec.message.below), rec.message.selective)  # type: ignore[union-attr]
    assert got == payload
    back = unpack_payload(got)
    assert np.array_equal(back["matrix"], config["matrix"])  # type: ignore[index]
    assert back["names"] == config["names"]  # type: ignore[index]
    assert sent > len(chunks)  # losses forced retransmissions
    assert not ag.drops and not coord.drops
