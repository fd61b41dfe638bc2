"""The wire format: message types, datagram codec (header, msgpack body, HMAC tag, replay window),
session handshake keys, config chunking and link keys. The format itself is specified in docs/protocol.md."""

from extods.wire.body import MsgType
from extods.wire.chunks import (
    ChunkAssembler,
    PayloadError,
    pack_payload,
    split_payload,
    unpack_payload,
)
from extods.wire.codec import COORDINATOR_ID, DROP_REASONS, HELLO_MIN_BYTES, Codec, Received, ReplayWindow, padded_hello
from extods.wire.keys import KeyFileError, load_key, make_key, save_key
from extods.wire.messages import (
    Broadcast,
    Challenge,
    ClockProbe,
    ClockReply,
    ConfigAck,
    ConfigChunk,
    FinalSetpoints,
    Hello,
    Hello2,
    LocalUpdate,
    Message,
    SetpointsAck,
    Shutdown,
)
from extods.wire.session import CookieJar, SessionKeys, derive_session, hkdf_sha256, make_nonce

__all__ = [
    "COORDINATOR_ID",
    "DROP_REASONS",
    "HELLO_MIN_BYTES",
    "Broadcast",
    "Challenge",
    "ChunkAssembler",
    "ClockProbe",
    "ClockReply",
    "Codec",
    "ConfigAck",
    "ConfigChunk",
    "CookieJar",
    "FinalSetpoints",
    "Hello",
    "Hello2",
    "KeyFileError",
    "LocalUpdate",
    "Message",
    "MsgType",
    "PayloadError",
    "Received",
    "ReplayWindow",
    "SessionKeys",
    "SetpointsAck",
    "Shutdown",
    "derive_session",
    "hkdf_sha256",
    "load_key",
    "make_key",
    "make_nonce",
    "pack_payload",
    "padded_hello",
    "save_key",
    "split_payload",
    "unpack_payload",
]
