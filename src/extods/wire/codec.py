"""Datagram codec, protocol version 4: fixed header + msgpack body + truncated HMAC-SHA256 tag.

One ``Codec`` per endpoint. Handshake datagrams (Hello, Challenge, Hello2) travel in session 0,
tagged with the link key, and have no replay window: the protocol handles them statelessly and
idempotently. Every other datagram belongs to a session opened with ``open_session`` (keys derived
from the link key and both handshake nonces, ``extods.wire.session``), is tagged with that
session's key of its direction and passes that session's replay window; sequence numbers start at 1
in every session. ``decode`` checks cheapest-first (size, version, type, sender, session, source
address, tag, replay window, body) and returns ``None`` for anything it drops, counting the reason in
``drops``. A dropped datagram changes nothing else. The layout is specified in docs/protocol.md.

Large messages: ``encode_datagrams`` sends a session message whose datagram would exceed ``max_send_bytes``
as Fragments (``extods.wire.fragments``), each an ordinary session datagram; ``decode`` returns None for a
fragment that leaves its message incomplete and the whole message on its last fragment (per session
reassembly, bounded in count, bytes and time: ``now`` drives the expiry).

Source addresses (when the driver passes them): a session datagram from its session's address, or a
handshake datagram from the address of the sender's session (or, at an agent, from the coordinator's
address), costs no budget; anything else gets its tag computed only within a budget per source host
and area (``handshake_rate_per_s``; ``SourceBudget``), so that a keyless flood from other hosts costs a
header parse each and spends nothing of anyone else's.
"""

from __future__ import annotations

import hmac
import struct
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import msgpack

from extods.wire.body import (
    DOWNLINK,
    FRESH_BYTES,
    HANDSHAKE,
    ITERATION_IN_HEADER,
    MESSAGE_CLASSES,
    MSG_TYPE_OF,
    U16,
    U32,
    U64,
    UPLINK,
    MsgType,
    decode_body,
    encode_body,
)
from extods.wire.fragments import (
    DEFAULT_MAX_DATAGRAM_BYTES,
    DEFAULT_MAX_MESSAGE_BYTES,
    DEFAULT_MAX_PENDING,
    DEFAULT_REASSEMBLY_TIMEOUT_S,
    MAX_FRAGMENTS,
    MIN_MAX_DATAGRAM_BYTES,
    Reassembly,
    piece_bytes,
    split_body,
)
from extods.wire.keys import MIN_KEY_BYTES
from extods.wire.messages import ConfigAck, Fragment, Hello, Message, PeriodAck
from extods.wire.session import SessionKeys, derive_session

MAGIC = b"XD"
VERSION = 4
OLD_VERSIONS = frozenset({1, 2, 3})  # versions this codec recognises, drops and reports (one log line)
HEADER = struct.Struct("!2sBBQHQI")  # magic, version, msg_type, session_id, sender_id, seq, iteration
HEADER_SIZE = HEADER.size  # 26
SENDER_OFFSET = 12  # magic(2) + version(1) + msg_type(1) + session_id(8)
TAG_SIZE = 16
MIN_DATAGRAM = HEADER_SIZE + 1 + TAG_SIZE  # a body is at least one msgpack byte
HELLO_MIN_BYTES = 128  # a Hello is padded to this; a coordinator answers nothing to a shorter one
COORDINATOR_ID = 0
DEFAULT_MAX_DATAGRAM = 65507  # largest UDP payload over IPv4
DEFAULT_REPLAY_WINDOW = 1024
MAX_ACK_DATAGRAM = 512  # a version 3 ConfigAck / PeriodAck is at most 381 bytes; a larger one is not read
MAX_DATAGRAM_OF: dict[type, int] = {ConfigAck: MAX_ACK_DATAGRAM, PeriodAck: MAX_ACK_DATAGRAM}
_MSG_TYPES: dict[int, MsgType] = {int(t): t for t in MsgType}
# never travel in fragments: the handshake (session 0), the acks (a size limit of their own), a Fragment itself
UNFRAGMENTED: frozenset[type] = HANDSHAKE | frozenset(MAX_DATAGRAM_OF) | {Fragment}
MAX_TRACKED_SOURCES = 4096  # source hosts whose budget is remembered (the least recently seen are forgotten)

