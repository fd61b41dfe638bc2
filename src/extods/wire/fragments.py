"""Messages larger than one datagram: splitting a body into Fragments, and bounded reassembly.

A session message whose datagram would exceed the sender's limit (``DEFAULT_MAX_DATAGRAM_BYTES``, about
what any radio path carries unfragmented) travels as Fragment datagrams (docs/protocol.md section 18):
each one an ordinary session datagram (its own sequence number, replay window and HMAC tag) whose body
is ``[msg_type, index, count, data]``; the pieces of ``data`` in index order are the whole message's
msgpack body. A message's fragments take consecutive sequence numbers from index 0 on, so
``seq - index`` names the message (its *id*) without a field of its own, and a replayed fragment is
a replayed datagram (the window drops it).

``Reassembly`` holds one session's messages in reassembly: at most ``max_pending`` at a time (a new one
pushes the oldest out), each at most ``max_message_bytes`` and ``MAX_FRAGMENTS`` pieces, each dropped
``timeout_s`` after its first fragment if still incomplete. Every piece is stored with the configuration
transfer's ``ChunkAssembler`` (the same index/count/duplicate rules). Nothing half-assembled is ever
handed on: a lost fragment loses its message (counted ``incomplete_message``), never corrupts it.
"""

from __future__ import annotations

import collections
import math
from collections import Counter
from dataclasses import dataclass

from extods.wire.chunks import ChunkAssembler
from extods.wire.messages import ConfigChunk, Fragment

DEFAULT_MAX_DATAGRAM_BYTES = 1200  # the largest datagram sent whole: under IPv6's 1280-byte minimum MTU with headers
MIN_MAX_DATAGRAM_BYTES = 128  # the smallest limit a sender may set (a real path carries at least 548)
MAX_FRAGMENTS = 512  # pieces of one message (below the replay window, 1024: a message's seqs fit in it)
DEFAULT_MAX_MESSAGE_BYTES = 1024 * 1024  # the largest body a receiver reassembles
DEFAULT_MAX_PENDING = 4  # messages in reassembly per peer
DEFAULT_REASSEMBLY_TIMEOUT_S = 3.0  # an incomplete message is dropped this long after its first fragment
FRAGMENT_OVERHEAD = 12  # msgpack of [msg_type, index, count, bin header] beyond the piece, at most
RECENT_IDS = 64  # ids of finished (completed or dropped) messages remembered, to refuse their late fragments


def piece_bytes(max_datagram_bytes: int, envelope_bytes: int) -> int:
    """Bytes of body per fragment so that every Fragment datagram stays within ``max_datagram_bytes``
    (``envelope_bytes``: header plus tag)."""
    return max(1, max_datagram_bytes - envelope_bytes - FRAGMENT_OVERHEAD)


def split_body(msg_type: int, body: bytes, piece: int) -> list[Fragment]:
    """``body`` (a message's msgpack body) cut into Fragments of at most ``piece`` bytes each, in order.

    Raises ValueError for more than ``MAX_FRAGMENTS`` pieces."""
    count = max(1, math.ceil(len(body) / piece))
    if count > MAX_FRAGMENTS:
        raise ValueError(f"a body of {len(body)} bytes needs {count} fragments of {piece} bytes, "
                         f"over the limit of {MAX_FRAGMENTS}")
    return [Fragment(msg_type=msg_type, index=i, count=count, data=body[i * piece:(i + 1) * piece])
            for i in range(count)]


@dataclass
class _Partial:
    """One message in reassembly: when its first fragment came, its type, iteration and pieces."""

    first_s: float
    msg_type: int
    iteration: int
    pieces: ChunkAssembler
    datagram_sizes: list[int]


@dataclass(frozen=True)
class Assembled:
    """A message whose last fragment just arrived: its type, header iteration, id, whole body, and the sizes of
    the datagrams it came in (arrival order)."""

    msg_type: int
    iteration: int
    message_id: int
    body: bytes
    datagram_sizes: tuple[int, ...] = ()


