"""``CoordinatorObserver``: what ``--metrics`` and ``--status`` show of a live coordinator (one run or a day).

It is attached to a ``LiveCoordinator`` once the node exists (``attach``: one line in the command's
``on_node``), listens to the records the node's ``RecordSink`` drains (each iteration's and each area's
record, on the loop's thread), and every ``REFRESH_S`` builds a new snapshot (a plain dict) from them, the
machine's ``statistics()``, the node's counters and the day's period rows. The HTTP threads only read the
latest snapshot (and the thread-safe histograms); nothing here changes the run.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from extods.observe import metrics as m
from extods.protocol.events import AreaIterationRecord, IterationRecord, UpdateOutcome
from extods.wire.codec import DROP_REASONS

log = logging.getLogger("extods.observe")
REFRESH_S = 0.5  # how often the snapshot is rebuilt
ROUNDS_KEPT = 60  # the status page's table of the latest rounds
FIGURE_SUFFIXES = (".png", ".svg")

# the delay histograms: AreaIterationRecord field -> (metric name, help)
HISTOGRAMS = {
    "rtt_s": ("extods_area_rtt_seconds", "round-trip time of an area's update (t4 - t1 - (t3 - t2))"),
    "dd_s": ("extods_area_downlink_delay_seconds", "dD: the broadcast's one-way delay to the area"),
    "du_s": ("extods_area_uplink_delay_seconds", "dU: the update's one-way delay from the area"),
    "t_lo_s": ("extods_area_local_solve_seconds", "Tlo: the area's local solve time"),
    "d_s": ("extods_area_delay_seconds", "D(A,k) = dD + Tlo + dU: broadcast to the update's arrival"),
}


def _finite(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


class CoordinatorObserver:
    """Snapshot and metrics of one coordinator process (``metrics``: with a Prometheus registry)."""

    def __init__(self, *, metrics: bool, out_dir: Path | None = None, label: str = "") -> None:
        self.registry = m.new_registry() if metrics else None
        self.out_dir = out_dir
        self.label = label
        self.node: Any = None
        self.day: Any = None
        self.rounds: collections.deque[dict[str, Any]] = collections.deque(maxlen=ROUNDS_KEPT)
        self.rounds_total = 0
        self.last_round: IterationRecord | None = None
        self.updates: collections.Counter[tuple[int, str]] = collections.Counter()  # (area, outcome) -> count
        self.last_answer: dict[int, tuple[int, str, float, float]] = {}  # area -> (k, outcome, wall, rtt)
        self.missing_periods: dict[int, int] = {}  # area -> consecutive periods without an on-time update
        self._on_time_ks: dict[int, list[int]] = collections.defaultdict(list)  # area -> on-time k not yet judged
        self._periods_seen = 0
        self._task: asyncio.Task[None] | None = None
        self._refresh_failed = False
        self._snapshot: dict[str, Any] = {"kind": "coordinator", "label": label, "phase": "starting", "areas": [],
                                          "rounds": [], "periods": [], "figures": [], "updated_wall_s": time.time()}
        self._histograms: dict[str, Any] = {}
        if self.registry is not None:
            for field, (name, doc) in HISTOGRAMS.items():
                self._histograms[field] = m.histogram(self.registry, name, doc + " (seconds)")
            self.registry.register(m.SnapshotCollector(self.snapshot, coordinator_families))

    # -- feeding --------------------------------------------------------------------------------
    def attach(self, node: Any, day: Any = None) -> None:
        """Watch ``node`` (a ``LiveCoordinator``; ``day``: its ``OperationDay``); on the node's event loop."""
        self.node, self.day = node, day
        for a in node.machine.area_ids:
            self.missing_periods.setdefault(a, 0)
        node.records.listeners.append(self.take)
        self._task = asyncio.get_running_loop().create_task(self._refresh_loop())

    def take(self, its: list[IterationRecord], ars: list[AreaIterationRecord]) -> None:
        """The records the node's sink drained (its listener, on the loop's thread); never raises into the run."""
        try:
            self._take(its, ars)
        except Exception as exc:  # a bug here must not cost the run its trace files
            if not self._refresh_failed:
                self._refresh_failed = True
                log.warning("status/metrics records failed: %s: %s", type(exc).__name__, exc)

    def _take(self, its: list[IterationRecord], ars: list[AreaIterationRecord]) -> None:
        for r in its:
            self.rounds_total += 1
            self.last_round = r
            self.rounds.append({"k": r.k, "threshold_s": _finite(r.threshold_s), "t_k_s": _finite(r.t_k_s),
                                "primal": _finite(r.primal_residual), "dual": _finite(r.dual_residual),
                                "objective": _finite(r.objective)})
        now = time.time()
        for a in ars:
            self.updates[(a.area, str(a.outcome))] += 1
            if a.outcome == UpdateOutcome.ON_TIME and self.day is not None:
                self._on_time_ks[a.area].append(a.k)
            if a.outcome != UpdateOutcome.LOST:
                self.last_answer[a.area] = (a.k, str(a.outcome), now, a.rtt_s)
            for field, hist in self._histograms.items():
                value = getattr(a, field)
                if math.isfinite(value):
                    hist.labels(area=str(a.area)).observe(value)

    async def _refresh_loop(self) -> None:
        while not self.node.done:
            self._safe_refresh()
            await asyncio.sleep(REFRESH_S)
        self._safe_refresh()

    def _safe_refresh(self) -> None:
        """A failing snapshot (a bug) is logged once and leaves the last one standing: the run goes on."""
        try:
            self.refresh()
        except Exception as exc:
            if not self._refresh_failed:
                self._refresh_failed = True
                log.warning("status/metrics snapshot failed: %s: %s", type(exc).__name__, exc)

    def finish(self) -> None:
        """After the run (its loop has ended): a last snapshot, with the figures written meanwhile."""
        if self.node is not None:
            self.refresh()

    def snapshot(self) -> dict[str, Any]:
        """The latest snapshot (replaced, never changed in place: safe to read from any thread)."""
        return self._snapshot

    # -- the snapshot ---------------------------------------------------------------------------
    def _count_missing(self, rows: list[Any]) -> None:
        """Judge each finished period once its rounds' records are in (a period row can be written before the
        sink drains its last round): an area is missing in it when none of its updates in the period's
        iterations ``k_first .. k_first + iterations - 1`` was on time. A period with no iteration changes no
        count."""
        for row in rows[self._periods_seen:]:
            k_end = row.k_first + row.iterations  # one past the period's last iteration
            if row.iterations > 0 and row.k_first >= 0:
                if self.last_round is None or self.last_round.k < k_end - 1:
                    return  # its last rounds are not drained yet: judge it at the next refresh
                for a in self.missing_periods:
                    ks = self._on_time_ks[a]
                    got = any(row.k_first <= k < k_end for k in ks)
                    self.missing_periods[a] = 0 if got else self.missing_periods[a] + 1
                    self._on_time_ks[a] = [k for k in ks if k >= k_end]
            self._periods_seen += 1

    def refresh(self) -> None:
        """Build a new snapshot (on the loop's thread: the machine is read only here)."""
        node = self.node
        machine = node.machine
        stats = machine.statistics()
        rows = list(self.day.rows) if self.day is not None else []
        self._count_missing(rows)
        sent = {str(a): v["downlink"]["count"] for a, v in node.packet_bytes_by_area().items()}
        wall = time.time()
        self._snapshot = {
            "kind": "coordinator", "label": self.label, "updated_wall_s": wall,
            "phase": str(machine.phase), "done": node.done,
            "status": stats.outcome.status if stats.outcome is not None and self.day is None else None,
            "iteration": machine.k, "rounds_total": self.rounds_total,
            "threshold_s": None if self.last_round is None else _finite(self.last_round.threshold_s),
            "residuals": {"primal": _finite(machine.residuals.primal), "dual": _finite(machine.residuals.dual),
                          "epsilon": stats.epsilon},
            "rounds": list(self.rounds)[-20:],
            "areas": [self._area(a, stats, wall) for a in machine.area_ids],
            "datagrams_received": int(node.counters.get("datagrams", 0)),
            "datagrams_sent": sent,
            "drops": {r: 0 for r in DROP_REASONS} | {k: int(v) for k, v in node.codec.drops.items() if v},
            "runtime_counters": {k: int(v) for k, v in node.counters.items() if k != "datagrams" and v},
            "protocol_counters": {k: int(v) for k, v in stats.counters.items() if v},
            "periods": [_period(r) for r in rows],
            "figures": self._figures(),
        }

    def _area(self, area: int, stats: Any, wall: float) -> dict[str, Any]:
        s = stats.area(area)
        last = self.last_answer.get(area)
        return {
            "area": area,
            "state": "configured" if self.node.machine.configured(area) else "missing",
            "lu": s.on_time, "late": s.late, "lost": s.lost, "implausible": s.implausible,
            "rtt_s": None if last is None else _finite(last[3]), "rtt_mean_s": _finite(s.rtt_mean_s),
            "last_k": None if last is None else last[0], "last_outcome": None if last is None else last[1],
            "last_answer_age_s": None if last is None else wall - last[2],
            "missing_periods": self.missing_periods.get(area, 0),
            "updates": {o.value: self.updates[(area, o.value)] for o in UpdateOutcome},
        }

    def _figures(self) -> list[str]:
        if self.out_dir is None or not self.out_dir.is_dir():
            return []
        found = [p for p in self.out_dir.glob("**/*") if p.suffix in FIGURE_SUFFIXES and p.is_file()]
        return sorted(str(p.relative_to(self.out_dir)) for p in found if len(p.relative_to(self.out_dir).parts) <= 3)


