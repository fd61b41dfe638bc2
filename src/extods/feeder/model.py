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

import gzip
import json
import zlib
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from extods.errors import ExtodsError
from extods.errors.validation import describe_validation_error

Phase = Literal["a", "b", "c"]
PHASES: tuple[Phase, Phase, Phase] = ("a", "b", "c")
PHASE_INDEX: dict[str, int] = {"a": 0, "b": 1, "c": 2}
#: the newest version (``FORMAT_VERSIONS`` all load); save_feeder writes the oldest one that holds the feeder
FORMAT_VERSION = 3
FORMAT_VERSIONS = (1, 2, 3)
#: the source voltages (pu, exclusive) a feeder file holds
SOURCE_V_PU_RANGE = (0.5, 1.5)

Matrix3 = Annotated[list[Annotated[list[float], Field(min_length=3, max_length=3)]], Field(min_length=3, max_length=3)]


class FeederFormatError(ExtodsError, ValueError):
    """A feeder file that cannot be loaded; the message is one line naming file, field and value."""


def _check_phases(phases: list[str]) -> list[str]:
    if not phases:
        raise ValueError("must name at least one phase")
    if len(phases) == 1:  # most entries of a large feeder (one-phase laterals, secondaries): nothing to sort
        return phases
    if len(set(phases)) != len(phases):
        raise ValueError(f"repeats a phase: {phases}")
    return sorted(phases, key=PHASE_INDEX.__getitem__)


class _Strict(BaseModel):
    # NaN and infinities are refused in every number (Python's json reads NaN, Infinity): a NaN load would
    # otherwise reach the power flow (all voltages NaN) or the solver (a traceback) instead of one line here
    model_config = ConfigDict(extra="forbid", frozen=False, allow_inf_nan=False)


class Source(_Strict):
    """The substation: the slack bus and its voltage magnitude (same on every phase)."""

    bus: str
    v_pu: float = Field(1.0, gt=SOURCE_V_PU_RANGE[0], lt=SOURCE_V_PU_RANGE[1])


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
    units: list[TransformerUnit] | None = Field(
        None, description="the OpenDSS units as the engine has them (version 2; export writes these when present)"
    )


class TransformerWinding(_Strict):
    """One winding of an OpenDSS transformer unit, as the engine states it (format version 2)."""

    end: Literal["from", "to", "tertiary"] = Field(
        description="the bus this winding connects: the branch's from or to bus, or the to bus of its mutual branch"
    )
    nodes: list[int] = Field(min_length=1, description="OpenDSS node per conductor (0 = ground), e.g. [1, 0]")
    conn: Literal["wye", "delta"] = "wye"
    kv: float = Field(gt=0, description="rated winding voltage, kV as OpenDSS states it")
    kva: float = Field(gt=0)
    r_percent: float = Field(ge=0)
    tap: float = Field(1.0, gt=0)
    rneut_ohm: float | None = Field(None, description="wye neutral to ground through this resistance (OpenDSS Rneut)")
    xneut_ohm: float | None = Field(None, description="and this reactance (OpenDSS Xneut); None: as OpenDSS's default")


class TransformerUnit(_Strict):
    """One OpenDSS transformer of a branch: kept so the export rebuilds the exact connection (version 2).

    ``x_percent`` is ``[xhl]`` for two windings and ``[xhl, xht, xlt]`` for three.
    """

    name: str
    phases: int = Field(ge=1, le=3)
    windings: list[TransformerWinding] = Field(min_length=2, max_length=3)
    x_percent: list[float] = Field(min_length=1, max_length=3)
    ppm_antifloat: float = Field(1.0, ge=0)

    @model_validator(mode="after")
    def _sizes(self) -> TransformerUnit:
        want = 1 if len(self.windings) == 2 else 3
        if len(self.x_percent) != want:
            raise ValueError(f"x_percent has {len(self.x_percent)} values, {len(self.windings)} windings need {want}")
        for w in self.windings:
            if len(w.nodes) != self.phases + 1 and not (w.conn == "delta" and len(w.nodes) == self.phases):
                raise ValueError(f"a winding on {self.phases} phase(s) lists {len(w.nodes)} nodes ({w.nodes})")
        return self


