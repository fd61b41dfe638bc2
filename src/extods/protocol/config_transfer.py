"""Configuration transfer, the coordinator's first component: sessions, chunks, resends, readiness.

A valid new Hello2 (``CoordinatorHandshake`` decides) opens a session for the area; its configuration
payload then goes out in acked chunks (at most ``chunk_window`` in flight, unacked ones resent every
``chunk_retransmit_s``). Once every chunk is acked the agent builds its problem and solves it once; a
``ConfigAck`` with ``ready`` makes the area configured. While all chunks are acked and the agent is not
ready, the last chunk is resent every ``ready_prompt_s`` as a prompt (its ready ack may have been lost).
A repeated Hello/Hello2 of the open session is a nudge (resend now, at most once per gap) while
configuring and a keepalive after. Acks are cumulative (``ChunkSender``): a transfer costs O(chunks).
"""

from __future__ import annotations

import collections
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from extods.protocol.chunk_sender import ChunkSender
from extods.protocol.events import Action, Send
from extods.protocol.settings import CoordinatorSettings
from extods.wire.chunks import split_payload
from extods.wire.messages import ConfigAck, ConfigChunk, Hello2


@dataclass
class AreaTransfer:
    """One area's session and configuration state."""

    area: int
    payload: bytes
    config_id: int = 0
    sender: ChunkSender[ConfigChunk] = field(default_factory=lambda: ChunkSender([]))
    registered: bool = False  # a session is open
    configured: bool = False  # every chunk acked and the agent ready (built and solved once)
    nonce: bytes | None = None  # the open session's handshake nonces
    nonce_c: bytes | None = None
    last_chunk_send: float = -np.inf


class ConfigTransfer:
    """Sessions and configuration chunks of every area; configuration ids count up from ``config_id_base``."""

    def __init__(self, payloads: Mapping[int, bytes], settings: CoordinatorSettings, *,
                 counters: collections.Counter[str], config_id_base: int = 1) -> None:
        self.settings = settings
        self.counters = counters
        self.areas: dict[int, AreaTransfer] = {a: AreaTransfer(area=a, payload=p) for a, p in payloads.items()}
        self._config_id_next = config_id_base

    def configured(self, area: int) -> bool:
        return self.areas[area].configured

    def missing(self) -> list[int]:
        """The areas not configured (yet), sorted."""
        return sorted(a for a, s in self.areas.items() if not s.configured)

    def is_open_hello(self, area: int, nonce: bytes) -> bool:
        """A Hello carrying the open session's nonce (a keepalive, or while configuring a nudge)."""
        s = self.areas[area]
        return s.registered and s.nonce == nonce

    def open_nonce_c(self, area: int) -> bytes | None:
        s = self.areas[area]
        return s.nonce_c if s.registered else None

    def open_session(self, now: float, area: int, msg: Hello2) -> list[Action]:
        """A new session of the area (first or re-registration): a fresh configuration id, chunks from 0."""
        s = self.areas[area]
        if s.registered:
            self.counters["reregistered"] += 1
        s.registered, s.configured, s.nonce, s.nonce_c = True, False, msg.nonce_a, msg.nonce_c
        s.config_id = self._config_id_next
        self._config_id_next += 1
        s.sender = ChunkSender(split_payload(s.payload, config_id=s.config_id))
        return self._send_chunks(now, s)

    def on_ack(self, now: float, area: int, msg: ConfigAck) -> tuple[list[Action], bool]:
        """The actions, and whether the area became configured with this ack."""
        s = self.areas[area]
        if msg.config_id != s.config_id or s.configured:
            return [], False
        s.sender.on_ack(msg.below, msg.selective)
        if not s.sender.complete:
            return self._send_chunks(now, s, fresh_only=True), False
        if not msg.ready:  # transferred; the agent confirms once its problem is built and solved once
            return [], False
        s.configured = True
        return [], True

    def nudge(self, now: float, area: int) -> list[Action]:
        """A repeated Hello/Hello2 of the open session while configuring: resend, at most once per gap."""
        s = self.areas[area]
        if s.configured or not s.sender.count or now < s.last_chunk_send + self._chunk_gap_s(s):
            self.counters["keepalive_hello" if s.configured else "nudge_rate_limited"] += 1
            return []
        return self._resend_chunks(now, s)

    def resend_due(self, now: float) -> list[Action]:
        """Every area's chunks (or ready prompt) whose gap has passed."""
        out: list[Action] = []
        for s in self.areas.values():
            if s.registered and not s.configured and s.sender.count and now >= s.last_chunk_send + self._chunk_gap_s(s):
                out += self._resend_chunks(now, s)
        return out

    def due_times(self) -> list[float]:
        """When each configuring area's next resend is due."""
        return [s.last_chunk_send + self._chunk_gap_s(s) for s in self.areas.values()
                if s.registered and not s.configured and s.sender.count]

    # -- internals ---------------------------------------------------------------------------------
    def _send_chunks(self, now: float, s: AreaTransfer, *, fresh_only: bool = False) -> list[Action]:
        """Unacked chunks, at most ``chunk_window`` in flight (``fresh_only``: none sent before)."""
        s.last_chunk_send = now
        window = self.settings.chunk_window
        batch = s.sender.fresh(window) if fresh_only else s.sender.unacked(window)
        return [Send(s.area, c) for c in batch]

    def _chunk_gap_s(self, s: AreaTransfer) -> float:
        """How long after the last chunk send the next one is due (unacked chunks, or a ready prompt)."""
        if not s.sender.complete:
            return self.settings.chunk_retransmit_s
        return self.settings.ready_prompt_s

    def _resend_chunks(self, now: float, s: AreaTransfer) -> list[Action]:
        """Unacked chunks again, or (all acked, agent not ready) the last one as a prompt for its ready ack."""
        if not s.sender.complete:
            return self._send_chunks(now, s)
        s.last_chunk_send = now
        return [Send(s.area, s.sender.chunks[-1])]