def _period(row: Any) -> dict[str, Any]:
    return {"period": row.period, "t_start": row.t_start, "status": row.status, "converged": row.converged,
            "iterations": row.iterations, "objective": _finite(row.objective),
            "v_min_pu": _finite(row.ac_v_min_pu), "v_max_pu": _finite(row.ac_v_max_pu),
            "fallback": row.fallback_used}


def coordinator_families(snap: Mapping[str, Any]) -> Iterator[Any]:
    """The coordinator's metric families from one snapshot (docs/monitoring.md lists them)."""
    areas = snap["areas"]
    periods = snap["periods"]
    last = periods[-1] if periods else {}
    yield m.counter("extods_rounds", "ADMM iterations (rounds) completed", value=snap.get("rounds_total", 0))
    yield m.gauge("extods_iteration", "the open (or last) iteration k of the solve", value=snap.get("iteration"))
    yield m.gauge("extods_threshold_seconds", "the threshold policy's window of the last round",
                  value=snap.get("threshold_s"))
    res = snap.get("residuals", {})
    yield m.gauge("extods_primal_residual", "the current round's max primal residual", value=res.get("primal"))
    yield m.gauge("extods_dual_residual", "the current round's max dual residual", value=res.get("dual"))
    yield m.gauge("extods_phase", "1 for the coordinator's current phase", ("phase",),
                  {(str(snap.get("phase")),): 1})
    statuses = collections.Counter(p["status"] or ("converged" if p["converged"] else "not_converged")
                                   for p in periods)
    if snap.get("status"):
        statuses[snap["status"]] += 1
    yield m.counter("extods_solves", "solves ended (a run, or one per period) by status", ("status",),
                    {(k,): v for k, v in statuses.items()})
    yield m.counter("extods_periods", "operating periods finished", value=len(periods))
    fallbacks = collections.Counter({"hold": 0, "volt-var": 0})
    fallbacks.update(p["fallback"] for p in periods if p["fallback"] not in ("", "none"))
    yield m.counter("extods_fallback", "periods whose setpoints were a fallback, by fallback", ("fallback",),
                    {(k,): v for k, v in fallbacks.items()})
    yield m.gauge("extods_period_objective", "the last finished period's DOPF objective", value=last.get("objective"))
    yield m.gauge("extods_period_iterations", "the last finished period's iterations", value=last.get("iterations"))
    yield m.gauge("extods_period_v_min_pu", "the last period's lowest voltage (OpenDSS check, p.u.)",
                  value=last.get("v_min_pu"))
    yield m.gauge("extods_period_v_max_pu", "the last period's highest voltage (OpenDSS check, p.u.)",
                  value=last.get("v_max_pu"))
    yield m.counter("extods_datagrams_received", "datagrams received on the socket",
                    value=snap.get("datagrams_received", 0))
    yield m.counter("extods_datagrams_sent", "datagrams sent, per area", ("area",),
                    {(a,): v for a, v in snap.get("datagrams_sent", {}).items()})
    yield m.counter("extods_datagrams_dropped", "datagrams dropped by the codec, by reason", ("reason",),
                    {(k,): v for k, v in snap.get("drops", {}).items()})
    yield m.counter("extods_runtime_events", "the live driver's counters (summary.json runtime_counters)", ("event",),
                    {(k,): v for k, v in snap.get("runtime_counters", {}).items()})
    yield m.counter("extods_protocol_events", "the coordinator machine's counters", ("event",),
                    {(k,): v for k, v in snap.get("protocol_counters", {}).items()})
    yield m.counter("extods_area_updates", "an area's updates by outcome (on_time: its LU)", ("area", "outcome"),
                    {(str(a["area"]), o): v for a in areas for o, v in a["updates"].items()})
    yield m.gauge("extods_area_lu", "LU(A): the area's updates used (on time) in this solve or day",
                  ("area",), {(str(a["area"]),): a["lu"] for a in areas})
    yield m.gauge("extods_area_registered", "1 while the area's agent is configured in the current session",
                  ("area",), {(str(a["area"]),): int(a["state"] == "configured") for a in areas})
    yield m.gauge("extods_area_missing_periods", "consecutive finished periods without an on-time update",
                  ("area",), {(str(a["area"]),): a["missing_periods"] for a in areas})
    yield m.gauge("extods_areas_registered", "areas whose agent is configured",
                  value=sum(a["state"] == "configured" for a in areas))
    yield m.gauge("extods_areas_missing", "areas whose agent is not configured",
                  value=sum(a["state"] != "configured" for a in areas))
