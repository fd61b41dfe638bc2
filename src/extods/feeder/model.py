"""The feeder file format: a radial, unbalanced three-phase distribution feeder.

Conventions (they are part of the format, see docs/feeder-format.md):

- Phases are the letters ``a``, ``b``, ``c``; every list of phases is in that order.
- ``base_kv`` of a bus is the line-to-line base voltage in kV (4.16 on IEEE 123's primary).
- Branch ``r_ohm`` / ``x_ohm`` / ``b_us`` are full 3x3 matrices in phase order a, b, c, with zeros in
  the rows and columns of absent phases. Impedances are in ohm, referred to the voltage base of the
  branch's ``to_bus`` (this matters only for transformers); ``b_us`` is the total shunt susceptance
  of the branch in microsiemens (LinDist3Flow neglects it; the OpenDSS export keeps it).
- Powers are per phase. A wye load lists one value per phase; a delta load lists one value per leg:
  phases ``[a, b]`` is the single leg ab (``[b, c]`` bc, ``[a, c]`` ca), phases ``[a, b, c]`` are the
  legs ab, bc, ca.
- Load and capacitor powers are the values at 1.0 pu of the bus base voltage.
- A PV unit's ``kva_rating`` and ``kw_available`` are totals over its phases.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from extods.validation import describe_validation_error

Phase = Literal["a", "b", "c"]
PHASES: tuple[Phase, Phase, Phase] = ("a", "b", "c")
PHASE_INDEX: dict[str, int] = {"a": 0, "b": 1, "c": 2}
FORMAT_VERSION = 1

Matrix3 = Annotated[list[Annotated[list[float], Field(min_length=3, max_length=3)]], Field(min_length=3, max_length=3)]


class FeederFormatError(ValueError):
    """A feeder file that cannot be loaded; the message is one line naming file, field and value."""


def _check_phases(phases: list[str]) -> list[str]:
    if not phases:
        raise ValueError("must name at least one phase")
    if len(set(phases)) != len(phases):
        raise ValueError(f"repeats a phase: {phases}")
    return sorted(phases, key=PHASE_INDEX.__getitem__)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=False)


class Source(_Strict):
    """The substation: the slack bus and its voltage magnitude (same on every phase)."""

    bus: str
    v_pu: float = Field(1.0, gt=0.5, lt=1.5)


class Bus(_Strict):
    name: str
    phases: list[Phase]
    base_kv: float = Field(gt=0, description="line-to-line base voltage, kV")
    x: float | None = None
    y: float | None = None

    _phases = field_validator("phases")(_check_phases)


class TransformerData(_Strict):
    """Nameplate of a two-winding transformer or regulator, kept so the export can rebuild it."""

    kva: float = Field(gt=0)
    kv_from: float = Field(gt=0, description="rated winding voltage on the from side, kV as OpenDSS states it")
    kv_to: float = Field(gt=0, description="rated winding voltage on the to side, kV as OpenDSS states it")
    conn_from: Literal["wye", "delta"] = "wye"
    conn_to: Literal["wye", "delta"] = "wye"
    r_percent: float = Field(ge=0, description="total series resistance, % on the transformer's own base")
    x_percent: float = Field(ge=0, description="leakage reactance from-to, % on the transformer's own base")


BranchKind = Literal["line", "switch", "regulator", "transformer"]


class Branch(_Strict):
    name: str
    from_bus: str
    to_bus: str
    phases: list[Phase]
    kind: BranchKind = "line"
    r_ohm: Matrix3
    x_ohm: Matrix3
    b_us: Matrix3 | None = None
    closed: bool = True
    taps: dict[Phase, float] | None = Field(
        None, description="fixed to/from voltage ratio per phase (regulators, off-nominal transformers), 1.0 = neutral"
    )
    transformer: TransformerData | None = None

    _phases = field_validator("phases")(_check_phases)

    @model_validator(mode="after")
    def _kind_fields(self) -> Branch:
        if self.kind == "regulator":
            if not self.taps:
                raise ValueError("a regulator needs taps")
            missing = [p for p in self.phases if p not in self.taps]
            if missing:
                raise ValueError(f"regulator taps miss phases {missing}")
            for p, t in self.taps.items():
                if not 0.5 < t < 1.5:
                    raise ValueError(f"tap {p}={t} is outside (0.5, 1.5)")
        if self.kind == "line" and not self.closed:
            raise ValueError("only a switch can be open (kind='switch')")
        return self


class Load(_Strict):
    name: str
    bus: str
    phases: list[Phase]
    connection: Literal["wye", "delta"] = "wye"
    kw: list[float]
    kvar: list[float]
    model: Literal["constant_power", "constant_impedance", "constant_current"] = "constant_power"

    _phases = field_validator("phases")(_check_phases)

    @model_validator(mode="after")
    def _sizes(self) -> Load:
        n = len(self.phases)
        if self.connection == "delta":
            if n == 1:
                raise ValueError("a delta load connects at least two phases")
            expected = 1 if n == 2 else 3
        else:
            expected = n
        for field in ("kw", "kvar"):
            got = len(getattr(self, field))
            if got != expected:
                raise ValueError(f"{field} has {got} values, {self.connection} on {self.phases} needs {expected}")
        return self

    def legs(self) -> list[tuple[str, ...]]:
        """The phases each kw/kvar entry sits on: single phases (wye) or phase pairs (delta)."""
        if self.connection == "wye":
            return [(p,) for p in self.phases]
        if len(self.phases) == 2:
            # legs run in cyclic order ab, bc, ca: the pair {a, c} is the leg c-a
            return [("c", "a")] if self.phases == ["a", "c"] else [tuple(self.phases)]
        return [("a", "b"), ("b", "c"), ("c", "a")]


class Capacitor(_Strict):
    name: str
    bus: str
    phases: list[Phase]
    kvar: list[float] = Field(description="per phase, at 1.0 pu of the bus base voltage")

    _phases = field_validator("phases")(_check_phases)

    @model_validator(mode="after")
    def _sizes(self) -> Capacitor:
        if len(self.kvar) != len(self.phases):
            raise ValueError(f"kvar has {len(self.kvar)} values for phases {self.phases}")
        return self


class PVUnit(_Strict):
    name: str
    bus: str
    phases: list[Phase]
    kva_rating: float = Field(gt=0)
    kw_available: float = Field(ge=0)

    _phases = field_validator("phases")(_check_phases)


class Feeder(_Strict):
    """A whole radial feeder. Element names are unique within their kind."""

    format_version: Literal[1] = FORMAT_VERSION
    name: str
    s_base_mva: float = Field(1.0, gt=0)
    source: Source
    buses: list[Bus]
    branches: list[Branch]
    loads: list[Load] = []
    capacitors: list[Capacitor] = []
    pvs: list[PVUnit] = []

    @model_validator(mode="after")
    def _references(self) -> Feeder:
        bus_phases = {b.name: set(b.phases) for b in self.buses}
        if len(bus_phases) != len(self.buses):
            raise ValueError("bus names repeat")
        if self.source.bus not in bus_phases:
            raise ValueError(f"source bus {self.source.bus!r} is not among the buses")
        for kind, items in (("branches", self.branches), ("loads", self.loads),
                            ("capacitors", self.capacitors), ("pvs", self.pvs)):
            names = [i.name for i in items]
            if len(set(names)) != len(names):
                dup = next(n for n in names if names.count(n) > 1)
                raise ValueError(f"{kind}: name {dup!r} repeats")
        for i, br in enumerate(self.branches):
            for end in ("from_bus", "to_bus"):
                bus = getattr(br, end)
                if bus not in bus_phases:
                    raise ValueError(f"branches.{i}.{end}: unknown bus {bus!r}")
                if not set(br.phases) <= bus_phases[bus]:
                    raise ValueError(f"branches.{i}.phases: {br.phases} not all on bus {bus!r}")
        for kind, items in (("loads", self.loads), ("capacitors", self.capacitors), ("pvs", self.pvs)):
            for i, el in enumerate(items):
                if el.bus not in bus_phases:
                    raise ValueError(f"{kind}.{i}.bus: unknown bus {el.bus!r}")
                if not set(el.phases) <= bus_phases[el.bus]:
                    raise ValueError(f"{kind}.{i}.phases: {el.phases} not all on bus {el.bus!r}")
        return self

    # convenience lookups -------------------------------------------------------------------
    def bus(self, name: str) -> Bus:
        for b in self.buses:
            if b.name == name:
                return b
        raise KeyError(name)

    def pv_phase_order(self, buses: Iterable[str] | None = None) -> tuple[tuple[str, str], ...]:
        """``(pv, phase)`` of every PV phase on ``buses`` (default: all): units in file order, phases as listed.

        The one definition of the PV-phase order: the coordinator pins it in an area's configuration,
        the agent's model must give exactly this order (checked by name), and LocalUpdate.pv and
        FinalSetpoints follow it.
        """
        keep = None if buses is None else set(buses)
        return tuple((pv.name, ph) for pv in self.pvs if keep is None or pv.bus in keep for ph in pv.phases)

    def with_pvs(self, pvs: list[PVUnit]) -> Feeder:
        """A copy of this feeder whose PV units are ``pvs`` (validated against the buses)."""
        return Feeder.model_validate({**self.model_dump(), "pvs": [p.model_dump() for p in pvs]})


def load_feeder(path: str | Path) -> Feeder:
    """Read a feeder JSON file; any problem raises FeederFormatError with one line naming file and field."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise FeederFormatError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise FeederFormatError(f"{path}: not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    if isinstance(data, dict) and data.get("format_version", FORMAT_VERSION) != FORMAT_VERSION:
        raise FeederFormatError(
            f"{path}: format_version: this extods reads version {FORMAT_VERSION} (value {data.get('format_version')!r})"
        )
    try:
        return Feeder.model_validate(data)
    except ValidationError as exc:
        raise FeederFormatError(f"{path}: {describe_validation_error(exc)}") from None


def save_feeder(feeder: Feeder, path: str | Path) -> None:
    """Write a feeder as indented JSON (stable key order, so diffs of regenerated files stay small)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(feeder.model_dump(mode="json"), indent=1) + "\n", encoding="utf-8")
