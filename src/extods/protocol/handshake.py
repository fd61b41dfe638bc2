"""The coordinator's side of the version 3 handshake, sans-IO: Challenges and Hello2 checks.

A Hello earns a Challenge and nothing else: the coordinator keeps no state for it (the cookie binds
the source address, the area and both nonces under a secret that only this process knows and that
changes every epoch), answers only Hellos at least ``HELLO_MIN_BYTES`` long with a Challenge that is
shorter, and answers only within the budgets below. A replayed or
spoofed Hello therefore gets at most its own size back, once per token. A Hello2 opens a session if
its cookie was issued by this process for this source address within the last one or two epochs,
and if no session was opened with its nonce_c before (a replayed Hello2 cannot bring back an old
session). Only then does the coordinator send larger datagrams (configuration chunks) to the address.

Version 3 budgets (docs/protocol.md section 7, "Budgets"), charged only for Hellos whose tag checked:
first per source host and area (``per_source_rate_per_s``), so that nobody's traffic spends another
host's; then, only for an *unproven* Hello, a budget shared by all areas (``unproven_rate_per_s``). A
Hello is *proven* when it echoes this process's freshness token of the current or the previous epoch
(``FreshTokens``: every Challenge carries the current one), or when its host and area completed a
handshake with this process before (the reserve). A Hello that echoes any other token (an earlier
coordinator process's, or one older than two epochs) is dropped unanswered (``stale_hello``): a
recording of it is useless against a later coordinator process and after two epochs.
"""

from __future__ import annotations

import collections
import hashlib
import hmac
import math
import secrets
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from extods.protocol.events import Action, Reply
from extods.wire.body import FRESH_BYTES
from extods.wire.codec import HELLO_MIN_BYTES, MAX_TRACKED_SOURCES, source_host
from extods.wire.messages import Challenge, Hello, Hello2
from extods.wire.session import COOKIE_EPOCH_S, CookieJar, make_nonce


@dataclass(frozen=True)
class HandshakeSettings:
    per_source_rate_per_s: float = 2.0  # Challenges per (source host, area) and second, sustained ...
    per_source_burst: float = 5.0  # ... and in a burst
    unproven_rate_per_s: float = 1000.0  # Challenges for unproven Hellos, all areas and hosts together ...
    unproven_burst: float = 1000.0  # ... and in a burst (a bound on CPU: about 50 us each)
    cookie_epoch_s: float = COOKIE_EPOCH_S
    fresh_epoch_s: float = 30.0  # a freshness token serves one epoch and is accepted in the next one too


class Bucket:
    """One token bucket: ``rate_per_s`` sustained, ``burst`` at most; ``take`` charges one token."""

    __slots__ = ("burst", "last", "rate_per_s", "tokens")

    def __init__(self, rate_per_s: float, burst: float) -> None:
        self.rate_per_s, self.burst = rate_per_s, burst
        self.tokens, self.last = burst, None

    def take(self, now: float) -> bool:
        if self.last is not None:
            self.tokens = min(self.burst, self.tokens + max(0.0, now - self.last) * self.rate_per_s)
        self.last = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


class FreshTokens:
    """This process's freshness tokens: HMAC(secret, epoch), 16 bytes, under a secret drawn per process.

    ``current`` goes into every Challenge; ``check`` takes the current and the previous epoch's, so a token
    lives one to two epochs and no token of another coordinator process (another secret) is ever taken.
    """

    def __init__(self, epoch_s: float, secret: bytes | None = None) -> None:
        if not epoch_s > 0:
            raise ValueError(f"freshness epoch must be positive, got {epoch_s}")
        self.epoch_s = epoch_s
        self._secret = secret if secret is not None else secrets.token_bytes(32)

    def _token(self, epoch: int) -> bytes:
        return hmac.digest(self._secret, struct.pack("!q", epoch), hashlib.sha256)[:FRESH_BYTES]

    def current(self, now: float) -> bytes:
        return self._token(math.floor(now / self.epoch_s))

    def check(self, now: float, token: bytes) -> bool:
        epoch = math.floor(now / self.epoch_s)
        return any(hmac.compare_digest(self._token(e), token) for e in (epoch, epoch - 1))


