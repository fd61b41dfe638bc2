"""``AgentObserver``: what ``extods-agent --metrics`` and ``--status`` show of one agent.

Fed by the agent's ``on_solve`` hook (each solve's status and Tlo, on the loop's thread) and, every
``REFRESH_S``, a snapshot of its state, registrations and drop counters. The radio KPIs (RSRP, SINR, ...)
come in through ``set_kpis`` (the hook the modem reader calls with its latest values): they become the gauge
``extods_agent_radio_kpi{kpi=...}`` and the page's "radio KPIs".
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import time
from collections.abc import Iterator, Mapping
from typing import Any

from extods.observe import metrics as m
from extods.wire.codec import DROP_REASONS

log = logging.getLogger("extods.observe")
REFRESH_S = 0.5
SOLVE_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0)


class AgentObserver:
    """Snapshot and metrics of one ``LiveAgent`` (``metrics``: with a Prometheus registry)."""

    def __init__(self, area: int, *, metrics: bool) -> None:
        self.area = area
        self.registry = m.new_registry() if metrics else None
        self.agent: Any = None
        self.solves: collections.Counter[str] = collections.Counter()
        self.last_solve_s: float | None = None
        self.kpis: dict[str, float] = {}
        self._histogram: Any = None
        self.stopped_by_signal = False  # set by the command: then --status-linger does not hold the exit up
        self._snapshot: dict[str, Any] = {"kind": "agent", "area": area, "state": "starting", "solves": 0,
                                          "registrations": 0, "drops": {}, "kpis": {}, "last_solve_s": None,
                                          "updated_wall_s": time.time()}
        if self.registry is not None:
            from prometheus_client import Histogram

            self._histogram = Histogram("extods_agent_solve_seconds", "Tlo: the local solve time (seconds)",
                                        ["area"], registry=self.registry, buckets=SOLVE_BUCKETS_S)
            self.registry.register(m.SnapshotCollector(self.snapshot, agent_families))

    def attach(self, agent: Any) -> None:
        """Watch ``agent`` (a ``LiveAgent``), on its event loop."""
        self.agent = agent
        agent.on_solve = self.solved
        asyncio.get_running_loop().create_task(self._refresh_loop())

    def solved(self, status: str, t_lo_s: float) -> None:
        self.solves[status] += 1
        if math.isfinite(t_lo_s):
            self.last_solve_s = t_lo_s
            if self._histogram is not None:
                self._histogram.labels(area=str(self.area)).observe(t_lo_s)

    def set_kpis(self, values: Mapping[str, float]) -> None:
        """The radio KPIs' hook: the latest values (e.g. {"rsrp_dbm": -95, "sinr_db": 12}), replacing the last."""
        self.kpis = {str(k): float(v) for k, v in values.items()}

    def snapshot(self) -> dict[str, Any]:
        return self._snapshot

    def finish(self) -> None:
        """After the run: a last snapshot."""
        if self.agent is not None:
            self.refresh()

    async def _refresh_loop(self) -> None:
        failed = False
        while True:
            try:
                self.refresh()
            except Exception as exc:  # a bug: logged once, the last snapshot stands, the agent goes on
                if not failed:
                    failed = True
                    log.warning("status/metrics snapshot failed: %s: %s", type(exc).__name__, exc)
            await asyncio.sleep(REFRESH_S)

    def refresh(self) -> None:
        agent = self.agent
        machine = agent.machine
        self._snapshot = {
            "kind": "agent", "area": self.area, "updated_wall_s": time.time(),
            "state": str(machine.state) if machine is not None else "unregistered",
            "registrations": agent.registrations, "solves": sum(self.solves.values()),
            "solves_by_status": dict(self.solves), "last_solve_s": self.last_solve_s,
            "drops": {r: 0 for r in DROP_REASONS} | {k: int(v) for k, v in agent.codec.drops.items() if v},
            "counters": {k: int(v) for k, v in agent.counters.items() if v},
            "kpis": dict(self.kpis),
        }


def agent_families(snap: Mapping[str, Any]) -> Iterator[Any]:
    """The agent's metric families from one snapshot (docs/monitoring.md lists them)."""
    area = str(snap["area"])
    yield m.counter("extods_agent_solves", "local solves by solver status", ("area", "status"),
                    {(area, k): v for k, v in snap.get("solves_by_status", {}).items()})
    yield m.counter("extods_agent_registrations", "registrations with the coordinator", ("area",),
                    {(area,): snap.get("registrations", 0)})
    yield m.gauge("extods_agent_registered", "1 while the agent holds a configuration (ready, busy, updating)",
                  ("area",), {(area,): int(snap.get("state") in ("ready", "busy", "updating"))})
    yield m.counter("extods_agent_datagrams_dropped", "datagrams the agent's codec dropped, by reason",
                    ("area", "reason"), {(area, k): v for k, v in snap.get("drops", {}).items()})
    yield m.counter("extods_agent_events", "the agent's own counters", ("area", "event"),
                    {(area, k): v for k, v in snap.get("counters", {}).items()})
    yield m.gauge("extods_agent_radio_kpi", "the modem's latest radio KPIs (set_kpis)", ("area", "kpi"),
                  {(area, k): v for k, v in snap.get("kpis", {}).items()})

