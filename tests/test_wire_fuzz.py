"""Property tests: the decoder never raises, drops with a documented reason or returns a valid message.

Inputs: random bytes, bit flips of valid datagrams, valid tags over garbage headers and bodies, and
random valid messages (round trip). A few thousand examples each, well under 30 s in total.
"""

from __future__ import annotations

import contextlib
import math
from collections import Counter
from typing import Any

import msgpack
import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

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
    LocalUpdate,
    MeasureRequest,
    PayloadError,
    PeriodChunk,
    Received,
    SetpointsAck,
    Shutdown,
    split_payload,
    unpack_payload,
)
from extods.wire.body import DOWNLINK, HANDSHAKE, MESSAGE_CLASSES, UPLINK, MsgType
from extods.wire.codec import HEADER, MAGIC, OLD_VERSIONS, VERSION, compute_tag
from extods.wire.session import derive_session

K1 = bytes(range(32))
NA, NC = b"a" * 16, b"c" * 16
S1 = derive_session(K1, 1, NA, NC)
SESSION = S1.session_id
HANDSHAKE_TYPES = {t for t in MsgType if MESSAGE_CLASSES[t] in HANDSHAKE}
MANY = settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SOME = settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])

U64 = 2**64
finite_or_not = st.floats(allow_nan=True, allow_infinity=True)
arrays = st.lists(finite_or_not, max_size=60).map(lambda xs: np.array(xs, dtype=np.float64))
text = st.text(max_size=40)
u32 = st.integers(0, 2**32 - 1)
u64 = st.integers(0, U64 - 1)


def coordinator(seq: int = 10) -> Codec:
    codec = Codec(sender_id=0, keys={1: K1})
    codec.open_session(1, NA, NC, initial_seq=seq)
    return codec


def agent(seq: int = 10) -> Codec:
    codec = Codec(sender_id=1, keys={1: K1})
    codec.open_session(0, NA, NC, initial_seq=seq)
    return codec


def key_for(msg_type: int, sender: int) -> bytes:
    """The key a datagram of this type and sender is tagged with on link 1 (session SESSION)."""
    if msg_type in HANDSHAKE_TYPES:
        return K1
    return S1.downlink_key if sender == 0 else S1.uplink_key


def session_for(msg_type: int) -> int:
    return 0 if msg_type in HANDSHAKE_TYPES else SESSION


ANY_DROP = {"truncated", "bad_version", "old_version", "bad_type", "unknown_sender", "wrong_session", "bad_tag"}

def assert_one_drop(codec: Codec, allowed: set[str] | None = None) -> str:
    assert sum(codec.drops.values()) == 1, codec.drops
    (reason,) = codec.drops
    assert reason in DROP_REASONS
    if allowed is not None:
        assert reason in allowed, reason
    return reason


def assert_valid(got: Received) -> None:
    """Every field of a decoded message has the type and range the schema promises."""
    msg = got.message
    assert type(msg) is MESSAGE_CLASSES[got.msg_type]
    for name, value in vars(msg).items():
        if isinstance(value, np.ndarray):
            assert value.dtype == np.float64 and value.ndim == 1, name
        elif name in ("t1", "t2", "t3", "t_lo_s", "objective", "t_start", "period_s"):
            assert type(value) is float, name
        elif name in ("status", "reason", "agent_version"):
            assert type(value) is str, name
        elif name in ("data", "nonce", "padding", "nonce_a", "nonce_c", "cookie", "fresh"):
            assert type(value) is bytes
        elif name in ("converged", "ready", "curvature"):  # (LocalUpdate's curvature is an array: above)
            assert type(value) is bool
        elif name == "selective":
            assert all(type(i) is int and 0 <= i < 2**32 for i in value)
        elif name == "drops":
            assert all(type(r) is str and type(n) is int and 0 <= n < 2**32 for r, n in value)
        elif name == "kpi":  # LocalUpdate's radio KPIs: known names, floats finite, texts short
            assert all(type(k) is str and ((type(v) is float and math.isfinite(v)) or (type(v) is str and len(v) <= 32))
                       for k, v in value)
        elif name == "setpoints":
            for pv, phase, p_kw, q_kvar in value:
                assert (type(pv), type(phase), type(p_kw), type(q_kvar)) == (str, str, float, float)
        else:
            assert type(value) is int and 0 <= value < U64, name
    if isinstance(msg, Broadcast | LocalUpdate):
        assert msg.iteration == got.iteration
    if isinstance(msg, ConfigChunk | PeriodChunk):
        assert msg.index < msg.count
    if isinstance(msg, Hello):
        assert msg.area == got.sender_id