class MutualImpedance(_Strict):
    """The impedance a three-winding transformer's branch shares with its twin to the tertiary's bus (v2).

    ``r_ohm``/``x_ohm``: volts on this branch's to-phases per ampere of ``branch``'s phases (3x3, rows this
    branch's phases, columns the other's).
    """

    branch: str
    r_ohm: Matrix3
    x_ohm: Matrix3


class RegulatorControl(_Strict):
    """A regulator's own control (OpenDSS RegControl) over one tap changer: the phases it moves together.

    Volts are on the PT's secondary (``vreg_v`` 120: 1.0 pu at a 120 V PT base); the tap is the regulator's
    winding-2 tap in pu, moving in ``tap_steps`` steps between ``tap_min_pu`` and ``tap_max_pu``. Held in the
    feeder file so that ``[operation] devices = "own-controls"`` can let OpenDSS move the taps.
    """

    phases: list[Phase] = Field(min_length=1, description="the phases whose tap this control moves (ganged)")
    vreg_v: float = Field(gt=0, description="voltage setting, V on the PT secondary")
    band_v: float = Field(gt=0, description="bandwidth, V on the PT secondary")
    pt_ratio: float = Field(gt=0)
    ct_primary_a: float = Field(gt=0, description="CT primary rating, A (the line-drop compensator's base)")
    r_v: float = Field(0.0, description="line-drop compensator R setting, V")
    x_v: float = Field(0.0, description="line-drop compensator X setting, V")
    delay_s: float = Field(15.0, ge=0, description="time delay before the first tap change, s")
    pt_phase: int = Field(1, ge=1, le=3, description="the unit's phase conductor the PT reads (1 = its first)")
    tap_min_pu: float = Field(0.9, gt=0)
    tap_max_pu: float = Field(1.1, gt=0)
    tap_steps: int = Field(32, ge=1, description="tap positions between tap_min_pu and tap_max_pu")

    _phases = field_validator("phases")(_check_phases)

    @property
    def tap_step_pu(self) -> float:
        return (self.tap_max_pu - self.tap_min_pu) / self.tap_steps


BranchKind = Literal["line", "switch", "regulator", "transformer", "reactor"]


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
    from_phases: list[Phase] | None = Field(
        None, description="phases at from_bus when they differ from ``phases`` (those at to_bus); version 2"
    )
    coupling: list[list[float]] | None = Field(
        None,
        description="ideal voltage relation V_to = N V_from in pu, rows ``phases``, columns ``from_phases``; version 2",
    )

    mutual: MutualImpedance | None = Field(
        None, description="three-winding transformers with windings on three buses: the shared impedance; v2"
    )
    controls: list[RegulatorControl] | None = Field(
        None, description="a regulator's own tap controls (one per tap changer), as the imported model set them"
    )

    _phases = field_validator("phases")(_check_phases)

    @field_validator("from_phases")
    @classmethod
    def _from_phases(cls, v: list[str] | None) -> list[str] | None:
        return None if v is None else _check_phases(v)

    def phases_from(self) -> list[str]:
        """The phases at the from bus (``from_phases``, else ``phases``)."""
        return list(self.from_phases) if self.from_phases is not None else list(self.phases)

    @model_validator(mode="after")
    def _kind_fields(self) -> Branch:
        if self.coupling is not None:
            if self.kind != "transformer":
                raise ValueError("only a transformer has a coupling matrix")
            cols = len(self.phases_from())
            if len(self.coupling) != len(self.phases) or any(len(r) != cols for r in self.coupling):
                raise ValueError(f"coupling must be {len(self.phases)}x{cols} (phases x from_phases)")
            if self.taps:
                raise ValueError("a transformer with a coupling holds its ratio there, not in taps")
        if self.mutual is not None and self.coupling is None:
            raise ValueError("only a coupled transformer has a mutual impedance")
        if self.coupling is None and self.from_phases is not None and self.from_phases != self.phases:
            raise ValueError("from_phases differ from phases: a coupling matrix must say how they connect")
        if self.kind == "regulator":
            if not self.taps:
                raise ValueError("a regulator needs taps")
            missing = [p for p in self.phases if p not in self.taps]
            if missing:
                raise ValueError(f"regulator taps miss phases {missing}")
            for p, t in self.taps.items():
                if not 0.5 < t < 1.5:
                    raise ValueError(f"tap {p}={t} is outside (0.5, 1.5)")
        if self.controls:
            if self.kind != "regulator":
                raise ValueError("only a regulator has tap controls")
            moved = [p for c in self.controls for p in c.phases]
            if len(set(moved)) != len(moved) or not set(moved) <= set(self.phases):
                raise ValueError(f"controls move phases {moved}: each of the regulator's phases at most once")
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
    vmin_pu: float | None = Field(
        None, gt=0, description="below this |V| OpenDSS runs the load as constant impedance (its default 0.95)"
    )
    vmax_pu: float | None = Field(
        None, gt=0, description="above this |V| OpenDSS runs the load as constant impedance (its default 1.05)"
    )
    vlow_pu: float | None = Field(
        None,
        gt=0,
        description="below this |V| OpenDSS runs the load as its rated constant impedance (its default 0.5)",
    )
    daily: str | None = Field(None, description="name of the feeder's load shape for daily studies (version 3)")
    yearly: str | None = Field(None, description="load shape for yearly studies (version 3)")
    duty: str | None = Field(None, description="load shape for duty-cycle studies (version 3)")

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


