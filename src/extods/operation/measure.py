"""The agent-side measurement hook of continuous operation (``"agent"`` in ``[operation.profiles] precedence``).

When the coordinator asks (MeasureRequest), the agent calls its hook with its own part of the feeder and
the period; the hook returns what it measured for the area's loads and PV units, and the agent sends it
back (Measurement). The coordinator lays the values over the profile's where ``"agent"`` ranks higher
(``merge_agent_values``). The default hook, ``CsvMeasurement``, reads a local profile file (the CSV
format of docs/operation.md) with the coordinator's own reader: a meter's log on the agent's host. A
hook for real meters is any callable with the same signature.

On the agent's light import path: msgpack and pydantic only (through ``extods.operation.profiles``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import msgpack

from extods.feeder.model import Feeder
from extods.operation.profiles import ProfileConfig, ProfileSource

#: (the area's part of the feeder, period, its start in Unix seconds, its length) -> encoded measurement
MeasureHook = Callable[[Feeder, int, float, float], bytes]
MAX_MEASUREMENT_BYTES = 60_000  # one datagram; an area with more to say sends nothing (the profile stands)


def encode_measurement(*, load_kw: Mapping[str, list[float]] | None = None,
                       load_kvar: Mapping[str, list[float]] | None = None,
                       pv_kw_available: Mapping[str, float] | None = None) -> bytes:
    """A Measurement's ``data``: a msgpack map (empty bytes when nothing was measured)."""
    body: dict[str, Any] = {}
    if load_kw:
        body["load_kw"] = {str(k): [float(x) for x in v] for k, v in load_kw.items()}
    if load_kvar:
        body["load_kvar"] = {str(k): [float(x) for x in v] for k, v in load_kvar.items()}
    if pv_kw_available:
        body["pv_kw_available"] = {str(k): float(v) for k, v in pv_kw_available.items()}
    if not body:
        return b""
    data = msgpack.packb(body, use_bin_type=True)
    return data if len(data) <= MAX_MEASUREMENT_BYTES else b""


def decode_measurement(data: bytes) -> dict[str, dict[str, Any]]:
    """``{load_kw, load_kvar, pv_kw_available}`` of a Measurement (missing keys empty); ValueError (one line)."""
    out: dict[str, dict[str, Any]] = {"load_kw": {}, "load_kvar": {}, "pv_kw_available": {}}
    if not data:
        return out
    try:
        body = msgpack.unpackb(data, raw=False)
    except Exception as exc:
        raise ValueError(f"measurement is not msgpack: {exc}") from None
    if not isinstance(body, dict) or set(body) - set(out):
        raise ValueError("measurement must be a map of load_kw, load_kvar, pv_kw_available")
    for key, values in body.items():
        if not isinstance(values, dict):
            raise ValueError(f"measurement {key} must be a map")
        for name, value in values.items():
            seq = [value] if key == "pv_kw_available" else value
            if not isinstance(name, str) or not isinstance(seq, list) or not all(
                    isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in seq):
                raise ValueError(f"measurement {key}[{name!r}] must be finite numbers")
            out[key][name] = float(value) if key == "pv_kw_available" else [float(x) for x in value]
    return out


class CsvMeasurement:
    """The default hook: the area's loads and PV availability from a local CSV profile (docs/operation.md).

    Only what the file names is reported (its own columns, or the class columns ``loads`` / ``pvs``);
    everything else stays with the coordinator's sources. The file may name only this area's elements.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._source: Any = None
        self._key: tuple[str, float, datetime] | None = None

    def __call__(self, feeder: Feeder, period: int, t_start_unix: float, period_s: float) -> bytes:
        start = datetime.fromtimestamp(t_start_unix - period * period_s, UTC).replace(tzinfo=None)
        key = (feeder.name, float(period_s), start)  # another day (a restarted coordinator's --start): rebuild
        if self._source is None or self._key != key:
            self._source = ProfileSource(feeder, ProfileConfig(precedence=["csv"], csv=self.path),
                                         base_dir=self.path.parent, start=start, period_s=period_s)
            self._key = key
        inputs = self._source.inputs(period)
        mine = {n for n, src in inputs.sources.items() if src == "csv"}
        return encode_measurement(
            load_kw={n: v for n, v in inputs.load_kw.items() if n in mine},
            load_kvar={n: v for n, v in inputs.load_kvar.items() if n in mine},
            pv_kw_available={n: v for n, v in inputs.pv_kw_available.items() if n in mine},
        )