# ---------------------------------------------------------------- random bytes


@MANY
@given(st.binary(max_size=300))
def test_random_bytes_are_dropped(data: bytes) -> None:
    for codec in (coordinator(), agent()):
        assert codec.decode(data) is None
        assert_one_drop(codec, ANY_DROP)


@MANY
@given(st.binary(min_size=43, max_size=300))
def test_random_bytes_from_a_known_sender_fail_the_tag(data: bytes) -> None:
    codec = coordinator()
    forged = HEADER.pack(MAGIC, VERSION, MsgType.HELLO, 0, 1, 0, 0) + data[26:]
    assert codec.decode(forged) is None
    assert_one_drop(codec, {"bad_tag"})


# ---------------------------------------------------------------- bit flips

VALID = [
    ClockProbe(t1=1.7e9),
    Broadcast(iteration=3, tau=np.linspace(0, 1, 24), lam=np.ones(24), t1=1.7e9),
    ConfigChunk(config_id=5, index=1, count=3, data=bytes(range(200))),
    FinalSetpoints(converged=True, setpoints=(("pv1", "a", 1.0, 2.0),)),
    Shutdown(reason="done"),
    PeriodChunk(period=4, index=0, count=2, data=bytes(range(120))),
    MeasureRequest(period=4, t_start=1.7e9, period_s=900.0),
]
VALID_DATAGRAMS = [coordinator().encode(m, to=1) for m in VALID]


@MANY
@given(st.sampled_from(VALID_DATAGRAMS), st.data())
def test_bit_flips_of_valid_datagrams_are_dropped(datagram: bytes, data: st.DataObject) -> None:
    nbits = 8 * len(datagram)
    flips = data.draw(st.lists(st.integers(0, nbits - 1), min_size=1, max_size=8, unique=True))
    damaged = bytearray(datagram)
    for bit in flips:
        damaged[bit // 8] ^= 1 << (bit % 8)
    codec = agent()
    assert codec.decode(bytes(damaged)) is None
    assert_one_drop(codec, ANY_DROP - {"truncated"})
    assert codec.decode(datagram) is not None  # the drop left no trace


@MANY
@given(st.sampled_from(VALID_DATAGRAMS), st.integers(0, 400), st.binary(max_size=20))
def test_cut_or_extended_datagrams_are_dropped(datagram: bytes, keep: int, extra: bytes) -> None:
    mangled = datagram[:keep] + extra
    codec = agent()
    got = codec.decode(mangled)
    if mangled == datagram:
        assert got is not None
    else:
        assert got is None
        assert_one_drop(codec, ANY_DROP)


# ---------------------------------------------------------------- valid tag, garbage inside

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), U64 - 1),
    finite_or_not,
    text,
    st.binary(max_size=40),
    st.lists(finite_or_not, max_size=6).map(lambda xs: np.array(xs, dtype="<f8").tobytes()),
)
objects = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=6), st.dictionaries(st.one_of(text, st.integers(0, 9)), inner, max_size=4)
    ),
    max_leaves=20,
)


