"""Datagram codec: fixed header + msgpack body + truncated HMAC-SHA256 tag, with replay protection.

One ``Codec`` per endpoint. ``encode`` builds a datagram for one link; ``decode`` checks an incoming
datagram cheapest-first (size, sender, tag, header, replay window, body) and returns ``None`` for
anything it drops, counting the reason in ``drops``. A dropped datagram changes nothing else, so junk
cannot disturb the replay windows or the session. The layout is specified in docs/protocol.md.
"""

from __future__ import annotations

import hmac
import struct
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import msgpack

from extods.wire.body import (
    DOWNLINK,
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
from extods.wire.keys import MIN_KEY_BYTES
from extods.wire.messages import Message

MAGIC = b"XD"
VERSION = 1
HEADER = struct.Struct("!2sBBQHQI")  # magic, version, msg_type, session_id, sender_id, seq, iteration
HEADER_SIZE = HEADER.size  # 26
SENDER_OFFSET = 12  # magic(2) + version(1) + msg_type(1) + session_id(8)
SENDER = struct.Struct("!H")
TAG_SIZE = 16
MIN_DATAGRAM = HEADER_SIZE + 1 + TAG_SIZE  # a body is at least one msgpack byte
COORDINATOR_ID = 0
DEFAULT_MAX_DATAGRAM = 65507  # largest UDP payload over IPv4
DEFAULT_REPLAY_WINDOW = 1024

DROP_REASONS: tuple[str, ...] = (
    "oversize",
    "truncated",
    "unknown_sender",
    "bad_tag",
    "bad_version",
    "bad_type",
    "wrong_session",
    "duplicate",
    "stale",
    "malformed",
)


def compute_tag(key: bytes, signed: bytes) -> bytes:
    """The datagram tag: HMAC-SHA256(key, everything before the tag), first 16 bytes."""
    return hmac.digest(key, signed, "sha256")[:TAG_SIZE]


@dataclass(frozen=True)
class Received:
    """A datagram that passed every check: its header fields and its message."""

    session_id: int
    sender_id: int
    seq: int
    iteration: int
    msg_type: MsgType
    message: Message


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


class Codec:
    """Encoder/decoder for one endpoint (the coordinator, id 0, or the agent of one area).

    ``keys`` maps agent ids to link keys: the coordinator holds every agent's key, an agent only its
    own. A datagram between the coordinator and agent N is tagged with key N in both directions.
    """

    def __init__(
        self,
        *,
        sender_id: int,
        keys: Mapping[int, bytes],
        session_id: int,
        max_datagram: int = DEFAULT_MAX_DATAGRAM,
        accept_any_session: frozenset[type] = frozenset(),
        initial_seq: int | None = None,
        replay_window: int = DEFAULT_REPLAY_WINDOW,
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
        unknown = set(accept_any_session) - set(MSG_TYPE_OF)
        if unknown:
            raise ValueError(f"accept_any_session holds non-message types: {sorted(t.__name__ for t in unknown)}")
        self.sender_id = sender_id
        self._keys = dict(keys)
        self.session_id = session_id
        self.max_datagram = max_datagram
        self.accept_any_session = frozenset(accept_any_session)
        # The default first sequence number is the wall clock in microseconds. A sender sends far
        # fewer than one datagram per microsecond, so its counter always stays below the current
        # clock reading; after a restart it therefore starts above every number it used before, and
        # peers (whose replay windows survive the restart) do not drop its new datagrams as stale or
        # duplicate. No state on disk is needed for that.
        self._next_seq = time.time_ns() // 1000 if initial_seq is None else initial_seq
        if not 0 <= self._next_seq < U64:
            raise ValueError(f"initial_seq = {self._next_seq} is outside the u64 range")
        self._replay_size = replay_window
        ReplayWindow(replay_window)  # validate the size now rather than at the first datagram
        self._windows: dict[int, ReplayWindow] = {}
        self.drops: Counter[str] = Counter()

    # -------------------------------------------------------------------------------- state

    @property
    def session_id(self) -> int:
        """The session this endpoint sends in and expects (an agent adopts a new one with a new config)."""
        return self._session_id

    @session_id.setter
    def session_id(self, value: int) -> None:
        if not 0 <= value < U64:
            raise ValueError(f"session_id = {value} is outside the u64 range")
        self._session_id = value

    @property
    def next_seq(self) -> int:
        """The sequence number the next encoded datagram will carry."""
        return self._next_seq

    def _link_key(self, peer: int) -> bytes | None:
        """The key of the link to ``peer``, or None if this endpoint has no link to it."""
        if self.sender_id == COORDINATOR_ID:
            return self._keys.get(peer) if peer != COORDINATOR_ID else None
        return self._keys.get(self.sender_id) if peer == COORDINATOR_ID else None

    # -------------------------------------------------------------------------------- encode

    def encode(self, msg: Message, *, to: int, iteration: int = 0) -> bytes:
        """The datagram carrying ``msg`` to endpoint ``to``; uses the next sequence number.

        The header's iteration is ``msg.iteration`` for Broadcast/LocalUpdate, else ``iteration``.
        Raises ValueError for a message out of range, no link to ``to``, or a datagram over the limit.
        """
        msg_type = MSG_TYPE_OF.get(type(msg))
        if msg_type is None:
            raise TypeError(f"not a wire message: {type(msg).__name__}")
        key = self._link_key(to)
        if key is None:
            raise ValueError(f"endpoint {self.sender_id} has no link (key) to endpoint {to}")
        if type(msg) not in (DOWNLINK if self.sender_id == COORDINATOR_ID else UPLINK):
            side = "the coordinator" if self.sender_id == COORDINATOR_ID else "an agent"
            raise ValueError(f"{type(msg).__name__} is not sent by {side}")
        if type(msg) in ITERATION_IN_HEADER:
            if iteration not in (0, msg.iteration):  # type: ignore[union-attr]
                raise ValueError(f"iteration={iteration} contradicts {type(msg).__name__}.iteration")
            iteration = msg.iteration  # type: ignore[union-attr]
        if not 0 <= iteration < U32:
            raise ValueError(f"iteration = {iteration} is outside 0..{U32 - 1}")
        if getattr(msg, "area", self.sender_id) != self.sender_id:
            raise ValueError(f"Hello.area = {msg.area} differs from sender_id = {self.sender_id}")  # type: ignore[union-attr]
        if self._next_seq >= U64:
            raise ValueError("sequence numbers exhausted")
        body = msgpack.packb(encode_body(msg), use_bin_type=True)
        header = HEADER.pack(MAGIC, VERSION, msg_type, self._session_id, self.sender_id, self._next_seq, iteration)
        signed = header + body
        datagram = signed + compute_tag(key, signed)
        if len(datagram) > self.max_datagram:
            raise ValueError(
                f"{type(msg).__name__} needs {len(datagram)} bytes, over the {self.max_datagram}-byte limit"
            )
        self._next_seq += 1
        return datagram

    # -------------------------------------------------------------------------------- decode

    def _drop(self, reason: str) -> None:
        self.drops[reason] += 1
        return None

    def decode(self, data: bytes) -> Received | None:
        """The checked message in ``data``, or None (reason counted in ``drops``). Never raises on input."""
        size = len(data)
        if size > self.max_datagram:
            return self._drop("oversize")
        if size < MIN_DATAGRAM:
            return self._drop("truncated")
        data = bytes(data)
        (sender,) = SENDER.unpack_from(data, SENDER_OFFSET)
        key = self._link_key(sender)
        if key is None:
            return self._drop("unknown_sender")
        signed, tag = data[:-TAG_SIZE], data[-TAG_SIZE:]
        if not hmac.compare_digest(compute_tag(key, signed), tag):
            return self._drop("bad_tag")
        magic, version, raw_type, session_id, _, seq, iteration = HEADER.unpack_from(data)
        if magic != MAGIC or version != VERSION:
            return self._drop("bad_version")
        try:
            msg_type = MsgType(raw_type)
        except ValueError:
            return self._drop("bad_type")
        cls = MESSAGE_CLASSES[msg_type]
        if cls not in (DOWNLINK if sender == COORDINATOR_ID else UPLINK):  # e.g. a Broadcast from an agent
            return self._drop("bad_type")
        if session_id != self._session_id and cls not in self.accept_any_session:
            return self._drop("wrong_session")
        window = self._windows.get(sender)
        if window is not None:
            verdict = window.check(seq)
            if verdict is not None:
                return self._drop(verdict)
        message = self._decode_body(msg_type, signed[HEADER_SIZE:], iteration, sender)
        if message is None:
            return self._drop("malformed")
        if window is None:
            window = self._windows[sender] = ReplayWindow(self._replay_size)
        window.accept(seq)
        return Received(
            session_id=session_id, sender_id=sender, seq=seq, iteration=iteration, msg_type=msg_type, message=message
        )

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
