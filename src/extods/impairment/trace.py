"""Recorded networks: a live run's per-area delays turned into an impairment the simulator replays.

An impairment file of ``kind = "trace"`` (docs/impairments.md, "Traces") holds, per area and in
iteration order, the downlink and uplink delays, the local solve time and whether the iteration's
update was lost, as the coordinator recorded them in area_iterations.csv. The simulator replays them
sample by sample: the broadcast and the update of iteration k on area A's links get sample k of A's
trace (``end = "cycle"``: sample k mod n; ``end = "stop"``: past the last sample both links of the
area lose every iteration's datagram), and the solve of iteration k takes sample k's Tlo. Datagrams
outside the iterations (handshake, configuration, clock probes, setpoints) and a link asked without an
iteration (the live UDP shim) draw from the recorded delays at random, never lost.

:func:`trace_from_run` builds the file's contents from a run folder, :func:`write_trace_toml` writes it.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from extods.errors import ExtodsError
from extods.impairment.links import AreaSettings, Direction, LinkModel
from extods.impairment.spec import describe_validation_error

__all__ = ["AreaTrace", "TraceError", "TraceFile", "TraceLink", "parse_trace", "trace_from_run", "write_trace_toml"]

EndMode = Literal["cycle", "stop"]


class TraceError(ExtodsError, ValueError):
    """A run folder a trace cannot be made of, or a trace file that cannot be used: one line."""


class AreaTraceSpec(BaseModel):
    """One area's samples, in iteration order; a lost iteration's delays are ``nan``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    dd_s: Annotated[list[float], Field(min_length=1)]
    du_s: Annotated[list[float], Field(min_length=1)]
    t_lo_s: Annotated[list[float], Field(min_length=1)]
    lost: Annotated[list[bool], Field(min_length=1)]
    send_lag_s: list[Annotated[float, Field(ge=0, allow_inf_nan=False)]] = []

    @model_validator(mode="after")
    def _consistent(self) -> AreaTraceSpec:
        n = len(self.lost)
        for key in ("dd_s", "du_s", "t_lo_s"):
            values = getattr(self, key)
            if len(values) != n:
                raise ValueError(f"{key} has {len(values)} samples, lost has {n}: one per iteration each")
            for i, (v, lost) in enumerate(zip(values, self.lost, strict=True)):
                if not lost and not (math.isfinite(v) and v >= 0):
                    raise ValueError(f"{key}[{i}]: a delivered sample must be finite and >= 0 (value {v!r})")
        if self.send_lag_s and len(self.send_lag_s) != n:
            raise ValueError(f"send_lag_s has {len(self.send_lag_s)} samples, lost has {n}: one per iteration each")
        if all(self.lost):
            raise ValueError("every iteration lost: no delay to replay")
        return self


class TraceFile(BaseModel):
    """The file a person (or ``extods trace``) writes."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["trace"]
    description: str | None = None
    end: EndMode = "cycle"
    source_run: str | None = None
    clock_source: str | None = None
    areas: Annotated[dict[Annotated[int, Field(ge=1)], AreaTraceSpec], Field(min_length=1)]


@dataclass(frozen=True)
class AreaTrace:
    """One area's recorded samples (seconds; ``nan`` where lost) and what happens past the last one."""

    dd_s: tuple[float, ...]
    du_s: tuple[float, ...]
    t_lo_s: tuple[float, ...]
    lost: tuple[bool, ...]
    end: EndMode = "cycle"
    send_lag_s: tuple[float, ...] = ()  # iteration i's broadcast left this long after the iteration began

    def index(self, iteration: int) -> int | None:
        """The sample iteration ``iteration`` replays; None past the end of a ``stop`` trace."""
        n = len(self.lost)
        if iteration < n:
            return max(iteration, 0)
        return iteration % n if self.end == "cycle" else None

    def delivered(self, values: tuple[float, ...]) -> np.ndarray:
        return np.array([v for v, lost in zip(values, self.lost, strict=True) if not lost], dtype=float)

    def scaled(self, rtt_scale: float, tlo_scale: float) -> AreaTrace:
        return AreaTrace(tuple(v * rtt_scale for v in self.dd_s), tuple(v * rtt_scale for v in self.du_s),
                         tuple(v * tlo_scale for v in self.t_lo_s), self.lost, self.end,
                         tuple(v * rtt_scale for v in self.send_lag_s))

    def downlink_s(self, i: int) -> float:
        """Sample i's downlink delay plus its broadcast's send lag (0 where not recorded): the update then reaches
        the window when it did live."""
        return float(self.dd_s[i]) + (float(self.send_lag_s[i]) if i < len(self.send_lag_s) else 0.0)

    def describe(self) -> dict[str, Any]:
        return {"samples": len(self.lost), "lost": sum(self.lost), "end": self.end}


class TraceLink(LinkModel):
    """A link that replays its area's trace for the datagrams of an iteration (see the module docstring)."""

    __slots__ = ("trace",)

    def __init__(self, area: int, direction: Direction, settings: AreaSettings, trace: AreaTrace) -> None:
        super().__init__(area, direction, settings, ())
        self.trace = trace

    def transmit(self, now_s: float, rng: np.random.Generator, iteration: int | None = None) -> list[float]:
        """Iteration ``iteration``'s recorded delay of this direction (``[]`` if that iteration was lost);
        without an iteration a random recorded delay (the settings' empirical law)."""
        if iteration is None:
            return super().transmit(now_s, rng)
        self.stats.sent += 1
        i = self.trace.index(iteration)
        if i is None or self.trace.lost[i]:
            self.stats.lost += 1
            return []
        return [self.trace.downlink_s(i) if self.direction == "downlink" else float(self.trace.du_s[i])]

    def t_lo_s(self, iteration: int) -> float | None:
        """Iteration ``iteration``'s recorded Tlo (None: lost, or past the end of a ``stop`` trace)."""
        i = self.trace.index(iteration)
        if i is None or self.trace.lost[i]:
            return None
        return float(self.trace.t_lo_s[i])