DROP_REASONS: tuple[str, ...] = (
    "oversize",
    "oversize_ack",
    "truncated",
    "old_version",
    "bad_version",
    "bad_type",
    "unknown_sender",
    "wrong_session",
    "handshake_rate",
    "address_rate",
    "bad_tag",
    "duplicate",
    "stale",
    "malformed",
    "bad_fragment",
    "oversize_message",
    "incomplete_message",
    "late_fragment",
)


def compute_tag(key: bytes, signed: bytes) -> bytes:
    """The datagram tag: HMAC-SHA256(key, everything before the tag), first 16 bytes."""
    return hmac.digest(key, signed, "sha256")[:TAG_SIZE]


def padded_hello(area: int, nonce: bytes, agent_version: str, fresh: bytes = b"") -> Hello:
    """A Hello whose datagram is at least ``HELLO_MIN_BYTES`` long (zero padding); ``fresh`` the echoed token."""
    if len(fresh) not in (0, FRESH_BYTES):
        raise ValueError(f"Hello.fresh must be empty or {FRESH_BYTES} bytes")
    bare = Hello(area=area, nonce=nonce, agent_version=agent_version, fresh=fresh)
    size = HEADER_SIZE + len(msgpack.packb(encode_body(bare), use_bin_type=True)) + TAG_SIZE
    return Hello(area=area, nonce=nonce, agent_version=agent_version, fresh=fresh,
                 padding=bytes(max(0, HELLO_MIN_BYTES - size)))


def source_host(addr: object) -> object:
    """The host part of a source address (its budget is shared by every port of that host)."""
    return addr[0] if isinstance(addr, tuple) and addr else addr


class SourceBudget:
    """Token buckets per key (a source host and a sender): ``rate_per_s`` sustained, a burst of one second's worth.

    At most ``MAX_TRACKED_SOURCES`` hosts are remembered; the least recently charged is forgotten first
    (it comes back with a full bucket: a bound on memory, not on any one host's rate of tag checks).
    """

    def __init__(self, rate_per_s: float, *, max_sources: int = MAX_TRACKED_SOURCES) -> None:
        if not rate_per_s > 0:
            raise ValueError(f"handshake_rate_per_s must be positive, got {rate_per_s}")
        self.rate_per_s = rate_per_s
        self.max_sources = max_sources
        self._tokens: dict[object, tuple[float, float]] = {}

    def take(self, key: object, now: float) -> bool:
        """Charge one token to ``key``; False if its bucket is empty."""
        rate = self.rate_per_s
        tokens, last = self._tokens.pop(key, (rate, now))
        tokens = min(rate, tokens + max(0.0, now - last) * rate)
        allowed = tokens >= 1.0
        self._tokens[key] = (tokens - 1.0 if allowed else tokens, now)  # re-inserted: most recent last
        if len(self._tokens) > self.max_sources:
            del self._tokens[next(iter(self._tokens))]
        return allowed


@dataclass(frozen=True)
class Received:
    """A datagram that passed every check: its header fields and its message."""

    session_id: int
    sender_id: int
    seq: int
    iteration: int
    msg_type: MsgType
    message: Message
    new_session: bool = False  # the first datagram of a pending session, which now replaced the open one
    datagram_sizes: tuple[int, ...] = ()  # a message that came in fragments: each piece's datagram size


