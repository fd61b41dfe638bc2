"""The sending side of one chunked transfer (a configuration or a period's data), linear in its size.

Protocol version 3 acks are cumulative (docs/protocol.md section 8): "every index below ``below``" plus a
bounded selective list of indices above it. ``ChunkSender`` keeps the acked set, a pointer to the
lowest index not acked and one to the next chunk never sent (chunks first go out in index order), so
an ack costs the length of its selective list plus what it newly covers, and choosing what to send
next costs the batch: a transfer of n chunks costs O(n) in all (version 2 rescanned every chunk on
every ack, O(n^2)).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Generic, TypeVar

ChunkT = TypeVar("ChunkT")


class ChunkSender(Generic[ChunkT]):
    """Which chunks of one transfer are acked, in flight, or never sent."""

    def __init__(self, chunks: Sequence[ChunkT]) -> None:
        self.chunks: list[ChunkT] = list(chunks)
        self._acked = bytearray(len(self.chunks))
        self._sent = bytearray(len(self.chunks))
        self.acked_count = 0
        self.below = 0  # every index below this is acked
        self._next_fresh = 0  # every index below this has been sent at least once
        self._in_flight = 0  # sent, not acked

    @property
    def count(self) -> int:
        return len(self.chunks)

    @property
    def complete(self) -> bool:
        """Every chunk acked."""
        return self.acked_count == len(self.chunks)

    def _mark(self, index: int) -> None:
        if not self._acked[index]:
            self._acked[index] = 1
            self.acked_count += 1
            if self._sent[index]:
                self._in_flight -= 1

    def on_ack(self, below: int, selective: Sequence[int]) -> None:
        """An ack: every index below ``below`` and those of ``selective`` are held (out-of-range ones ignored)."""
        n = len(self.chunks)
        for i in range(self.below, min(below, n)):
            self._mark(i)
        for i in selective:
            if 0 <= i < n:
                self._mark(i)
        while self.below < n and self._acked[self.below]:
            self.below += 1

    def _take(self, index: int) -> ChunkT:
        if not self._sent[index]:
            self._sent[index] = 1
            self._in_flight += 1
        return self.chunks[index]

    def fresh(self, window: int) -> list[ChunkT]:
        """Chunks never sent, so that at most ``window`` are in flight."""
        out: list[ChunkT] = []
        n = len(self.chunks)
        while self._next_fresh < n and self._in_flight < window:
            i = self._next_fresh
            self._next_fresh += 1
            if not self._acked[i]:
                out.append(self._take(i))
        return out

    def unacked(self, window: int) -> list[ChunkT]:
        """The first ``window`` chunks not acked (resends first, then never-sent ones), in index order."""
        out: list[ChunkT] = []
        i, n = self.below, len(self.chunks)
        while i < n and len(out) < window:
            if not self._acked[i]:
                out.append(self._take(i))
            i += 1
        self._next_fresh = max(self._next_fresh, i)
        return out
