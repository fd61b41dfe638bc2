"""The area configuration on the wire: payload packing, splitting into chunks, reassembly.

The coordinator packs the configuration (a dict built by the protocol layer) with ``pack_payload``,
splits it with ``split_payload`` into ConfigChunk messages that each fit one datagram, and resends
the chunks the agent's ConfigAck does not list. The agent feeds every chunk to a ``ChunkAssembler``,
acks ``received()`` and gets the payload back when the last missing chunk arrives.
"""

from __future__ import annotations

import collections
import math
from typing import Any

import msgpack
import numpy as np

from extods.errors import ExtodsError
from extods.wire.body import MAX_SELECTIVE_ACKS, U32, U64
from extods.wire.messages import ConfigChunk

DEFAULT_CHUNK_SIZE = 1100  # bytes of payload per chunk: a chunk datagram stays near 1.2 kB
MAX_CONFIG_CHUNKS = 4096  # an agent refuses a configuration announced with more chunks ...
MAX_CONFIG_BYTES = 4 * 1024 * 1024  # ... or holding more bytes (the default case's largest is ~25 kB)
NDARRAY_EXT = 1  # msgpack extension type code of a numpy array in a config payload
_ARRAY_KINDS = frozenset("biufc")  # bool, signed, unsigned, float, complex


class PayloadError(ExtodsError, ValueError):
    """A config payload that cannot be packed or unpacked; the message says which part and why."""


# ---------------------------------------------------------------------------------- payload


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _ARRAY_KINDS:
            raise PayloadError(f"cannot ship a numpy array of dtype {obj.dtype} (numbers and bools only)")
        dtype = obj.dtype.newbyteorder("<") if obj.dtype.itemsize > 1 else obj.dtype
        data = np.ascontiguousarray(obj, dtype=dtype).tobytes()
        inner = msgpack.packb([dtype.str, list(obj.shape), data], use_bin_type=True)
        return msgpack.ExtType(NDARRAY_EXT, inner)
    if isinstance(obj, np.generic):  # numpy scalars: int64, bool_, float32, ...
        return obj.item()
    raise PayloadError(f"cannot ship a {type(obj).__name__} in a config payload")


def pack_payload(obj: object) -> bytes:
    """msgpack of ``obj``: nested dicts/lists/tuples of str, int, float, bool, None, bytes, ndarrays.

    numpy arrays become msgpack extension type 1 holding ``[dtype, shape, data]`` (see
    docs/protocol.md); tuples come back as lists.
    """
    try:
        return msgpack.packb(obj, use_bin_type=True, default=_pack_default)
    except PayloadError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise PayloadError(f"cannot pack config payload: {exc}") from None


def _unpack_ext(code: int, data: bytes) -> Any:
    if code != NDARRAY_EXT:
        raise PayloadError(f"unknown msgpack extension type {code}")
    fields = msgpack.unpackb(data, raw=False)
    if type(fields) is not list or len(fields) != 3:
        raise PayloadError("array extension must hold [dtype, shape, data]")
    dtype_str, shape, raw = fields
    if type(dtype_str) is not str or type(shape) is not list or type(raw) is not bytes:
        raise PayloadError("array extension must hold [str dtype, array shape, bin data]")
    try:
        dtype = np.dtype(dtype_str)
    except TypeError:
        raise PayloadError(f"unknown array dtype {dtype_str!r}") from None
    if dtype.kind not in _ARRAY_KINDS or dtype.byteorder == ">":
        raise PayloadError(f"array dtype {dtype_str!r} is not a little-endian number type")
    if not all(type(n) is int and n >= 0 for n in shape):
        raise PayloadError(f"bad array shape {shape!r}")
    if math.prod(shape) * dtype.itemsize != len(raw):
        raise PayloadError(f"array of shape {shape} and dtype {dtype_str} does not fit {len(raw)} bytes")
    return np.frombuffer(raw, dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="))


def unpack_payload(data: bytes) -> object:
    """The object packed by ``pack_payload`` (arrays as writable numpy arrays); PayloadError if bad."""
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=False, ext_hook=_unpack_ext)
    except PayloadError:
        raise
    except Exception as exc:  # msgpack raises assorted ValueError/TypeError subclasses on bad input
        raise PayloadError(f"config payload does not unpack: {exc}") from None


# ---------------------------------------------------------------------------------- chunks