class CapacitorControl(_Strict):
    """A capacitor's own switching control (OpenDSS CapControl), as the imported model set it.

    ``element``/``terminal``: the feeder branch it monitors and which end (1: its from bus, 2: its to bus);
    settings in OpenDSS's units for ``mode``: V on the PT secondary (voltage), kvar of the monitored terminal,
    summed over its phases (kvar), A on the CT secondary (current). ``kvar_rated`` is the bank's kvar per phase
    at 1.0 pu of the bus base with every step in service (``Capacitor.kvar`` is the solved base case's, 0 for
    a bank that was switched off). Used only with ``[operation] devices = "own-controls"``.
    """

    mode: Literal["voltage", "kvar", "current"]
    element: str = Field(description="the branch whose terminal the control measures")
    terminal: int = Field(1, ge=1, le=2)
    on_setting: float
    off_setting: float
    pt_ratio: float = Field(60.0, gt=0)
    ct_ratio: float = Field(60.0, gt=0)
    delay_s: float = Field(15.0, ge=0)
    delay_off_s: float = Field(15.0, ge=0)
    voltage_override: bool = False
    v_min_v: float = Field(115.0, ge=0)
    v_max_v: float = Field(126.0, ge=0)
    pt_phase: int = Field(1, ge=1, le=3)
    ct_phase: int = Field(1, ge=1, le=3)
    kvar_rated: list[float] = Field(description="per phase, at 1.0 pu of the bus base, every step in service")


class Capacitor(_Strict):
    name: str
    bus: str
    phases: list[Phase]
    kvar: list[float] = Field(description="per phase, at 1.0 pu of the bus base voltage")
    control: CapacitorControl | None = Field(None, description="its own switching control (optional)")

    _phases = field_validator("phases")(_check_phases)

    @model_validator(mode="after")
    def _sizes(self) -> Capacitor:
        if len(self.kvar) != len(self.phases):
            raise ValueError(f"kvar has {len(self.kvar)} values for phases {self.phases}")
        if self.control is not None and len(self.control.kvar_rated) != len(self.phases):
            raise ValueError(f"control.kvar_rated has {len(self.control.kvar_rated)} values for phases {self.phases}")
        return self