class CoordinatorHandshake:
    """Issues Challenges and accepts Hello2s; counts what it refuses in ``counters``."""

    def __init__(
        self,
        areas: Iterable[int],
        settings: HandshakeSettings | None = None,
        *,
        nonce_fn: Callable[[], bytes] = make_nonce,
        counters: collections.Counter[str] | None = None,
    ) -> None:
        self.settings = settings or HandshakeSettings()
        cfg = self.settings
        self.cookies = CookieJar(cfg.cookie_epoch_s)
        self.fresh = FreshTokens(cfg.fresh_epoch_s)
        self._nonce = nonce_fn
        self.area_ids = frozenset(areas)
        self._per_source: dict[tuple[object, int], Bucket] = {}  # (host, area) -> its bucket, least recent first
        self._unproven = Bucket(cfg.unproven_rate_per_s, cfg.unproven_burst)
        self._known: dict[tuple[object, int], None] = {}  # (host, area) pairs that opened a session: the reserve
        self._used: dict[bytes, float] = {}  # nonce_c of every session opened -> when it may be forgotten
        self.counters: collections.Counter[str] = collections.Counter() if counters is None else counters

    def _source_bucket(self, key: tuple[object, int]) -> Bucket:
        bucket = self._per_source.pop(key, None)
        if bucket is None:
            bucket = Bucket(self.settings.per_source_rate_per_s, self.settings.per_source_burst)
        self._per_source[key] = bucket  # most recent last
        if len(self._per_source) > MAX_TRACKED_SOURCES:
            del self._per_source[next(iter(self._per_source))]
        return bucket

    def _allowed(self, now: float, area: int, hello: Hello, addr: object) -> bool:
        """Whether this (authentic) Hello may have a Challenge: per-source budget first, then the shared one."""
        if hello.fresh and not self.fresh.check(now, hello.fresh):
            self.counters["stale_hello"] += 1  # another process's token, or an expired one: a recording
            return False
        key = (source_host(addr), area)
        if not self._source_bucket(key).take(now):
            self.counters["challenge_rate_limited"] += 1
            return False
        if hello.fresh or key in self._known:
            self.counters["challenges_proven"] += 1
            return True
        if not self._unproven.take(now):
            self.counters["unproven_rate_limited"] += 1
            return False
        return True

    def challenge(self, now: float, area: int, hello: Hello, *, addr: object, size: int) -> list[Action]:
        """The answer to a Hello of ``size`` bytes from ``addr``: one Challenge, or nothing."""
        if size < HELLO_MIN_BYTES:
            self.counters["short_hello"] += 1
            return []
        if not self._allowed(now, area, hello, addr):
            return []
        nonce_c = self._nonce()
        cookie = self.cookies.issue(now, addr, area, hello.nonce, nonce_c)
        self.counters["challenges"] += 1
        challenge = Challenge(nonce_a=hello.nonce, nonce_c=nonce_c, cookie=cookie, fresh=self.fresh.current(now))
        return [Reply(area, addr, challenge)]

    def accept(self, now: float, area: int, hello2: Hello2, *, addr: object, current_nonce_c: bytes | None) -> str:
        """``"new"`` (open the session), ``"current"`` (a repeat of the open session's) or ``"refused"``."""
        if current_nonce_c is not None and hello2.nonce_c == current_nonce_c:
            return "current"
        if not self.cookies.check(now, addr, area, hello2.nonce_a, hello2.nonce_c, hello2.cookie):
            self.counters["bad_cookie"] += 1
            return "refused"
        for nonce, until in list(self._used.items()):
            if until < now:
                del self._used[nonce]
        if hello2.nonce_c in self._used:
            self.counters["replayed_hello2"] += 1
            return "refused"
        self._used[hello2.nonce_c] = now + 2 * self.settings.cookie_epoch_s  # its cookie is dead by then
        key = (source_host(addr), area)
        self._known[key] = None  # this host proved it holds the area's key: its later Hellos skip the shared budget
        if len(self._known) > MAX_TRACKED_SOURCES:
            del self._known[next(iter(self._known))]
        return "new"