def split_payload(payload: bytes, *, config_id: int, chunk_size: int = DEFAULT_CHUNK_SIZE) -> list[ConfigChunk]:
    """``payload`` cut into ConfigChunks of at most ``chunk_size`` bytes (one chunk if it is empty)."""
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    if not 0 <= config_id < U64:
        raise ValueError(f"config_id = {config_id} is outside the u64 range")
    count = max(1, math.ceil(len(payload) / chunk_size))
    if count >= U32:
        raise ValueError(f"payload of {len(payload)} bytes needs {count} chunks, too many")
    return [
        ConfigChunk(
            config_id=config_id, index=i, count=count, data=bytes(payload[i * chunk_size : (i + 1) * chunk_size])
        )
        for i in range(count)
    ]


class ChunkAssembler:
    """Collects the chunks of one configuration in any order, ignoring duplicates.

    Bound to the ``config_id`` of its first chunk (or the one given); a chunk of another
    configuration, a count that differs from the first chunk's, or different data under an index
    already held raise ValueError: the caller decides whether that means a new configuration.
    """

    def __init__(self, config_id: int | None = None, *, max_chunks: int = MAX_CONFIG_CHUNKS,
                 max_bytes: int = MAX_CONFIG_BYTES) -> None:
        self.config_id = config_id
        self.max_chunks = max_chunks
        self.max_bytes = max_bytes
        self._bytes = 0
        self.count: int | None = None
        self._chunks: dict[int, bytes] = {}
        self._below = 0  # every index below this is held
        self._above: set[int] = set()  # held indices above _below
        self._recent: collections.deque[int] = collections.deque(maxlen=MAX_SELECTIVE_ACKS)  # last arrivals
        self.payload: bytes | None = None  # set once complete

    @property
    def complete(self) -> bool:
        """Whether every chunk has arrived."""
        return self.payload is not None

    @property
    def held_bytes(self) -> int:
        """Bytes of chunk data held so far."""
        return self._bytes

    def received(self) -> tuple[int, ...]:
        """The indices held so far, ascending."""
        return tuple(sorted(self._chunks))

    def ack_state(self, limit: int = MAX_SELECTIVE_ACKS) -> tuple[int, tuple[int, ...]]:
        """What a version 3 ack reports: ``below`` (every index under it is held) and, ascending, at most
        ``limit`` of the held indices above it: all of them when they fit, else the most recent arrivals
        (so that every chunk is listed by the acks of the next ``limit`` arrivals: one lost ack costs no
        resend)."""
        if len(self._above) <= limit:
            return self._below, tuple(sorted(self._above))
        return self._below, tuple(sorted({i for i in self._recent if i > self._below})[:limit])

    def add(self, chunk: ConfigChunk) -> bytes | None:
        """Store ``chunk``; the whole payload on the chunk that completes it, else None."""
        if self.config_id is None:
            self.config_id = chunk.config_id
        elif chunk.config_id != self.config_id:
            raise ValueError(f"chunk of config {chunk.config_id} given to the assembler of config {self.config_id}")
        if self.count is None:
            if chunk.count < 1:
                raise ValueError(f"config {self.config_id}: chunk count {chunk.count} must be positive")
            if chunk.count > self.max_chunks:
                raise ValueError(f"config {self.config_id}: chunk count {chunk.count} is over the limit "
                                 f"{self.max_chunks}")
            self.count = chunk.count
        elif chunk.count != self.count:
            raise ValueError(f"config {self.config_id}: chunk says count {chunk.count}, earlier chunks {self.count}")
        if not 0 <= chunk.index < self.count:
            raise ValueError(f"config {self.config_id}: chunk index {chunk.index} outside 0..{self.count - 1}")
        held = self._chunks.get(chunk.index)
        if held is not None:
            if held != chunk.data:
                raise ValueError(f"config {self.config_id}: chunk {chunk.index} arrived with different data")
            return None
        if self._bytes + len(chunk.data) > self.max_bytes:
            raise ValueError(f"config {self.config_id}: more than {self.max_bytes} bytes of configuration")
        self._chunks[chunk.index] = bytes(chunk.data)
        self._bytes += len(chunk.data)
        if chunk.index == self._below:
            self._below += 1
            while self._below in self._above:
                self._above.discard(self._below)
                self._below += 1
        else:
            self._above.add(chunk.index)
        self._recent.append(chunk.index)
        if len(self._chunks) == self.count:
            self.payload = b"".join(self._chunks[i] for i in range(self.count))
            return self.payload
        return None