def _packed(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


bodies = st.one_of(st.binary(min_size=1, max_size=200), objects.map(_packed))

# Bodies shaped like the schemas: each field mostly of the right kind, sometimes anything, and
# sometimes the wrong number of fields, so that many get past msgpack to the schema check and a
# good share decode.
f8_bin = st.lists(finite_or_not, max_size=6).map(lambda xs: np.array(xs, dtype="<f8").tobytes())
any_int = st.integers(-(2**63), U64 - 1)
setpoint_rows = st.lists(st.tuples(text, text, finite_or_not, finite_or_not).map(list), max_size=3)
FIELDS = {
    MsgType.HELLO: [st.just(1), st.binary(min_size=15, max_size=17), text, st.binary(max_size=12)],
    MsgType.CHALLENGE: [st.binary(min_size=16, max_size=16)] * 2 + [st.binary(min_size=15, max_size=17)],
    MsgType.HELLO2: [st.binary(min_size=15, max_size=17)] + [st.binary(min_size=16, max_size=16)] * 2,
    MsgType.CONFIG_CHUNK: [u64, st.integers(0, 5), st.integers(0, 5), st.binary(max_size=12)],
    MsgType.CONFIG_ACK: [u64, st.lists(st.integers(0, 2**32), max_size=5), st.booleans()],
    MsgType.CLOCK_PROBE: [finite_or_not],
    MsgType.CLOCK_REPLY: [finite_or_not, finite_or_not, finite_or_not],
    MsgType.BROADCAST: [f8_bin, f8_bin, finite_or_not],
    MsgType.LOCAL_UPDATE: [f8_bin, finite_or_not, finite_or_not, finite_or_not, text, finite_or_not, f8_bin],
    MsgType.FINAL_SETPOINTS: [st.booleans(), setpoint_rows],
    MsgType.SETPOINTS_ACK: [u32],
    MsgType.SHUTDOWN: [text],
    MsgType.PERIOD_CHUNK: [u32, st.integers(0, 5), st.integers(0, 5), st.binary(max_size=12)],
    MsgType.PERIOD_ACK: [u32, st.lists(st.integers(0, 2**32), max_size=5), st.booleans()],
    MsgType.MEASURE_REQUEST: [u32, finite_or_not, finite_or_not],
    MsgType.MEASUREMENT: [u32, st.binary(max_size=12)],
    # a Fragment: any message type, index and count around the edges (count 1 completes at once), a piece
    MsgType.FRAGMENT: [st.integers(0, 20), st.integers(0, 3), st.integers(0, 3), st.binary(max_size=12)],
}
field_values = st.one_of(
    any_int, finite_or_not, st.booleans(), text, f8_bin, st.binary(max_size=12), setpoint_rows, objects
)
DOWN_TYPES = [t for t in MsgType if MESSAGE_CLASSES[t] in DOWNLINK]
UP_TYPES = [t for t in MsgType if MESSAGE_CLASSES[t] in UPLINK]


@st.composite
def shaped_bodies(draw: st.DrawFn, msg_type: MsgType) -> bytes:
    if draw(st.integers(0, 9)) == 0:  # the wrong number of fields
        return _packed(draw(st.lists(field_values, max_size=7)))
    # each field: the right kind three times in four, anything otherwise
    return _packed([draw(right if draw(st.integers(0, 3)) else field_values) for right in FIELDS[msg_type]])


def _check_decoded(
    codec: Codec, got: Received | None, allowed: set[str], seq: int, iteration: int, sender: int = 0
) -> None:
    if got is None:
        if not codec.drops:  # a valid fragment of a message that is not complete yet: held, nothing dropped
            assert codec.pending_messages(sender) == 1
            event("fragment held")
            return
        event(assert_one_drop(codec, allowed | {"bad_fragment"} if allowed == {"malformed"} else allowed))
        return
    assert not codec.drops
    event(f"valid {got.msg_type.name}")
    assert (got.session_id, got.sender_id, got.seq, got.iteration) == (session_for(got.msg_type), sender, seq,
                                                                        iteration)
    assert_valid(got)
    # a decoded message re-encodes, decodes again, and is then stable byte for byte
    to = 1 if sender == 0 else 0

    def reencode(msg: Any) -> bytes:
        codec = coordinator(seq) if sender == 0 else agent(seq)
        return codec.encode(msg, to=to, iteration=iteration)

    first = reencode(got.message)
    again = (agent() if sender == 0 else coordinator()).decode(first)
    assert again is not None and again.msg_type == got.msg_type
    assert reencode(again.message) == first


@MANY
@given(
    magic=st.sampled_from([MAGIC] * 6 + [b"\x00\x00", MAGIC[::-1]]),
    version=st.sampled_from([VERSION] * 6 + [0, 1, 3, 255]),
    msg_type=st.one_of(st.sampled_from(DOWN_TYPES), st.integers(0, 255)),
    session=st.one_of(st.just(SESSION), st.just(0), u64),
    seq=u64,
    iteration=u32,
    body=st.one_of(bodies, st.data()),
)
def test_valid_tag_over_garbage_header(
    magic: bytes, version: int, msg_type: int, session: int, seq: int, iteration: int, body: Any
) -> None:
    if not isinstance(body, bytes):  # draw a body that fits the type, to see the header decide alone
        body = body.draw(shaped_bodies(MsgType(msg_type)) if msg_type in DOWN_TYPES else bodies)
    signed = HEADER.pack(magic, version, int(msg_type), session, 0, seq, iteration) + body
    codec = agent()
    got = codec.decode(signed + compute_tag(key_for(msg_type, 0), signed))
    allowed = {"malformed"}
    if (magic, version) != (MAGIC, VERSION):
        allowed = {"old_version" if magic == MAGIC and version in OLD_VERSIONS else "bad_version"}
    elif msg_type not in DOWN_TYPES:
        allowed = {"bad_type"}
    elif session != session_for(msg_type):
        allowed = {"wrong_session"}
    _check_decoded(codec, got, allowed, seq, iteration)


@MANY
@given(
    downlink=st.booleans(),
    data=st.data(),
    seq=u64,
    iteration=u32,
    raw=st.one_of(st.just(b""), st.binary(max_size=20)),
)
def test_valid_tag_over_garbage_body(downlink: bool, data: st.DataObject, seq: int, iteration: int, raw: bytes) -> None:
    msg_type = data.draw(st.sampled_from(DOWN_TYPES if downlink else UP_TYPES))
    body = data.draw(shaped_bodies(msg_type)) + raw
    sender, codec = (0, agent()) if downlink else (1, coordinator())
    signed = HEADER.pack(MAGIC, VERSION, msg_type, session_for(msg_type), sender, seq, iteration) + body
    got = codec.decode(signed + compute_tag(key_for(msg_type, sender), signed))
    _check_decoded(codec, got, {"malformed"}, seq, iteration, sender)


# ---------------------------------------------------------------- round trip of valid messages

bin16 = st.binary(min_size=16, max_size=16)
coord_messages = st.one_of(
    st.builds(Challenge, nonce_a=bin16, nonce_c=bin16, cookie=bin16),
    st.builds(ConfigChunk, config_id=u64, index=st.just(0), count=st.integers(1, 2**32 - 1), data=st.binary()),
    st.builds(ClockProbe, t1=finite_or_not),
    st.builds(Broadcast, iteration=u32, tau=arrays, lam=arrays, t1=finite_or_not),
    st.builds(
        FinalSetpoints,
        converged=st.booleans(),
        setpoints=st.lists(st.tuples(text, text, finite_or_not, finite_or_not), max_size=10).map(tuple),
    ),
    st.builds(Shutdown, reason=text),
)
agent_messages = st.one_of(
    st.builds(Hello, area=st.just(1), nonce=bin16, agent_version=text, fresh=st.sampled_from([b"", bytes(16)]),
              padding=st.binary(max_size=100)),
    st.builds(Hello2, nonce_a=bin16, nonce_c=bin16, cookie=bin16),
    st.builds(lambda cid, below, above, ready: ConfigAck(cid, below, tuple(sorted({below + d for d in above})),
                                                        ready=ready),
              u64, st.integers(0, 2**31), st.lists(st.integers(0, 1000), max_size=64), st.booleans()),
    st.builds(ClockReply, t1=finite_or_not, t2=finite_or_not, t3=finite_or_not),
    st.builds(
        LocalUpdate,
        iteration=u32,
        gamma=arrays,
        t2=finite_or_not,
        t3=finite_or_not,
        t_lo_s=finite_or_not,
        status=text,
        objective=finite_or_not,
        pv=arrays,
    ),
    st.builds(SetpointsAck, count=u32),
    st.builds(Shutdown, reason=text),
)


def _same_setpoints(a: FinalSetpoints, b: FinalSetpoints) -> bool:
    def norm(rows: tuple) -> list:  # type: ignore[type-arg]
        return [tuple("nan" if isinstance(v, float) and math.isnan(v) else v for v in row) for row in rows]

    return a.converged == b.converged and norm(a.setpoints) == norm(b.setpoints)


@MANY
@given(coord_messages, agent_messages)
def test_valid_messages_round_trip(down: Any, up: Any) -> None:
    coord, ag = coordinator(), agent()
    got_down = ag.decode(coord.encode(down, to=1))
    got_up = coord.decode(ag.encode(up, to=0))
    assert got_down is not None and got_up is not None
    for got, sent in ((got_down, down), (got_up, up)):
        assert_valid(got)
        if isinstance(sent, FinalSetpoints):  # plain dataclass equality treats NaN != NaN
            assert _same_setpoints(got.message, sent)  # type: ignore[arg-type]
        elif isinstance(sent, ClockProbe | ClockReply) and any(math.isnan(v) for v in vars(sent).values()):
            assert np.array_equal(list(vars(got.message).values()), list(vars(sent).values()), equal_nan=True)
        else:
            assert got.message == sent
    assert not coord.drops and not ag.drops


@SOME
@given(st.lists(st.one_of(st.integers(0, 3000), st.integers(0, U64 - 1)), min_size=1, max_size=200))
def test_replay_window_matches_a_reference_model(seqs: list[int]) -> None:
    """Any arrival order: accepted iff above the highest seen, or inside the window and not seen yet."""
    codec = agent()
    size = 1024
    seen: set[int] = set()
    top = -1
    expected: Counter[str] = Counter()
    for seq in seqs:
        sender = coordinator(seq)
        got = codec.decode(sender.encode(Shutdown(reason=""), to=1))
        if seq > top:
            want = None
        elif top - seq >= size:
            want = "stale"
        elif seq in seen:
            want = "duplicate"
        else:
            want = None
        if want is None:
            assert got is not None and got.seq == seq
            seen.add(seq)
            top = max(top, seq)
        else:
            assert got is None
            expected[want] += 1
    assert codec.drops == expected


# ---------------------------------------------------------------- chunks and payloads


@SOME
@given(st.binary(max_size=5000), st.integers(1, 700), st.randoms(use_true_random=False))
def test_chunks_reassemble_in_any_order(payload: bytes, chunk_size: int, rnd: Any) -> None:
    chunks = split_payload(payload, config_id=1, chunk_size=chunk_size)
    order = chunks + [rnd.choice(chunks) for _ in range(len(chunks) // 2)]
    rnd.shuffle(order)
    asm = ChunkAssembler()
    results = [asm.add(c) for c in order]
    assert [r for r in results if r is not None] == [payload]
    assert Counter(asm.received()) == Counter(range(len(chunks)))


@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(st.binary(max_size=300), objects.map(_packed)))
def test_unpack_payload_raises_only_payload_error(data: bytes) -> None:
    with contextlib.suppress(PayloadError):
        unpack_payload(data)
