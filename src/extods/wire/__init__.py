"""The wire format: message types, datagram codec (header, msgpack body, HMAC tag, replay window),
config chunking and link keys. The format itself is specified in docs/protocol.md."""

from extods.wire.body import MsgType
from extods.wire.chunks import (
    ChunkAssembler,
    PayloadError,
    pack_payload,
    split_payload,
    unpack_payload,
)
from extods.wire.codec import COORDINATOR_ID, DROP_REASONS, Codec, Received, ReplayWindow
from extods.wire.keys import KeyFileError, load_key, make_key, make_session_id, save_key
from extods.wire.messages import (
    Broadcast,
    ClockProbe,
    ClockReply,
    ConfigAck,
    ConfigChunk,
    FinalSetpoints,
    Hello,
    LocalUpdate,
    Message,
    SetpointsAck,
    Shutdown,
)

__all__ = [
    "COORDINATOR_ID",
    "DROP_REASONS",
    "Broadcast",
    "ChunkAssembler",
    "ClockProbe",
    "ClockReply",
    "Codec",
    "ConfigAck",
    "ConfigChunk",
    "FinalSetpoints",
    "Hello",
    "KeyFileError",
    "LocalUpdate",
    "Message",
    "MsgType",
    "PayloadError",
    "Received",
    "ReplayWindow",
    "SetpointsAck",
    "Shutdown",
    "load_key",
    "make_key",
    "make_session_id",
    "pack_payload",
    "save_key",
    "split_payload",
    "unpack_payload",
]
