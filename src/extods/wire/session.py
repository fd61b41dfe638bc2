"""Protocol version 2 sessions: nonces, the stateless cookie, and the session keys (HKDF-SHA256).

A session starts from a fresh handshake (docs/protocol.md section 7)::

    agent -> coordinator   Hello(area, nonce_a, version, padding)     tagged with the link key
    coordinator -> agent   Challenge(nonce_a, nonce_c, cookie)        tagged with the link key, no state kept
    agent -> coordinator   Hello2(nonce_a, nonce_c, cookie)           tagged with the link key
    both                   okm = HKDF-SHA256(ikm=link key, salt=nonce_a || nonce_c,
                                             info="extods v2" || area (u16 BE), L=72)
                           uplink key = okm[0:32], downlink key = okm[32:64],
                           session_id = okm[64:72] as u64 BE (0 is replaced by 1)

Every later datagram of the session is tagged with the key of its direction and checked against a
replay window of that session only. A recording of an earlier session carries tags under keys that
no later session has (both nonces are fresh), so it is useless in both directions.

HKDF (RFC 5869) is written out here with the standard library's ``hmac``: it is two HMAC loops, the
project does not depend on ``cryptography`` (the agent install stays small), and the stdlib has no
HKDF. ``tests/test_wire.py`` checks it against the RFC's test vectors.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import secrets
import struct
from dataclasses import dataclass

NONCE_BYTES = 16
COOKIE_BYTES = 16
SESSION_KEY_BYTES = 32
INFO_PREFIX = b"extods v2"
OKM_BYTES = 2 * SESSION_KEY_BYTES + 8
COOKIE_EPOCH_S = 60.0  # a cookie secret serves one epoch and is accepted in the next one too


def hkdf_sha256(ikm: bytes, *, salt: bytes, info: bytes, length: int) -> bytes:
    """HKDF-SHA256 (RFC 5869): extract with ``salt``, expand with ``info`` to ``length`` bytes."""
    if not 0 < length <= 255 * 32:
        raise ValueError(f"HKDF-SHA256 output length {length} is outside 1..{255 * 32}")
    prk = hmac.digest(salt or bytes(32), ikm, hashlib.sha256)
    okm, block = b"", b""
    for counter in range(1, math.ceil(length / 32) + 1):
        block = hmac.digest(prk, block + info + bytes([counter]), hashlib.sha256)
        okm += block
    return okm[:length]


@dataclass(frozen=True)
class SessionKeys:
    """The traffic keys and id of one session between the coordinator and agent ``area``."""

    area: int
    session_id: int
    uplink_key: bytes  # agent -> coordinator
    downlink_key: bytes  # coordinator -> agent
    nonce_a: bytes
    nonce_c: bytes


def derive_session(link_key: bytes, area: int, nonce_a: bytes, nonce_c: bytes) -> SessionKeys:
    """The session of ``area`` whose handshake used ``nonce_a`` (agent) and ``nonce_c`` (coordinator)."""
    if len(nonce_a) != NONCE_BYTES or len(nonce_c) != NONCE_BYTES:
        raise ValueError(f"session nonces must be {NONCE_BYTES} bytes")
    okm = hkdf_sha256(link_key, salt=nonce_a + nonce_c, info=INFO_PREFIX + struct.pack("!H", area), length=OKM_BYTES)
    (session_id,) = struct.unpack("!Q", okm[64:72])
    return SessionKeys(
        area=area,
        session_id=session_id or 1,  # 0 marks handshake datagrams
        uplink_key=okm[0:32],
        downlink_key=okm[32:64],
        nonce_a=bytes(nonce_a),
        nonce_c=bytes(nonce_c),
    )


def make_nonce() -> bytes:
    """A fresh handshake nonce (16 bytes from the OS's CSPRNG)."""
    return secrets.token_bytes(NONCE_BYTES)


def _addr_bytes(addr: object) -> bytes:
    """A source address as bytes for the cookie (any stable text form will do: only this side reads it)."""
    return repr(addr).encode("utf-8", "replace")


class CookieJar:
    """The coordinator's stateless cookies: HMAC(secret, addr || area || nonce_a || nonce_c), 16 bytes.

    The secret is random per epoch of ``epoch_s`` seconds (drawn when first needed) and a cookie is
    accepted in its epoch and the next, so it lives 1-2 epochs; a restarted coordinator has new
    secrets, so no cookie it ever issued before is accepted. ``now`` is the driver's clock.
    """

    def __init__(self, epoch_s: float = COOKIE_EPOCH_S) -> None:
        if not epoch_s > 0:
            raise ValueError(f"cookie epoch must be positive, got {epoch_s}")
        self.epoch_s = epoch_s
        self._secrets: dict[int, bytes] = {}

    def _secret(self, epoch: int) -> bytes:
        secret = self._secrets.get(epoch)
        if secret is None:
            secret = self._secrets[epoch] = secrets.token_bytes(32)
            for old in [e for e in self._secrets if e < epoch - 1]:
                del self._secrets[old]
        return secret

    @staticmethod
    def _mac(secret: bytes, addr: object, area: int, nonce_a: bytes, nonce_c: bytes) -> bytes:
        data = _addr_bytes(addr) + struct.pack("!H", area) + nonce_a + nonce_c
        return hmac.digest(secret, data, hashlib.sha256)[:COOKIE_BYTES]

    def issue(self, now: float, addr: object, area: int, nonce_a: bytes, nonce_c: bytes) -> bytes:
        return self._mac(self._secret(math.floor(now / self.epoch_s)), addr, area, nonce_a, nonce_c)

    def check(self, now: float, addr: object, area: int, nonce_a: bytes, nonce_c: bytes, cookie: bytes) -> bool:
        epoch = math.floor(now / self.epoch_s)
        for e in (epoch, epoch - 1):
            secret = self._secrets.get(e)
            if secret is not None and hmac.compare_digest(self._mac(secret, addr, area, nonce_a, nonce_c), cookie):
                return True
        return False