def parse_trace(data: dict[str, Any], source: str) -> tuple[TraceFile, dict[int, AreaTrace]]:
    """Validate a ``kind = "trace"`` file's contents; any problem one TraceError line naming source and field."""
    try:
        spec = TraceFile.model_validate(data)
    except ValidationError as exc:
        raise TraceError(f"{source}: {describe_validation_error(exc)}") from None
    traces = {a: AreaTrace(tuple(s.dd_s), tuple(s.du_s), tuple(s.t_lo_s), tuple(s.lost), spec.end,
                           tuple(s.send_lag_s)) for a, s in sorted(spec.areas.items())}
    return spec, traces


# -- from a run folder ------------------------------------------------------------------------------


def _number(cell: str) -> float:
    return float(cell) if cell.strip() else math.nan


def _non_negative_split(dd: float, du: float) -> tuple[float, float]:
    """An estimated split can put one direction below zero (the offset estimate is off by the path's asymmetry):
    that part goes to the other direction, so that dd + du stays the measured RTT and neither is negative."""
    if dd < 0:
        return 0.0, du + dd
    if du < 0:
        return dd + du, 0.0
    return dd, du


def trace_from_run(run_dir: str | Path, *, end: EndMode = "cycle") -> dict[str, Any]:
    """The contents of a trace file from a run folder's area_iterations.csv (and summary.json's clock source).

    Sample i of an area is its row of iteration k = i; a row whose outcome is ``lost`` (or that has no RTT,
    dD, dU or Tlo), and an iteration without a row, is a lost sample.
    Raises TraceError (one line) for a folder without the file, or a file with no usable row.
    """
    run = Path(run_dir)
    path = run / "area_iterations.csv"
    try:
        with path.open(newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise TraceError(f"{path}: cannot read ({exc.strerror}); give the folder of a run (extods run, "
                         f"extods-coordinator)") from None
    needed = {"k", "area", "dd_s", "du_s", "rtt_s", "t_lo_s", "outcome"}
    if not rows or not needed <= set(rows[0]):
        raise TraceError(f"{path}: no rows with the columns {', '.join(sorted(needed))}")
    per_area: dict[int, list[tuple[int, float, float, float, bool, float]]] = {}
    for lineno, r in enumerate(rows, start=2):
        try:
            k, area = int(r["k"]), int(r["area"])
            dd, du, rtt, t_lo = (_number(r[c]) for c in ("dd_s", "du_s", "rtt_s", "t_lo_s"))
            lag = _number(r.get("send_lag_s") or "")
        except ValueError:
            raise TraceError(f"{path}: line {lineno}: not a number in k, area, dd_s, du_s, rtt_s or t_lo_s") from None
        lost = r["outcome"] == "lost" or not all(math.isfinite(v) for v in (dd, du, rtt, t_lo))
        dd, du = _non_negative_split(dd, du)
        per_area.setdefault(area, []).append((k, dd, du, t_lo, lost, lag if math.isfinite(lag) and lag > 0 else 0.0))
    areas: dict[int, dict[str, list[Any]]] = {}
    for area, found in sorted(per_area.items()):
        by_k = {s[0]: s for s in found}
        # sample i is iteration i; an iteration without a row (no broadcast to the area) is a lost sample
        samples = [by_k.get(k, (k, math.nan, math.nan, math.nan, True, 0.0)) for k in range(max(by_k) + 1)]
        areas[area] = {"dd_s": [math.nan if s[4] else s[1] for s in samples],
                       "du_s": [math.nan if s[4] else s[2] for s in samples],
                       "t_lo_s": [math.nan if s[4] else s[3] for s in samples],
                       "lost": [s[4] for s in samples], "send_lag_s": [s[5] for s in samples]}
        if all(areas[area]["lost"]):
            raise TraceError(f"{path}: area {area}: every iteration lost, no delay to replay")
    clock_source = None  # a run without a summary (killed): the split's source is then unknown, said as such
    with contextlib.suppress(OSError, ValueError, AttributeError):
        clock_source = json.loads((run / "summary.json").read_text(encoding="utf-8")).get("clock_source")
    return {"kind": "trace", "description": f"recorded by extods trace from {run.name}", "end": end,
            "source_run": str(run), "clock_source": clock_source, "areas": areas}


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)
    if isinstance(value, int):
        return str(value)
    return json.dumps(str(value))  # a TOML basic string is a JSON string


def write_trace_toml(path: str | Path, data: dict[str, Any]) -> None:
    """Write a trace's contents as TOML (atomically: a failure leaves no half-written file)."""
    lines = [f"# {data.get('description') or 'a recorded network trace'} (docs/impairments.md, Traces)"]
    for key in ("kind", "description", "end", "source_run", "clock_source"):
        if data.get(key) is not None:
            lines.append(f"{key} = {_toml_value(data[key])}")
    for area, samples in data["areas"].items():
        lines.append(f"\n[areas.{area}]")
        for key in ("dd_s", "du_s", "t_lo_s", "lost", "send_lag_s"):
            lines.append(f"{key} = [{', '.join(_toml_value(v) for v in samples[key])}]")
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
