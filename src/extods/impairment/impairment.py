"""The impairment of a whole run: per-area link models, modelled compute times, clock offsets, schedules.

Endpoint 0 is the coordinator, endpoints 1..N are the agents (area numbers); the downlink of area N
carries coordinator -> agent N, the uplink agent N -> coordinator. The simulator and the live UDP shim
both ask :meth:`Impairment.link` for a link and call :meth:`LinkModel.transmit` per datagram.
"""

from __future__ import annotations

import operator
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from extods.impairment.distributions import Distribution, Empirical
from extods.impairment.links import DIRECTIONS, AreaSettings, Direction, LinkModel, Schedule
from extods.impairment.spec import ImpairmentError, build_parts
from extods.impairment.trace import AreaTrace, TraceError, TraceLink, parse_trace

__all__ = ["Impairment", "TraceImpairment", "load_impairment"]


def _check_scale(name: str, value: float) -> float:
    try:
        ok = float(value) > 0 and float(value) != float("inf")
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ImpairmentError(f"{name} must be a finite number > 0 (value {value!r})")
    return float(value)


def _scale_values(values: dict[str, Any], rtt_scale: float, tlo_scale: float) -> dict[str, Any]:
    out = dict(values)
    for key in ("downlink", "uplink"):
        if key in out:
            out[key] = out[key].scaled(rtt_scale)
    if "reorder_extra_s" in out:
        out["reorder_extra_s"] = out["reorder_extra_s"] * rtt_scale
    if out.get("compute") is not None:
        out["compute"] = out["compute"].scaled(tlo_scale)
    return out