class PVUnit(_Strict):
    name: str
    bus: str
    phases: list[Phase]
    kva_rating: float = Field(gt=0)
    kw_available: float = Field(ge=0)
    pf: float | None = Field(None, ge=-1.0, le=1.0, description="the power factor OpenDSS runs the unit at "
                             "(negative: it absorbs reactive power; None: 1); `extods powerflow --pv model` uses it")
    daily: str | None = Field(None, description="load shape multiplying kw_available, daily studies (version 3)")
    yearly: str | None = Field(None, description="load shape multiplying kw_available, yearly studies (version 3)")
    duty: str | None = Field(None, description="load shape multiplying kw_available, duty studies (version 3)")

    _phases = field_validator("phases")(_check_phases)

    @field_validator("pf")
    @classmethod
    def _pf_nonzero(cls, value: float | None) -> float | None:
        if value is not None and abs(value) < 1e-6:
            raise ValueError("a power factor must not be 0")
        return value


class Reactor(_Strict):
    """A shunt reactor (wye, grounded): a constant impedance drawing ``kw``/``kvar`` per phase at 1.0 pu."""

    name: str
    bus: str
    phases: list[Phase]
    kw: list[float] = Field(description="per phase, drawn at 1.0 pu of the bus base voltage")
    kvar: list[float] = Field(description="per phase, drawn at 1.0 pu of the bus base voltage (positive)")

    _phases = field_validator("phases")(_check_phases)

    @model_validator(mode="after")
    def _sizes(self) -> Reactor:
        for fld in ("kw", "kvar"):
            if len(getattr(self, fld)) != len(self.phases):
                raise ValueError(f"{fld} has {len(getattr(self, fld))} values for phases {self.phases}")
        return self


class LoadShape(_Strict):
    """An OpenDSS Loadshape: multipliers over time (format version 3).

    Points are either at a fixed interval (``interval_s``; OpenDSS's point ``i`` applies at time
    ``(i + 1) * interval``) or at the hours in ``hour`` (linear interpolation between them). ``qmult``
    multiplies reactive power (absent: ``mult`` does). With ``use_actual`` the values are kW (kvar) of the
    element, not multipliers. The shape repeats after its last point.
    """

    name: str
    interval_s: float | None = Field(None, gt=0, description="fixed interval between points, seconds")
    hour: list[float] | None = Field(None, description="the hour of each point (variable interval)")
    mult: list[float] = Field(min_length=1)
    qmult: list[float] | None = None
    use_actual: bool = False

    @model_validator(mode="after")
    def _sizes(self) -> LoadShape:
        if (self.interval_s is None) == (self.hour is None):
            raise ValueError("a load shape needs exactly one of interval_s and hour")
        n = len(self.mult)
        if self.qmult is not None and len(self.qmult) != n:
            raise ValueError(f"qmult has {len(self.qmult)} points, mult {n}")
        if self.hour is not None:
            if len(self.hour) != n:
                raise ValueError(f"hour has {len(self.hour)} points, mult {n}")
            if any(b <= a for a, b in zip(self.hour, self.hour[1:], strict=False)):
                raise ValueError("hour must increase")
        return self

    @property
    def duration_h(self) -> float:
        """The time after which the shape repeats, hours."""
        if self.interval_s is not None:
            return len(self.mult) * self.interval_s / 3600.0
        assert self.hour is not None
        return self.hour[-1]


#: per feeder object (by id, checked against its bus list): name -> Bus, for Feeder.bus
_BUS_INDEX: dict[int, tuple[list[Bus], dict[str, Bus]]] = {}