class ReplayWindow:
    """Sliding-window replay check over one sender's sequence numbers (as in DTLS / IPsec).

    Remembers the highest sequence number accepted and, as a bitmap, which of the ``size`` numbers
    at and below it were seen. ``check`` only looks; ``accept`` records, so a datagram that fails a
    later check leaves the window untouched.
    """

    def __init__(self, size: int = DEFAULT_REPLAY_WINDOW) -> None:
        if size < 64:
            raise ValueError(f"replay window must cover at least 64 sequence numbers, got {size}")
        self.size = size
        self.top: int | None = None  # highest accepted seq
        self._bits = 0  # bit i set: seq (top - i) was accepted
        self._mask = (1 << size) - 1

    def check(self, seq: int) -> str | None:
        """``None`` if ``seq`` is new, else the drop reason "duplicate" or "stale"."""
        if self.top is None or seq > self.top:
            return None
        back = self.top - seq
        if back >= self.size:
            return "stale"
        return "duplicate" if (self._bits >> back) & 1 else None

    def accept(self, seq: int) -> None:
        """Record ``seq`` as seen (call only after ``check`` said it is new)."""
        if self.top is None:
            self.top, self._bits = seq, 1
        elif seq > self.top:
            jump = seq - self.top
            # a jump past the whole window forgets everything (and must not build a huge shifted int)
            self._bits = ((self._bits << jump) | 1) & self._mask if jump < self.size else 1
            self.top = seq
        else:
            self._bits |= 1 << (self.top - seq)


class _Session:
    """One open session with one peer: its keys, the next sequence number, its replay window."""

    def __init__(self, keys: SessionKeys, *, send_key: bytes, recv_key: bytes, initial_seq: int, window: int,
                 reassembly: Reassembly, addr: object = None) -> None:
        self.keys = keys
        self.reassembly = reassembly  # the peer's messages in fragments, not yet complete
        self.unreported_new = False  # became the open session on a fragment: the next Received says new_session
        self.send_key = send_key
        self.recv_key = recv_key
        self.next_seq = initial_seq
        self.window = ReplayWindow(window)
        self.addr = addr  # the peer's address (None: not known, no address check)


