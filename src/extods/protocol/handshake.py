"""The coordinator's side of the version 2 handshake, sans-IO: Challenges and Hello2 checks.

A Hello earns a Challenge and nothing else: the coordinator keeps no state for it (the cookie binds
the source address, the area and both nonces under a secret that only this process knows and that
changes every epoch), answers only Hellos at least ``HELLO_MIN_BYTES`` long with a Challenge that is
shorter, and answers at most ``challenge_rate_per_s`` Hellos per area and second. A replayed or
spoofed Hello therefore gets at most its own size back, once per token. A Hello2 opens a session if
its cookie was issued by this process for this source address within the last one or two epochs,
and if no session was opened with its nonce_c before (a replayed Hello2 cannot bring back an old
session). Only then does the coordinator send larger datagrams (configuration chunks) to the address.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from extods.protocol.events import Action, Reply
from extods.wire.codec import HELLO_MIN_BYTES
from extods.wire.messages import Challenge, Hello, Hello2
from extods.wire.session import COOKIE_EPOCH_S, CookieJar, make_nonce


@dataclass(frozen=True)
class HandshakeSettings:
    challenge_rate_per_s: float = 10.0  # Challenges per area and second, sustained ...
    challenge_burst: float = 10.0  # ... and in a burst
    cookie_epoch_s: float = COOKIE_EPOCH_S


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
        self.cookies = CookieJar(self.settings.cookie_epoch_s)
        self._nonce = nonce_fn
        self._tokens: dict[int, tuple[float, float | None]] = {a: (self.settings.challenge_burst, None) for a in areas}
        self._used: dict[bytes, float] = {}  # nonce_c of every session opened -> when it may be forgotten
        self.counters: collections.Counter[str] = collections.Counter() if counters is None else counters

    def _take_token(self, now: float, area: int) -> bool:
        cfg = self.settings
        tokens, last = self._tokens.get(area, (cfg.challenge_burst, None))
        if last is not None:
            tokens = min(cfg.challenge_burst, tokens + (now - last) * cfg.challenge_rate_per_s)
        if tokens < 1.0:
            self._tokens[area] = (tokens, now)
            return False
        self._tokens[area] = (tokens - 1.0, now)
        return True

    def challenge(self, now: float, area: int, hello: Hello, *, addr: object, size: int) -> list[Action]:
        """The answer to a Hello of ``size`` bytes from ``addr``: one Challenge, or nothing."""
        if size < HELLO_MIN_BYTES:
            self.counters["short_hello"] += 1
            return []
        if not self._take_token(now, area):
            self.counters["challenge_rate_limited"] += 1
            return []
        nonce_c = self._nonce()
        cookie = self.cookies.issue(now, addr, area, hello.nonce, nonce_c)
        self.counters["challenges"] += 1
        return [Reply(area, addr, Challenge(nonce_a=hello.nonce, nonce_c=nonce_c, cookie=cookie))]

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
        return "new"