class Feeder(_Strict):
    """A whole radial feeder. Element names are unique within their kind."""

    format_version: Literal[1, 2, 3] = FORMAT_VERSION
    name: str
    s_base_mva: float = Field(1.0, gt=0)
    source: Source
    buses: list[Bus]
    branches: list[Branch]
    loads: list[Load] = []
    capacitors: list[Capacitor] = []
    pvs: list[PVUnit] = []
    reactors: list[Reactor] = []
    loadshapes: list[LoadShape] = []

    @model_validator(mode="after")
    def _references(self) -> Feeder:
        bus_phases = {b.name: set(b.phases) for b in self.buses}
        if len(bus_phases) != len(self.buses):
            raise ValueError("bus names repeat")
        if self.source.bus not in bus_phases:
            raise ValueError(f"source bus {self.source.bus!r} is not among the buses")
        for kind, items in (("branches", self.branches), ("loads", self.loads),
                            ("capacitors", self.capacitors), ("pvs", self.pvs), ("reactors", self.reactors)):
            names = [i.name for i in items]
            if len(set(names)) != len(names):
                dup = next(n for n in names if names.count(n) > 1)
                raise ValueError(f"{kind}: name {dup!r} repeats")
        for i, br in enumerate(self.branches):
            for end, field, phases in (("from_bus", "from_phases", br.phases_from()), ("to_bus", "phases", br.phases)):
                bus = getattr(br, end)
                if bus not in bus_phases:
                    raise ValueError(f"branches.{i}.{end}: unknown bus {bus!r}")
                if not set(phases) <= bus_phases[bus]:
                    raise ValueError(f"branches.{i}.{field}: {phases} not all on bus {bus!r}")
            if self.format_version < 2 and _uses_version_2(br):
                raise ValueError(
                    f"branches.{i}: from_phases, coupling, mutual and transformer units need format_version 2"
                )
        by_name = {br.name: br for br in self.branches}
        for i, br in enumerate(self.branches):
            if br.mutual is not None:
                other = by_name.get(br.mutual.branch)
                if other is None or other.from_bus != br.from_bus or other.mutual is None:
                    raise ValueError(
                        f"branches.{i}.mutual.branch: {br.mutual.branch!r} must be a coupled branch from the same "
                        "bus that names this one back"
                    )
        for kind, items in (("loads", self.loads), ("capacitors", self.capacitors), ("pvs", self.pvs),
                            ("reactors", self.reactors)):
            for i, el in enumerate(items):
                if el.bus not in bus_phases:
                    raise ValueError(f"{kind}.{i}.bus: unknown bus {el.bus!r}")
                if not set(el.phases) <= bus_phases[el.bus]:
                    raise ValueError(f"{kind}.{i}.phases: {el.phases} not all on bus {el.bus!r}")
        shapes = {s.name for s in self.loadshapes}
        if len(shapes) != len(self.loadshapes):
            raise ValueError("loadshapes: a name repeats")
        for kind, items in (("loads", self.loads), ("pvs", self.pvs)):
            for i, el in enumerate(items):
                for key in SHAPE_KEYS:
                    ref = getattr(el, key)
                    if ref is not None and ref not in shapes:
                        raise ValueError(f"{kind}.{i}.{key}: unknown load shape {ref!r}")
        if self.format_version < 3 and _uses_version_3(self):
            raise ValueError("loadshapes and daily/yearly/duty need format_version 3")
        return self

    # convenience lookups -------------------------------------------------------------------
    def bus(self, name: str) -> Bus:
        """The bus named ``name`` (a dict lookup: feeders of thousands of buses call this per branch)."""
        entry = _BUS_INDEX.get(id(self))
        if entry is None or entry[0] is not self.buses or len(entry[1]) != len(self.buses):
            if len(_BUS_INDEX) > 64:
                _BUS_INDEX.clear()
            entry = _BUS_INDEX[id(self)] = (self.buses, {b.name: b for b in self.buses})
        bus = entry[1].get(name)
        if bus is None or bus.name != name:
            bus = next((b for b in self.buses if b.name == name), None)
            if bus is None:
                raise KeyError(name)
            _BUS_INDEX.pop(id(self), None)
        return bus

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


def _uses_version_2(br: Branch) -> bool:
    return (
        br.from_phases is not None
        or br.coupling is not None
        or br.mutual is not None
        or bool(br.transformer and br.transformer.units)
    )


#: the load-shape references of a load or PV unit (version 3)
SHAPE_KEYS = ("daily", "yearly", "duty")


def _uses_version_3(feeder: Feeder) -> bool:
    return bool(feeder.loadshapes) or any(
        getattr(el, key) is not None for el in (*feeder.loads, *feeder.pvs) for key in SHAPE_KEYS
    )


def required_version(feeder: Feeder) -> int:
    """The oldest format version that holds ``feeder``: 3 with load shapes, 2 with a version-2 branch, else 1."""
    if _uses_version_3(feeder):
        return 3
    return 2 if any(_uses_version_2(br) for br in feeder.branches) else 1