class Codec:
    """Encoder/decoder for one endpoint (the coordinator, id 0, or the agent of one area).

    ``keys`` maps agent ids to link keys: the coordinator holds every agent's key, an agent only its
    own. The coordinator holds at most one session per agent, an agent one with the coordinator;
    opening a session replaces the peer's previous one (whose datagrams are then ``wrong_session``).
    """

    def __init__(
        self,
        *,
        sender_id: int,
        keys: Mapping[int, bytes],
        max_datagram: int = DEFAULT_MAX_DATAGRAM,
        replay_window: int = DEFAULT_REPLAY_WINDOW,
        handshake_rate_per_s: float | None = None,
        max_send_bytes: int | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        max_pending_messages: int = DEFAULT_MAX_PENDING,
        reassembly_timeout_s: float = DEFAULT_REASSEMBLY_TIMEOUT_S,
    ) -> None:
        if not 0 <= sender_id < U16:
            raise ValueError(f"sender_id = {sender_id} is outside 0..{U16 - 1}")
        for agent, key in keys.items():
            if not 1 <= agent < U16:
                raise ValueError(f"key for agent id {agent}: agent ids are 1..{U16 - 1}")
            if not isinstance(key, bytes) or len(key) < MIN_KEY_BYTES:
                raise ValueError(f"key for agent {agent} must be at least {MIN_KEY_BYTES} bytes")
        if sender_id != COORDINATOR_ID and set(keys) != {sender_id}:
            raise ValueError(f"agent {sender_id} must hold exactly its own key, got keys for {sorted(keys)}")
        if not MIN_DATAGRAM <= max_datagram <= DEFAULT_MAX_DATAGRAM:
            raise ValueError(f"max_datagram = {max_datagram} is outside {MIN_DATAGRAM}..{DEFAULT_MAX_DATAGRAM}")
        if max_send_bytes is None:  # the default, or the receive limit when that is lower
            max_send_bytes = min(DEFAULT_MAX_DATAGRAM_BYTES, max_datagram)
        if not MIN_MAX_DATAGRAM_BYTES <= max_send_bytes <= max_datagram:
            raise ValueError(f"max_send_bytes = {max_send_bytes} is outside {MIN_MAX_DATAGRAM_BYTES}..{max_datagram}")
        ReplayWindow(replay_window)  # validate the size now rather than at the first session
        if replay_window <= MAX_FRAGMENTS:
            raise ValueError(f"replay window {replay_window} must exceed the {MAX_FRAGMENTS} fragments of a message")
        self.max_send_bytes = max_send_bytes
        self._reassembly_bounds = {"max_message_bytes": max_message_bytes, "max_pending": max_pending_messages,
                                   "timeout_s": reassembly_timeout_s}
        Reassembly(Counter(), **self._reassembly_bounds)  # validate the bounds now
        self.sender_id = sender_id
        self._keys = dict(keys)
        self.max_datagram = max_datagram
        self._replay_size = replay_window
        self._sessions: dict[int, _Session] = {}
        self.drops: Counter[str] = Counter()
        # Handshake datagrams are tagged with the long-lived link key and have no window, so anyone can
        # send them; with a rate, at most that many per source host, sender and second (burst: one second's worth)
        # get their tag computed unless they come from the sender's session address, and a keyless flood
        # costs a header parse, not an HMAC. Session datagrams from another address than their session's
        # are charged to the same budget (a moved agent is still followed, at that rate).
        self.handshake_rate_per_s = handshake_rate_per_s
        self._budget = SourceBudget(handshake_rate_per_s) if handshake_rate_per_s is not None else None
        self._peer_addr: dict[int, object] = {}  # an agent: the coordinator's address
        # an agent's session being proven (Challenge answered, no datagram of it yet): peer -> session
        self._pending: dict[int, _Session] = {}

    # -------------------------------------------------------------------------------- sessions

    @property
    def is_coordinator(self) -> bool:
        return self.sender_id == COORDINATOR_ID

    def _link_key(self, peer: int) -> bytes | None:
        """The key of the link to ``peer``, or None if this endpoint has no link to it."""
        if self.is_coordinator:
            return self._keys.get(peer) if peer != COORDINATOR_ID else None
        return self._keys.get(self.sender_id) if peer == COORDINATOR_ID else None

    def set_peer_address(self, peer: int, addr: object) -> None:
        """The address ``peer`` sends from (an agent: the coordinator's); the open session's address too."""
        self._peer_addr[peer] = addr
        session = self._sessions.get(peer)
        if session is not None:
            session.addr = addr

    def open_session(self, peer: int, nonce_a: bytes, nonce_c: bytes, *, initial_seq: int = 1,
                     addr: object = None, pending: bool = False) -> int:
        """Derive and install the session with ``peer`` of these handshake nonces; returns its id.

        ``addr``: the peer's address in it (datagrams from elsewhere are charged to the source budget).
        ``pending`` (an agent that answered a Challenge): the session is installed beside the open one and
        replaces it with its first valid datagram (``Received.new_session``); until then the open session
        keeps working, and sends still go in it.
        """
        key = self._link_key(peer)
        if key is None:
            raise ValueError(f"endpoint {self.sender_id} has no link (key) to endpoint {peer}")
        area = peer if self.is_coordinator else self.sender_id
        keys = derive_session(key, area, nonce_a, nonce_c)
        if not 0 <= initial_seq < U64:
            raise ValueError(f"initial_seq = {initial_seq} is outside the u64 range")
        send, recv = (keys.downlink_key, keys.uplink_key)
        if not self.is_coordinator:
            send, recv = recv, send
        session = _Session(keys, send_key=send, recv_key=recv, initial_seq=initial_seq, window=self._replay_size,
                           reassembly=Reassembly(self.drops, **self._reassembly_bounds),
                           addr=addr if addr is not None else self._peer_addr.get(peer))
        if pending:
            self._end(self._pending.pop(peer, None))
            self._pending[peer] = session
        else:
            self._end(self._pending.pop(peer, None))
            self._end(self._sessions.get(peer))
            self._sessions[peer] = session
        return keys.session_id

    @staticmethod
    def _end(session: _Session | None) -> None:
        """A session is forgotten: the messages it still had in reassembly are lost (counted)."""
        if session is not None:
            session.reassembly.close()

    def cancel_pending(self, peer: int = COORDINATOR_ID) -> None:
        """Forget the session being proven with ``peer`` (its Hello2 went unanswered); the open one stays."""
        self._end(self._pending.pop(peer, None))

    def close_session(self, peer: int) -> None:
        """Forget the session with ``peer`` (its datagrams are dropped from now on), and any pending one."""
        self._end(self._sessions.pop(peer, None))
        self._end(self._pending.pop(peer, None))

    def session_id(self, peer: int = COORDINATOR_ID) -> int:
        """The id of the open session with ``peer``, 0 if none (an agent's peer is the coordinator, 0)."""
        session = self._sessions.get(peer)
        return 0 if session is None else session.keys.session_id

    def pending_messages(self, peer: int = COORDINATOR_ID) -> int:
        """Messages of ``peer``'s open session in reassembly now (some of their fragments have arrived)."""
        session = self._sessions.get(peer)
        return 0 if session is None else session.reassembly.pending

    def next_seq(self, peer: int = COORDINATOR_ID) -> int:
        """The sequence number the next session datagram to ``peer`` will carry (0 without a session)."""
        session = self._sessions.get(peer)
        return 0 if session is None else session.next_seq

    # -------------------------------------------------------------------------------- encode

    def encode(self, msg: Message, *, to: int, iteration: int = 0) -> bytes:
        """The datagram carrying ``msg`` to endpoint ``to``.

        Handshake messages go in session 0 with seq 0 under the link key; every other message needs
        an open session with ``to`` and takes its next sequence number. The header's iteration is
        ``msg.iteration`` for Broadcast/LocalUpdate, else ``iteration``. Raises ValueError for a
        message out of range, no link or no session to ``to``, or a datagram over the limit.
        """
        msg_type, key, session, iteration, body = self._prepare(msg, to, iteration)
        return self._whole(type(msg).__name__, msg_type, key, session, iteration, body)

    def _whole(self, name: str, msg_type: MsgType, key: bytes, session: _Session | None, iteration: int,
               body: bytes) -> bytes:
        """One datagram of the whole message, within ``max_datagram``; takes the session's next seq."""
        datagram = self._seal(msg_type, key, session, iteration, body)
        if len(datagram) > self.max_datagram:
            raise ValueError(f"{name} needs {len(datagram)} bytes, over the {self.max_datagram}-byte limit")
        if session is not None:
            session.next_seq += 1
        return datagram

    def encode_datagrams(self, msg: Message, *, to: int, iteration: int = 0) -> list[bytes]:
        """The datagrams carrying ``msg`` to ``to``: one when it fits ``max_send_bytes`` (or cannot be
        fragmented: the handshake and the acks, which are small by the protocol), else its Fragments, which take
        consecutive sequence numbers. Raises ValueError as ``encode`` does, or for a message over
        ``MAX_FRAGMENTS`` fragments; nothing is sent (no sequence number used) then."""
        msg_type, key, session, iteration, body = self._prepare(msg, to, iteration)
        if session is None or type(msg) in UNFRAGMENTED or HEADER_SIZE + len(body) + TAG_SIZE <= self.max_send_bytes:
            return [self._whole(type(msg).__name__, msg_type, key, session, iteration, body)]
        pieces = split_body(msg_type, body, piece_bytes(self.max_send_bytes, HEADER_SIZE + TAG_SIZE))
        if session.next_seq + len(pieces) > U64:
            raise ValueError("sequence numbers exhausted")
        out = []
        for fragment in pieces:
            out.append(self._seal(MsgType.FRAGMENT, key, session, iteration,
                                  msgpack.packb(encode_body(fragment), use_bin_type=True)))
            session.next_seq += 1
        return out

    def _prepare(self, msg: Message, to: int, iteration: int) -> tuple[MsgType, bytes, _Session | None, int, bytes]:
        """Checks ``msg`` for ``to``: its type, the key, the session (None: handshake), header iteration and body."""
        msg_type = MSG_TYPE_OF.get(type(msg))
        if msg_type is None:
            raise TypeError(f"not a wire message: {type(msg).__name__}")
        link_key = self._link_key(to)
        if link_key is None:
            raise ValueError(f"endpoint {self.sender_id} has no link (key) to endpoint {to}")
        if type(msg) not in (DOWNLINK if self.is_coordinator else UPLINK):
            side = "the coordinator" if self.is_coordinator else "an agent"
            raise ValueError(f"{type(msg).__name__} is not sent by {side}")
        if type(msg) in ITERATION_IN_HEADER:
            if iteration not in (0, msg.iteration):  # type: ignore[union-attr]
                raise ValueError(f"iteration={iteration} contradicts {type(msg).__name__}.iteration")
            iteration = msg.iteration  # type: ignore[union-attr]
        if not 0 <= iteration < U32:
            raise ValueError(f"iteration = {iteration} is outside 0..{U32 - 1}")
        if getattr(msg, "area", self.sender_id) != self.sender_id:
            raise ValueError(f"Hello.area = {msg.area} differs from sender_id = {self.sender_id}")  # type: ignore[union-attr]
        if type(msg) in HANDSHAKE:
            key, session = link_key, None
        else:
            session = self._sessions.get(to)
            if session is None:
                raise ValueError(f"no session with endpoint {to} for {type(msg).__name__}")
            if session.next_seq >= U64:
                raise ValueError("sequence numbers exhausted")
            key = session.send_key
        return msg_type, key, session, iteration, msgpack.packb(encode_body(msg), use_bin_type=True)

    def _seal(self, msg_type: MsgType, key: bytes, session: _Session | None, iteration: int, body: bytes) -> bytes:
        """Header + body + tag, at the session's next sequence number (which the caller then advances)."""
        session_id, seq = (0, 0) if session is None else (session.keys.session_id, session.next_seq)
        signed = HEADER.pack(MAGIC, VERSION, msg_type, session_id, self.sender_id, seq, iteration) + body
        return signed + compute_tag(key, signed)

    # -------------------------------------------------------------------------------- decode

    def _drop(self, reason: str) -> None:
        self.drops[reason] += 1
        return None

    def _within_budget(self, sender: int, expected: object, addr: object, now: float | None) -> bool:
        """A datagram of ``sender`` from ``addr`` where ``expected`` was its address: free if they match, else
        charged to the budget of (source host, sender) (no budget, no address or no clock: always allowed).
        Only senders with a key get here, so one host holds at most one bucket per area."""
        if self._budget is None or now is None or addr is None or (expected is not None and addr == expected):
            return True
        return self._budget.take((source_host(addr), sender), now)

    def _session_of(self, sender: int, session_id: int) -> tuple[_Session | None, bool]:
        """The open (or, at an agent, pending) session with ``sender`` whose id this is; whether pending."""
        session = self._sessions.get(sender)
        if session is not None and session.keys.session_id == session_id:
            return session, False
        pending = self._pending.get(sender)
        if pending is not None and pending.keys.session_id == session_id:
            return pending, True
        return None, False

    def decode(self, data: bytes, now: float | None = None, addr: object = None) -> Received | None:
        """The checked message in ``data``, or None (reason counted in ``drops``). Never raises on input.

        ``now`` (the driver's clock) and ``addr`` (the datagram's source address) enable the per-source
        budget, if the codec has one (module docstring).
        """
        size = len(data)
        if size > self.max_datagram:
            return self._drop("oversize")
        if size < MIN_DATAGRAM:
            return self._drop("truncated")
        if type(data) is not bytes:
            data = bytes(data)
        magic, version, raw_type, session_id, sender, seq, iteration = HEADER.unpack_from(data)
        if magic != MAGIC:
            return self._drop("bad_version")
        if version != VERSION:
            return self._drop("old_version" if version in OLD_VERSIONS else "bad_version")
        msg_type = _MSG_TYPES.get(raw_type)  # (a dict, not the enum's constructor: a flood's cost is per datagram)
        if msg_type is None:
            return self._drop("bad_type")
        cls = MESSAGE_CLASSES[msg_type]
        if cls not in (DOWNLINK if sender == COORDINATOR_ID else UPLINK):  # e.g. a Broadcast from an agent
            return self._drop("bad_type")
        if size > MAX_DATAGRAM_OF.get(cls, size):  # e.g. a 65 kB ConfigAck: dropped unread
            return self._drop("oversize_ack")
        link_key = self._link_key(sender)
        if link_key is None:
            return self._drop("unknown_sender")
        session: _Session | None = None
        pending = False
        current = self._sessions.get(sender)
        if cls in HANDSHAKE:
            if session_id != 0:
                return self._drop("wrong_session")
            expected = current.addr if current is not None else self._peer_addr.get(sender)
            if not self._within_budget(sender, expected, addr, now):
                return self._drop("handshake_rate")
            key = link_key
        else:
            session, pending = self._session_of(sender, session_id)
            if session is None:
                return self._drop("wrong_session")
            if not self._within_budget(sender, session.addr, addr, now):
                return self._drop("address_rate")
            key = session.recv_key
        signed, tag = data[:-TAG_SIZE], data[-TAG_SIZE:]
        if not hmac.compare_digest(compute_tag(key, signed), tag):
            return self._drop("bad_tag")
        if session is not None:
            verdict = session.window.check(seq)
            if verdict is not None:
                return self._drop(verdict)
        message = self._decode_body(msg_type, signed[HEADER_SIZE:], iteration, sender)
        if message is None:
            return self._drop("malformed")
        if isinstance(message, Fragment) and not self._fragment_fits(message, sender, seq):
            return self._drop("bad_fragment")
        if session is not None:
            session.window.accept(seq)
            if addr is not None and session.addr is not None and addr != session.addr:
                session.addr = addr  # a valid datagram of the session: its peer moved
            if pending:  # the first datagram of the session being proven: it replaces the open one
                self._end(self._sessions.get(sender))
                self._sessions[sender] = self._pending.pop(sender)
            if isinstance(message, Fragment):
                return self._reassemble(session, now, (session_id, sender, seq, iteration, size), message, pending)
            pending, session.unreported_new = pending or session.unreported_new, False
        return Received(
            session_id=session_id, sender_id=sender, seq=seq, iteration=iteration, msg_type=msg_type, message=message,
            new_session=pending,
        )

    def _fragment_fits(self, fragment: Fragment, sender: int, seq: int) -> bool:
        """A fragment that can be a piece of a message ``sender`` may send: a session message type of its
        direction that travels in fragments, 1 <= count <= MAX_FRAGMENTS, index below count, some data, and a
        message id (``seq - index``) that is a sequence number."""
        inner = _MSG_TYPES.get(fragment.msg_type)
        if inner is None:
            return False
        cls = MESSAGE_CLASSES[inner]
        return (cls in (DOWNLINK if sender == COORDINATOR_ID else UPLINK) and cls not in UNFRAGMENTED
                and 1 <= fragment.count <= MAX_FRAGMENTS and fragment.index < fragment.count
                and len(fragment.data) > 0 and seq - fragment.index >= 1)

    def _reassemble(self, session: _Session, now: float | None, header: tuple[int, int, int, int, int],
                    fragment: Fragment, new_session: bool) -> Received | None:
        """A checked fragment (``header``: session id, sender, seq, iteration, datagram size) into its session's
        reassembly: the whole message on its last piece, else None."""
        session_id, sender, seq, iteration, size = header
        assembled = session.reassembly.add(now, seq, iteration, fragment, size)
        if assembled is None:
            session.unreported_new = session.unreported_new or new_session
            return None
        msg_type = _MSG_TYPES[assembled.msg_type]
        message = self._decode_body(msg_type, assembled.body, iteration, sender)
        if message is None:
            session.unreported_new = session.unreported_new or new_session
            return self._drop("malformed")
        new_session, session.unreported_new = new_session or session.unreported_new, False
        return Received(session_id=session_id, sender_id=sender, seq=assembled.message_id, iteration=iteration,
                        msg_type=msg_type, message=message, new_session=new_session,
                        datagram_sizes=assembled.datagram_sizes)

    @staticmethod
    def _decode_body(msg_type: MsgType, body: bytes, iteration: int, sender: int) -> Message | None:
        """The message in ``body``, or None when it does not parse or fit its schema."""
        try:
            obj: Any = msgpack.unpackb(body, raw=False, strict_map_key=True, use_list=True)
            message = decode_body(msg_type, obj, iteration=iteration)
        except Exception:  # untrusted bytes: every failure (msgpack, schema, numpy) means "malformed"
            return None
        if getattr(message, "area", sender) != sender:  # Hello.area must name the authenticated sender
            return None
        return message
