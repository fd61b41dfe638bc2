"""What a driver does with the records its coordinator's ``RunRecorder`` emits, written once for both drivers.

The simulator drains after every event, the live runtime after every batch of actions; both hand
each iteration's record to the progress callback, add up Tcc and T(k) for the summary, and append
the rows to the trace files.
"""

from __future__ import annotations

from array import array
from collections.abc import Callable, Mapping

from extods.protocol.events import AreaIterationRecord, IterationRecord
from extods.protocol.recorder import RunRecorder
from extods.results.writer import TraceWriter

ProgressFn = Callable[[IterationRecord, Mapping[int, int]], None]  # the record, on-time updates per area so far


class RecordSink:
    """Drains a coordinator's records (``CoordinatorMachine.recorder``) and dispatches them (progress,
    totals, trace files).

    A trace write that fails with OSError is re-raised, unless ``on_write_error`` takes it (then the
    sink stops writing and keeps counting). ``keep_t_cc``: keep every iteration's Tcc in ``t_cc_s`` (a single
    run's summary takes their mean); a day does not (its files have them, iterations.csv), so that a
    ``--serve`` session that runs for months holds nothing per iteration.
    """

    def __init__(self, recorder: RunRecorder, *, writer: TraceWriter | None = None,
                 progress: ProgressFn | None = None,
                 on_write_error: Callable[[OSError], None] | None = None, keep_t_cc: bool = True) -> None:
        self.recorder = recorder
        self.writer = writer
        self.progress = progress
        self.on_write_error = on_write_error
        self.keep_t_cc = keep_t_cc
        self.t_cc_s = array("d")  # Tcc of every iteration, in order (8 bytes each), if keep_t_cc
        self.total_time_s = 0.0  # the sum of T(k)
        self.write_failed = False
        # called with every drained batch (e.g. extods.observe's metrics and status page), before the trace files
        self.listeners: list[Callable[[list[IterationRecord], list[AreaIterationRecord]], None]] = []

    def drain(self) -> None:
        """Take what the recorder holds since the last drain."""
        its, ars = self.recorder.drain()
        if its or ars:
            self.take(its, ars)

    def take(self, its: list[IterationRecord], ars: list[AreaIterationRecord]) -> None:
        for r in its:
            if self.keep_t_cc:
                self.t_cc_s.append(r.t_cc_s)
            self.total_time_s += r.t_k_s
            if self.progress is not None:
                self.progress(r, self.recorder.on_time_counts())
        for listener in self.listeners:
            listener(its, ars)
        if self.writer is None or self.write_failed:
            return
        try:
            self.writer.write(its, ars)
        except OSError as exc:
            if self.on_write_error is None:
                raise
            self.write_failed = True
            self.on_write_error(exc)