def _describe_values(values: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in ("downlink", "uplink", "loss", "duplicate_p", "reorder_p", "compute", "clock_offset_s"):
        if key not in values:
            continue
        value = values[key]
        if key == "reorder_p":
            out["reorder"] = {"p": value, "extra_s": values["reorder_extra_s"]}
        elif value is None or isinstance(value, float | int):
            out[key] = value
        else:
            out[key] = value.describe()
    return out


def _settings_dict(settings: AreaSettings) -> dict[str, Any]:
    return {name: getattr(settings, name) for name in AreaSettings.__dataclass_fields__}


class Impairment:
    """Per-area link, compute and clock models plus time-varying schedules (see docs/impairments.md).

    Link objects are created once per (area, direction) and kept, so the bursty-loss state and the
    counters persist across calls; :meth:`reset` forgets them for a fresh run.
    """

    def __init__(
        self,
        defaults: AreaSettings,
        overrides: dict[int, dict[str, Any]] | None = None,
        schedules: tuple[Schedule, ...] = (),
        *,
        source: str | None = None,
        description: str | None = None,
        rtt_scale: float = 1.0,
        tlo_scale: float = 1.0,
    ) -> None:
        self.defaults = defaults
        self.overrides: dict[int, dict[str, Any]] = {int(a): dict(v) for a, v in (overrides or {}).items()}
        self.schedules: tuple[Schedule, ...] = tuple(schedules)
        self.source = source
        self.description = description
        self.rtt_scale = rtt_scale
        self.tlo_scale = tlo_scale
        self._settings: dict[int, AreaSettings] = {}
        self._links: dict[tuple[int, Direction], LinkModel] = {}

    # --- construction -------------------------------------------------------------------------

    @classmethod
    def none(cls) -> Impairment:
        """Ideal communication: zero delay, no loss, no duplication, no modelled compute, no clock offset."""
        return cls(AreaSettings(), description="ideal (no impairment)")

    @classmethod
    def from_dict(
        cls, d: dict[str, Any], base_dir: str | Path | None = None, *, source: str | None = None
    ) -> Impairment:
        """Build from the parsed file contents; ``base_dir`` resolves empirical ``file`` paths."""
        base = None if base_dir is None else Path(base_dir)
        name = source or "impairment"
        if not isinstance(d, dict):
            raise ImpairmentError(f"{name}: <root>: expected a table of keys (value {type(d).__name__})")
        if d.get("kind") == "trace":
            return TraceImpairment.from_trace_dict(d, source=name)
        defaults, overrides, schedules, description = build_parts(d, name, base)
        return cls(defaults, overrides, schedules, source=source, description=description)

    def scaled(self, rtt_scale: float, tlo_scale: float) -> Impairment:
        """A copy with every link delay (and schedule extra delay, reorder hold-back) times ``rtt_scale``
        and every compute distribution times ``tlo_scale``; loss and probabilities unchanged."""
        rtt = _check_scale("rtt_scale", rtt_scale)
        tlo = _check_scale("tlo_scale", tlo_scale)
        defaults = AreaSettings(**_scale_values(_settings_dict(self.defaults), rtt, tlo))
        overrides = {a: _scale_values(v, rtt, tlo) for a, v in self.overrides.items()}
        schedules = tuple(s.scaled(rtt) for s in self.schedules)
        return Impairment(defaults, overrides, schedules, source=self.source, description=self.description,
                          rtt_scale=self.rtt_scale * rtt, tlo_scale=self.tlo_scale * tlo)

    # --- queries ------------------------------------------------------------------------------

    def settings(self, area: int) -> AreaSettings:
        """The defaults with area ``area``'s overrides applied (an override replaces the whole key)."""
        area = _check_area(area)
        found = self._settings.get(area)
        if found is None:
            try:
                found = replace(self.defaults, **self.overrides.get(area, {}))
            except ValueError as exc:  # an override the defaults' checks refuse
                raise ImpairmentError(f"area {area}: {exc}") from None
            self._settings[area] = found
        return found

    def link(self, area: int, direction: Direction) -> LinkModel:
        """The (kept) link model of one direction of area ``area``."""
        area = _check_area(area)
        if direction not in DIRECTIONS:
            raise ImpairmentError(f"direction must be 'downlink' or 'uplink' (value {direction!r})")
        key = (area, direction)
        link = self._links.get(key)
        if link is None:
            link = LinkModel(area, direction, self.settings(area), self.schedules)
            self._links[key] = link
        return link

    def reset(self) -> None:
        """Forget every link's loss state and counters."""
        self._links.clear()

    def compute_model(self, area: int) -> Distribution | None:
        """The modelled local solve time Tlo of area ``area``, or None to use the measured one."""
        return self.settings(area).compute

    def compute_sample_s(self, area: int, iteration: int, rng: np.random.Generator) -> float | None:
        """Iteration ``iteration``'s modelled Tlo of area ``area`` (a draw of its compute model), or None to
        use the measured one."""
        model = self.compute_model(area)
        return None if model is None else float(model.sample(rng))

    def clock_offset_s(self, area: int) -> float:
        """Agent ``area``'s clock minus the coordinator's clock, seconds."""
        return self.settings(area).clock_offset_s

    def active_schedules(self, area: int, direction: Direction, now_s: float) -> list[Schedule]:
        """The schedules degrading that link at ``now_s``."""
        return self.link(area, direction).active_schedules(now_s)

    def expected_rtt_s(self, area: int) -> float:
        """Mean downlink + uplink delay of a delivered datagram (schedules and loss ignored)."""
        s = self.settings(area)
        return s.mean_delay_s("downlink") + s.mean_delay_s("uplink")

    def expected_t_lo_s(self, area: int) -> float | None:
        """Mean modelled Tlo, or None when the area's compute is measured rather than modelled."""
        compute = self.settings(area).compute
        return None if compute is None else compute.mean_s

    def describe(self) -> dict[str, Any]:
        """A JSON-serialisable account of the whole impairment (for summary.json)."""
        return {
            "source": self.source,
            "description": self.description,
            "rtt_scale": self.rtt_scale,
            "tlo_scale": self.tlo_scale,
            "defaults": _describe_values(_settings_dict(self.defaults)),
            "areas": {str(a): _describe_values(v) for a, v in sorted(self.overrides.items())},
            "schedules": [s.describe() for s in self.schedules],
        }

    def link_stats(self) -> dict[str, dict[str, int]]:
        """Counters of every link used so far, keyed ``"<area>/<direction>"``."""
        return {f"{a}/{d}": link.stats.as_dict() for (a, d), link in sorted(self._links.items())}

    def __repr__(self) -> str:
        return f"Impairment(source={self.source!r}, areas={sorted(self.overrides)}, schedules={len(self.schedules)})"


class TraceImpairment(Impairment):
    """A recorded network (``kind = "trace"``, ``impairment/trace.py``): iteration k's broadcast, update and
    solve on area A replay sample k of A's trace. Other datagrams, and a link asked without an iteration,
    draw from the area's recorded delays (its settings are empirical laws of them, without loss); an area
    the trace does not have is ideal."""

    def __init__(self, traces: dict[int, AreaTrace], *, source: str | None = None, description: str | None = None,
                 clock_source: str | None = None, rtt_scale: float = 1.0, tlo_scale: float = 1.0) -> None:
        origin = f"trace {source}" if source else "trace"
        overrides = {a: {"downlink": Empirical(t.delivered(t.dd_s), origin),
                         "uplink": Empirical(t.delivered(t.du_s), origin),
                         "compute": Empirical(t.delivered(t.t_lo_s), origin)} for a, t in traces.items()}
        super().__init__(AreaSettings(), overrides, source=source, description=description, rtt_scale=rtt_scale,
                         tlo_scale=tlo_scale)
        self.traces = dict(traces)
        self.clock_source = clock_source

    @classmethod
    def from_trace_dict(cls, d: dict[str, Any], *, source: str) -> TraceImpairment:
        try:
            spec, traces = parse_trace(d, source)
        except TraceError as exc:
            raise ImpairmentError(str(exc)) from None
        return cls(traces, source=source, description=spec.description, clock_source=spec.clock_source)

    def link(self, area: int, direction: Direction) -> LinkModel:
        area = _check_area(area)
        trace = self.traces.get(area)
        if trace is None or direction not in DIRECTIONS:
            return super().link(area, direction)
        key = (area, direction)
        link = self._links.get(key)
        if link is None:
            link = TraceLink(area, direction, self.settings(area), trace)
            self._links[key] = link
        return link

    def compute_sample_s(self, area: int, iteration: int, rng: np.random.Generator) -> float | None:
        """Iteration ``iteration``'s recorded Tlo; a lost sample's (never solved live) a draw of the recorded ones."""
        trace = self.traces.get(_check_area(area))
        if trace is not None:
            i = trace.index(iteration)
            if i is not None and not trace.lost[i]:
                return float(trace.t_lo_s[i])
        return super().compute_sample_s(area, iteration, rng)

    def scaled(self, rtt_scale: float, tlo_scale: float) -> TraceImpairment:
        rtt = _check_scale("rtt_scale", rtt_scale)
        tlo = _check_scale("tlo_scale", tlo_scale)
        return TraceImpairment({a: t.scaled(rtt, tlo) for a, t in self.traces.items()}, source=self.source,
                               description=self.description, clock_source=self.clock_source,
                               rtt_scale=self.rtt_scale * rtt, tlo_scale=self.tlo_scale * tlo)

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "kind": "trace", "clock_source": self.clock_source,
                "traces": {str(a): t.describe() for a, t in sorted(self.traces.items())}}


def _check_area(area: int) -> int:
    try:
        value = operator.index(area)
    except TypeError:
        raise ImpairmentError(f"area must be an integer >= 1 (value {area!r})") from None
    if value < 1:
        raise ImpairmentError(f"area must be an integer >= 1 (value {area!r}; endpoint 0 is the coordinator)")
    return value


def load_impairment(path: str | Path) -> Impairment:
    """Read an impairment TOML file; any problem raises ImpairmentError naming file, field and value."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ImpairmentError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ImpairmentError(f"{path}: not UTF-8 text") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ImpairmentError(f"{path}: not valid TOML: {exc}") from None
    return Impairment.from_dict(data, base_dir=path.parent, source=str(path))
