"""Watching a running coordinator or agent: Prometheus metrics (``--metrics``) and a live status page
(``--status``), fed from what the drivers already expose (the records a ``RecordSink`` drains,
``statistics()``, the day's period rows, the codec's drop counters), never by the drivers pushing.

- ``observe/coordinator.py`` ``CoordinatorObserver``: attached to a ``LiveCoordinator`` (and a day), it
  refreshes a snapshot on the event loop's thread; the HTTP threads read only that snapshot.
- ``observe/agent.py`` ``AgentObserver``: the same for one ``LiveAgent`` (solves, solve time, drops; the
  radio KPIs' hook ``set_kpis``).
- ``observe/metrics.py``: the metric families (one ``CollectorRegistry`` per process, never the global one).
- ``observe/http.py``: the two read-only HTTP servers (stdlib ``http.server`` in a thread), the token check.
"""