class Reassembly:
    """The messages of one session (one direction) in reassembly; bounded in count, size and time.

    ``add`` takes a fragment that passed every datagram check and returns the whole message on its last
    fragment, else None; what it drops it counts in ``drops`` (the codec's counter): ``bad_fragment``,
    ``oversize_message``, ``late_fragment`` and, per message lost, ``incomplete_message``.
    """

    def __init__(self, drops: Counter[str], *, max_pending: int = DEFAULT_MAX_PENDING,
                 max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
                 timeout_s: float = DEFAULT_REASSEMBLY_TIMEOUT_S) -> None:
        if max_pending < 1 or max_message_bytes < 1 or not timeout_s > 0:
            raise ValueError("reassembly bounds must be positive")
        self.drops = drops
        self.max_pending = max_pending
        self.max_message_bytes = max_message_bytes
        self.timeout_s = timeout_s
        self._partial: collections.OrderedDict[int, _Partial] = collections.OrderedDict()  # oldest first
        self._finished: collections.deque[int] = collections.deque()  # the last RECENT_IDS finished ids, oldest first
        self._finished_set: set[int] = set()

    @property
    def pending(self) -> int:
        """Messages in reassembly now."""
        return len(self._partial)

    def held_bytes(self) -> int:
        """Bytes of pieces held now (the memory the bounds above limit)."""
        return sum(p.pieces.held_bytes for p in self._partial.values())

    def _finish(self, message_id: int) -> None:
        self._partial.pop(message_id, None)
        if message_id not in self._finished_set:
            self._finished.append(message_id)
            self._finished_set.add(message_id)
            if len(self._finished) > RECENT_IDS:
                self._finished_set.discard(self._finished.popleft())

    def _lose(self, message_id: int) -> None:
        self.drops["incomplete_message"] += 1
        self._finish(message_id)

    def expire(self, now: float | None) -> None:
        """Drop (and count) every message still incomplete ``timeout_s`` after its first fragment."""
        if now is None:
            return
        while self._partial:
            message_id, oldest = next(iter(self._partial.items()))
            if now - oldest.first_s <= self.timeout_s:
                break
            self._lose(message_id)

    def close(self) -> None:
        """The session ended: every message still in reassembly is lost (counted)."""
        for message_id in list(self._partial):
            self._lose(message_id)

    def add(self, now: float | None, seq: int, iteration: int, fragment: Fragment,
            datagram_bytes: int = 0) -> Assembled | None:
        """Store ``fragment`` (its datagram's ``seq``, header ``iteration`` and size); the message on its last piece."""
        self.expire(now)
        message_id = seq - fragment.index
        if message_id in self._finished_set:
            self.drops["late_fragment"] += 1
            return None
        partial = self._partial.get(message_id)
        if partial is None:
            if len(self._partial) >= self.max_pending:  # the oldest makes room: newer messages matter more
                self._lose(next(iter(self._partial)))
            partial = _Partial(first_s=now if now is not None else 0.0, msg_type=fragment.msg_type,
                               iteration=iteration, pieces=ChunkAssembler(
                                   message_id, max_chunks=MAX_FRAGMENTS, max_bytes=self.max_message_bytes),
                               datagram_sizes=[])
            self._partial[message_id] = partial
        elif (partial.msg_type, partial.iteration, partial.pieces.count) != (
                fragment.msg_type, iteration, fragment.count):
            self.drops["bad_fragment"] += 1  # the pieces of one message disagree: the message is lost
            self._finish(message_id)
            return None
        if partial.pieces.held_bytes + len(fragment.data) > self.max_message_bytes:
            self.drops["oversize_message"] += 1
            self._finish(message_id)
            return None
        try:
            body = partial.pieces.add(ConfigChunk(message_id, fragment.index, fragment.count, fragment.data))
        except ValueError:  # a count over MAX_FRAGMENTS (checked before, so a bug) or conflicting pieces
            self.drops["bad_fragment"] += 1
            self._finish(message_id)
            return None
        partial.datagram_sizes.append(datagram_bytes)
        if body is None:
            return None
        self._finish(message_id)
        return Assembled(msg_type=partial.msg_type, iteration=iteration, message_id=message_id, body=body,
                         datagram_sizes=tuple(partial.datagram_sizes))
