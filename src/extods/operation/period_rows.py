"""Every period's row of a day in bounded memory: ``--serve`` runs for months.

A ``PeriodRow`` as a dataclass with its strategies is about 1.6 KiB in Python objects; a day's summary
needs every row (medians, sums), so ``PeriodRows`` keeps them packed: the numbers in one ``array('d')``
(8 bytes each, about 40 per row), the few distinct strings (status, fallback, missing areas) interned,
the start time as Unix seconds when it converts back exactly. Only the newest rows (fewer than
``MEMORY_ROWS``) stay in memory; older ones move, packed the same way, to an anonymous temporary file
(``tempfile.TemporaryFile``: gone when the process ends), so memory does not grow with the day and no row
is lost (a spill that fails keeps the rows in memory). Reading a row builds the ``PeriodRow`` again,
without its ``strategies``: the strategies' day is added up as it goes (``extods.operation.metrics.DayTotals``)
and their per-period values are in periods.csv and strategies.csv, so a row keeps none of them.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
import threading
from array import array
from collections.abc import Iterator, Sequence
from datetime import UTC, datetime
from typing import Any, overload

MEMORY_ROWS = 64  # rows kept in memory before they move to the spill file (0.2 KiB each)
_TEXT = ("t_start", "fallback_used", "status", "missing_areas")


@dataclasses.dataclass(frozen=True)
class _Layout:
    """Where each field of a ``PeriodRow`` sits in a packed row (built once, from the dataclasses)."""

    row_cls: Any
    strategy_cls: Any
    numbers: tuple[str, ...]
    ints: frozenset[str]

    @property
    def stride(self) -> int:
        return len(self.numbers) + len(_TEXT)

    @classmethod
    def of(cls, row_cls: Any, strategy_cls: Any) -> _Layout:
        fields = dataclasses.fields(row_cls)
        numbers = tuple(f.name for f in fields if f.name not in (*_TEXT, "strategies"))
        ints = frozenset(f.name for f in fields if f.type in ("int", int))
        return cls(row_cls, strategy_cls, numbers, ints)


def _unix(text: str) -> float | None:
    """Unix seconds of an ISO start time if they give the same text back, else None."""
    try:
        t = datetime.fromisoformat(text)
    except ValueError:
        return None
    x = (t if t.tzinfo is not None else t.replace(tzinfo=UTC)).timestamp()
    back = datetime.fromtimestamp(x, UTC)
    return x if (back if t.tzinfo is not None else back.replace(tzinfo=None)).isoformat() == text else None


class PeriodRows(Sequence[Any]):
    """An append-only sequence of ``PeriodRow`` stored packed (module docstring)."""

    def __init__(self, row_cls: Any, strategy_cls: Any, *, memory_rows: int = MEMORY_ROWS) -> None:
        """``row_cls``, ``strategy_cls``: ``PeriodRow`` and ``StrategyResult`` (``extods.operation.loop``);
        ``memory_rows``: how many of the newest rows stay in memory (0: none is spilled)."""
        self._layout = _Layout.of(row_cls, strategy_cls)
        self._stride = self._layout.stride
        self._memory_rows = memory_rows
        self._values = array("d")  # the rows from ``_spilled`` on (the newest), packed
        self._spilled = 0  # rows in the spill file (the oldest), at ``_stride`` doubles each
        self._spill_fd: int | None = None
        self._spill_file: Any = None  # the TemporaryFile that owns _spill_fd (closed when collected)
        self._lock = threading.Lock()  # a status page may read rows on another thread while one is added
        self._texts: list[str] = []
        self._text_id: dict[str, int] = {}
        self._odd_starts: dict[int, str] = {}  # row -> a start time that does not round-trip as Unix seconds

    def _intern(self, text: str) -> float:
        i = self._text_id.get(text)
        if i is None:
            i = self._text_id[text] = len(self._texts)
            self._texts.append(text)
        return float(i)

    def append(self, row: Any) -> None:
        """Add a ``PeriodRow`` (``extods.operation.loop``)."""
        lay = self._layout
        n = len(self)
        values = [float(getattr(row, name)) for name in lay.numbers]
        unix = _unix(row.t_start)
        if unix is None:
            self._odd_starts[n] = row.t_start
        values.append(math.nan if unix is None else unix)
        values += [self._intern(getattr(row, name)) for name in _TEXT[1:]]
        with self._lock:
            self._values.extend(values)
            if self._memory_rows and len(self._values) >= self._memory_rows * self._stride:
                self._spill()

    def _spill(self) -> None:
        """Move the rows held in memory to the end of the spill file (kept in memory if that fails)."""
        data = self._values.tobytes()
        offset = self._spilled * self._stride * self._values.itemsize
        try:
            if self._spill_fd is None:
                self._spill_file = tempfile.TemporaryFile(prefix="extods-periods-")  # noqa: SIM115
                self._spill_fd = self._spill_file.fileno()
            written = os.pwrite(self._spill_fd, data, offset)
        except OSError:
            return  # a full or unwritable temporary folder: the rows stay in memory, the next spill tries again
        if written != len(data):
            return  # a short write: the same (the next spill writes from the same offset)
        self._spilled += len(self._values) // self._stride
        self._values = array("d")

    def __len__(self) -> int:
        return self._spilled + len(self._values) // self._stride

    def _packed(self, i: int) -> array:
        """Row ``i``'s packed numbers, from memory or from the spill file."""
        size = self._stride * self._values.itemsize
        with self._lock:
            if i >= self._spilled:
                j = i - self._spilled
                return self._values[j * self._stride:(j + 1) * self._stride]
            assert self._spill_fd is not None
            data = os.pread(self._spill_fd, size, i * size)
        if len(data) != size:
            raise OSError(f"period rows: the spill file gave {len(data)} of {size} bytes of row {i}")
        v = array("d")
        v.frombytes(data)
        return v

    def _row(self, i: int) -> Any:
        lay = self._layout
        v = self._packed(i)
        kw: dict[str, Any] = {}
        for j, name in enumerate(lay.numbers):
            kw[name] = bool(v[j]) if name == "converged" else int(v[j]) if name in lay.ints else v[j]
        j = len(lay.numbers)
        start = self._odd_starts.get(i)
        kw["t_start"] = start if start is not None else \
            datetime.fromtimestamp(v[j], UTC).replace(tzinfo=None).isoformat()
        for k, name in enumerate(_TEXT[1:], start=1):
            kw[name] = self._texts[int(v[j + k])]
        return lay.row_cls(**kw, strategies={})

    @overload
    def __getitem__(self, i: int) -> Any: ...

    @overload
    def __getitem__(self, i: slice) -> list[Any]: ...

    def __getitem__(self, i: int | slice) -> Any:
        if isinstance(i, slice):
            return [self._row(j) for j in range(*i.indices(len(self)))]
        n = len(self)
        if not -n <= i < n:
            raise IndexError(i)
        return self._row(i % n)

    def __iter__(self) -> Iterator[Any]:
        return (self._row(i) for i in range(len(self)))