def is_gzip_path(path: str | Path) -> bool:
    """True for a feeder file written gzip-compressed (its name ends in ``.gz``, as ``ieee9500.json.gz``)."""
    return Path(path).name.lower().endswith(".gz")


def _read_feeder_text(path: Path) -> str:
    """The file's JSON text; a ``.gz`` file is decompressed first (one-line FeederFormatError on failure)."""
    try:
        data = path.read_bytes()
        if is_gzip_path(path):
            data = gzip.decompress(data)
    except OSError as exc:
        if exc.strerror is None:  # gzip's own errors carry no strerror: "Not a gzipped file (b'{\n')"
            raise FeederFormatError(f"{path}: not gzip data ({exc})") from None
        raise FeederFormatError(f"{path}: cannot read ({exc.strerror})") from None
    except (EOFError, zlib.error) as exc:
        raise FeederFormatError(f"{path}: damaged gzip data ({exc})") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise FeederFormatError(f"{path}: not UTF-8 text") from None


def load_feeder(path: str | Path) -> Feeder:
    """Read a feeder JSON file (``.json``, or gzip-compressed ``.json.gz``); any problem raises
    FeederFormatError with one line naming file and field."""
    path = Path(path)
    text = _read_feeder_text(path)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise FeederFormatError(f"{path}: not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    if isinstance(data, dict) and data.get("format_version", FORMAT_VERSION) not in FORMAT_VERSIONS:
        raise FeederFormatError(
            f"{path}: format_version: this extods reads versions {', '.join(map(str, FORMAT_VERSIONS))} "
            f"(value {data.get('format_version')!r})"
        )
    try:
        return Feeder.model_validate(data)
    except ValidationError as exc:
        raise FeederFormatError(f"{path}: {describe_validation_error(exc)}") from None


def save_feeder(feeder: Feeder, path: str | Path) -> None:
    """Write a feeder as indented JSON (stable key order, so diffs of regenerated files stay small); a
    ``path`` ending in ``.gz`` is written gzip-compressed, byte for byte the same on every run.

    The file states the oldest format version that holds it, and leaves out version-2 fields that are
    unset, so a feeder without them is a version-1 file older readers still load.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = feeder.model_dump(mode="json")
    data["format_version"] = required_version(feeder)
    for br in data["branches"]:
        for key in ("from_phases", "coupling", "mutual", "controls"):
            if br.get(key) is None:
                br.pop(key, None)
        if br.get("transformer") and br["transformer"].get("units") is None:
            br["transformer"].pop("units", None)
        for unit in (br.get("transformer") or {}).get("units") or []:
            for w in unit["windings"]:
                for key in ("rneut_ohm", "xneut_ohm"):
                    if w.get(key) is None:
                        w.pop(key, None)
    for cap in data.get("capacitors", []):
        if cap.get("control") is None:
            cap.pop("control", None)
    data = _prune(data)
    text = json.dumps(data, indent=1) + "\n"
    if is_gzip_path(path):
        # mtime=0 and no file name in the header: regenerating the file gives the same bytes
        path.write_bytes(gzip.compress(text.encode("utf-8"), compresslevel=9, mtime=0))
    else:
        path.write_text(text, encoding="utf-8")


#: optional fields of loads and the reactor list, added after version 1 and read by version 1 too: left out
#: of a file while unset, so the files of feeders without them stay as they were
_OPTIONAL_FIELDS = {"vmin_pu", "vmax_pu", "vlow_pu", "daily", "yearly", "duty", "interval_s", "hour", "qmult", "pf"}
_OPTIONAL_LISTS = {"reactors", "loadshapes"}


def _prune(data: dict) -> dict:
    for key in _OPTIONAL_LISTS:
        if data.get(key) == []:
            del data[key]
    for value in data.values():
        if isinstance(value, list):
            for item in value:
                if isinstance(item, dict):
                    for key in _OPTIONAL_FIELDS & item.keys():
                        if item[key] is None:
                            del item[key]
    return data
