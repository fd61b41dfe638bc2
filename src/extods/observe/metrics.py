"""The Prometheus side: a registry per process and the families read from an observer's snapshot.

``prometheus-client`` is in the ``server`` extra; an agent installed without it refuses ``--metrics`` in one
line (``MetricsUnavailable``). Cumulative counts the machine keeps itself (datagrams, drops, rounds) are
exported by a custom collector from the latest snapshot (a Prometheus ``Counter`` cannot be set); the delay
histograms are real ``Histogram``s observed as each record is drained.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from typing import Any

from extods.errors import ExtodsError

METRICS_NEEDS = "--metrics needs the prometheus-client package (pip install 'extods[server]' or prometheus-client)"

# delays on a LAN are milliseconds, on a cellular link tens to hundreds: buckets from 1 ms to 10 s
DELAY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class MetricsUnavailable(ExtodsError):
    """prometheus-client is not installed (the message says so in one line)."""


def new_registry() -> Any:
    """A fresh ``CollectorRegistry`` (not the process-global one, so that tests and several observers in one
    process never collide); MetricsUnavailable without prometheus-client."""
    try:
        from prometheus_client import CollectorRegistry
    except ImportError:
        raise MetricsUnavailable(METRICS_NEEDS) from None
    return CollectorRegistry(auto_describe=True)


def exposition(registry: Any) -> tuple[bytes, str]:
    """The registry in the text exposition format, and its content type."""
    from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

    return generate_latest(registry), CONTENT_TYPE_LATEST


def _number(value: Any) -> float:
    """A snapshot value as a sample (None: NaN, Prometheus's "no value")."""
    return math.nan if value is None else float(value)


class SnapshotCollector:
    """A custom collector: ``families(snapshot)`` turns the observer's latest snapshot into metric families at
    each scrape (in the HTTP thread; the snapshot is a plain dict the loop replaces, never mutates)."""

    def __init__(self, snapshot: Callable[[], Mapping[str, Any]],
                 families: Callable[[Mapping[str, Any]], Iterator[Any]]) -> None:
        self._snapshot = snapshot
        self._families = families

    def collect(self) -> Iterator[Any]:
        yield from self._families(self._snapshot())

    def describe(self) -> list[Any]:
        return []  # unchecked collector: its families depend on the run


def counter(name: str, doc: str, labels: tuple[str, ...] = (), samples: Mapping[tuple[str, ...], Any] | None = None,
            value: Any = None) -> Any:
    """A counter family (``name`` without ``_total``) from ``samples`` (label values -> count) or one ``value``."""
    from prometheus_client.core import CounterMetricFamily

    if not labels:
        return CounterMetricFamily(name, doc, value=_number(value or 0))
    family = CounterMetricFamily(name, doc, labels=list(labels))
    for key, v in (samples or {}).items():
        family.add_metric(list(key), _number(v))
    return family


def gauge(name: str, doc: str, labels: tuple[str, ...] = (), samples: Mapping[tuple[str, ...], Any] | None = None,
          value: Any = None) -> Any:
    """A gauge family from ``samples`` (label values -> value) or one ``value`` (None: NaN)."""
    from prometheus_client.core import GaugeMetricFamily

    if not labels:
        return GaugeMetricFamily(name, doc, value=_number(value))
    family = GaugeMetricFamily(name, doc, labels=list(labels))
    for key, v in (samples or {}).items():
        family.add_metric(list(key), _number(v))
    return family


def histogram(registry: Any, name: str, doc: str, labels: tuple[str, ...] = ("area",)) -> Any:
    """A ``Histogram`` in ``registry`` with the delay buckets."""
    from prometheus_client import Histogram

    return Histogram(name, doc, list(labels), registry=registry, buckets=DELAY_BUCKETS_S)


def labelled_counter(registry: Any, name: str, doc: str, labels: tuple[str, ...]) -> Any:
    from prometheus_client import Counter

    return Counter(name, doc, list(labels), registry=registry)
