"""Import an OpenDSS model into the extods feeder format.

OpenDSS itself compiles and solves the model; every element is then read back FROM THE ENGINE (never by
parsing the DSS text), so line codes, geometries, units, ``like=`` and in-line RPN math are all handled
the way OpenDSS handles them:

- lines: the series impedance and shunt admittance come from the element's primitive admittance matrix
  (for a two-terminal line ``Y12 = -Y_series`` and ``Y11 + Y12 = Y_shunt / 2``);
- transformers: the nameplate; the ones a RegControl drives become regulators with the per-phase ratio the
  control settled to in the solved base case (a disabled RegControl also marks a regulator, at its fixed
  tap: that is how the export writes regulators);
- loads, capacitors, PV systems and generators: the element's own ratings, rescaled to the bus base voltage.

Branches are then oriented away from the source. Anything the format cannot hold is either a one-line
DssImportError naming the element, or a documented approximation announced with a DssImportWarning.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import networkx as nx
import numpy as np
from pydantic import ValidationError

from extods.feeder.dss_script import run_snapshot
from extods.feeder.dss_solve import MAX_CONTROL_ITER, dss_call, dss_engine
from extods.feeder.dss_transformers import (
    CoupledBank,
    bank_name,
    coupled_branch,
    is_plain,
    merge_banks,
    read_unit,
    tertiary_name,
)
from extods.feeder.model import (
    PHASE_INDEX,
    PHASES,
    SHAPE_KEYS,
    Branch,
    Bus,
    Capacitor,
    Feeder,
    Load,
    LoadShape,
    PVUnit,
    Reactor,
    Source,
    TransformerData,
    required_version,
)

SQRT3 = math.sqrt(3.0)

# Element classes that do not change a snapshot power flow once it is solved (meters, protection, and
# controls whose effect, like a capacitor's switched state, is read from the solved engine).
_PASSIVE_CLASSES = {"energymeter", "monitor", "sensor", "fuse", "recloser", "relay", "swtcontrol", "capcontrol"}
# Controls of PV units and storage: their effect is not carried over (exported PVs run at fixed setpoints).
_DROPPED_CONTROLS = {"invcontrol", "expcontrol", "storagecontroller", "gendispatcher", "upfccontrol"}
#: OpenDSS Generator models dispatched like PV units: constant kW/kvar (1), current-limited inverter (7)
DISPATCHABLE_GENERATOR_MODELS = {1, 7}
_LOAD_MODELS = {1: "constant_power", 2: "constant_impedance", 5: "constant_current"}
_LOAD_EXPONENT = {"constant_power": 0, "constant_current": 1, "constant_impedance": 2}


class DssImportError(ValueError):
    """An OpenDSS model that cannot be imported; the message is one line naming the file and element."""


class DssImportWarning(UserWarning):
    """An approximation the importer made (the message says which element and what was approximated)."""


def _sig(x: float) -> float:
    """Round to 10 significant digits, so regenerated feeder files do not differ in float noise."""
    return float(f"{x:.10g}")


def _sig6(x: float) -> float:
    """Round to 6 significant digits (load-shape points: the committed files stay small)."""
    return float(f"{x:.6g}") + 0.0


def _matrix(m: np.ndarray) -> list[list[float]]:
    return [[_sig(float(v)) + 0.0 for v in row] for row in m]


@dataclass
class _Winding:
    kv: float
    kva: float
    r_percent: float
    delta: bool
    tap: float


@dataclass
class _RawBranch:
    """A branch as read from the engine, before merging and orientation (bus1/bus2 in DSS order)."""

    name: str
    bus1: str
    bus2: str
    phases: list[str]
    kind: str
    closed: bool = True
    z_ohm: np.ndarray | None = None  # 3x3 complex (lines)
    b_s: np.ndarray | None = None  # 3x3 total shunt susceptance, S (lines)
    w1: _Winding | None = None
    w2: _Winding | None = None
    x_percent: float = 0.0
    unit_phases: int = 0  # phases of the OpenDSS transformer object(s)
    taps: dict[str, float] = field(default_factory=dict)  # per phase: winding-2 tap / winding-1 tap
    members: list[str] = field(default_factory=list)
    coupled: CoupledBank | None = None  # a transformer held as an admittance (dss_transformers)


@dataclass
class _Raw:
    """Everything read from the engine."""

    master: Path
    circuit: str
    source_bus: str = ""
    source_v_pu: float = 1.0
    bus_kv_ln: dict[str, float] = field(default_factory=dict)
    bus_phases: dict[str, list[str]] = field(default_factory=dict)
    bus_xy: dict[str, tuple[float, float]] = field(default_factory=dict)
    branches: list[_RawBranch] = field(default_factory=list)
    loads: list[Load] = field(default_factory=list)
    capacitors: list[Capacitor] = field(default_factory=list)
    pvs: list[PVUnit] = field(default_factory=list)
    reactors: list[Reactor] = field(default_factory=list)
    coupled: list[CoupledBank] = field(default_factory=list)
    loadshapes: dict[str, LoadShape] = field(default_factory=dict)  # the ones loads and PV units reference


def _bus_of(spec: str) -> str:
    return spec.split(".", 1)[0].lower()


def _terminals(dss: Any) -> list[list[int]]:
    """Node numbers of each terminal of the active element, conductor by conductor."""
    nodes = list(dss.CktElement.NodeOrder())
    nc = dss.CktElement.NumConductors()
    return [nodes[i : i + nc] for i in range(0, len(nodes), nc)]


def _yprim(dss: Any) -> np.ndarray:
    flat = np.asarray(dss.CktElement.YPrim(), dtype=float)
    y = flat[0::2] + 1j * flat[1::2]
    n = math.isqrt(y.size)
    return y.reshape(n, n)


def import_dss(
    master: str | Path,
    *,
    open_switches: Sequence[str] = (),
    name: str | None = None,
    bus_coords: str | Path | None = None,
) -> Feeder:
    """Compile and solve ``master`` in OpenDSS and return it as an extods Feeder.

    ``open_switches`` names lines (``"sw7"``, case-insensitive) to open before the solve, as a run script
    would; open lines become ``kind="switch", closed=False``. ``bus_coords`` is an optional OpenDSS
    BusCoords file (``bus, x, y``) for models whose coordinates are loaded by a separate run script.
    ``name`` defaults to the circuit's name. Raises DssImportError; approximations are announced with
    DssImportWarning (see docs/feeder-format.md).
    """
    master = Path(master)
    if not master.is_file():
        raise DssImportError(f"{master}: no such file")
    with dss_engine() as dss:
        raw = _read_engine(dss, master, open_switches, bus_coords)
    return _build(raw, name or raw.circuit)


# --- reading the engine --------------------------------------------------------------------------------


def _read_engine(dss: Any, master: Path, open_switches: Sequence[str], bus_coords: str | Path | None) -> _Raw:
    def fail(msg: str) -> DssImportError:
        return DssImportError(f"{master}: OpenDSS: {msg}")

    def run(cmd: str) -> None:
        dss_call(fail, lambda: dss.Text.Command(cmd))

    script = run_snapshot(dss, master, run)
    if script.study is not None:
        warnings.warn(
            f"{master}: the snapshot is the state before {script.study!r}; that study and the "
            f"{len(script.skipped)} command(s) from there on are not run",
            DssImportWarning,
            stacklevel=3,
        )
    if dss.Circuit.NumBuses() == 0:
        raise DssImportError(f"{master}: defines no circuit")
    if bus_coords is not None:
        if not Path(bus_coords).is_file():
            raise DssImportError(f"{bus_coords}: no such file (bus coordinates)")
        run(f'BusCoords "{Path(bus_coords).resolve()}"')
    run(f"Set MaxControlIter={max(MAX_CONTROL_ITER, dss.Solution.MaxControlIterations())}")
    lines = {n.lower() for n in dss.Lines.AllNames()}
    for sw in open_switches:
        if sw.lower() not in lines:
            raise DssImportError(f"{master}: open_switches: there is no line named {sw!r}")
        run(f"Open Line.{sw.lower()} 1")
    dss_call(fail, dss.Solution.Solve)
    if not dss.Solution.Converged():
        raise DssImportError(f"{master}: OpenDSS power flow of the base case did not converge")

    raw = _Raw(master=master, circuit=dss.Circuit.Name())
    for bus in dss.Circuit.AllBusNames():
        dss.Circuit.SetActiveBus(bus)
        bus = bus.lower()
        raw.bus_kv_ln[bus] = float(dss.Bus.kVBase())
        raw.bus_phases[bus] = [PHASES[n - 1] for n in sorted(dss.Bus.Nodes()) if 1 <= n <= 3]
        if dss.Bus.Coorddefined():
            raw.bus_xy[bus] = (float(dss.Bus.X()), float(dss.Bus.Y()))

    by_class: dict[str, list[str]] = {}
    for full in dss.Circuit.AllElementNames():
        cls, _, elem = full.partition(".")
        by_class.setdefault(cls.lower(), []).append(elem.lower())

    # a transformer with a RegControl is a regulator, even if the control is disabled (as in our exports)
    regulated = set()
    for ctl in by_class.pop("regcontrol", []):
        dss.RegControls.Name(ctl)
        regulated.add(dss.RegControls.Transformer().lower())

    reader = _Reader(dss, raw)
    for cls, elems in by_class.items():
        for elem in elems:
            dss.Circuit.SetActiveElement(f"{cls}.{elem}")
            if not dss.CktElement.Enabled():
                continue
            try:
                _read_element(reader, cls, elem, elem in regulated)
            except ValidationError as exc:
                first = exc.errors()[0]
                raise DssImportError(f"{master}: {cls}.{elem}: {first['msg']}") from None
    if not raw.source_bus:
        raise DssImportError(f"{master}: no enabled Vsource")
    reader.reread_open_lines()
    return raw


def _read_element(reader: _Reader, cls: str, elem: str, regulated: bool) -> None:
    """Dispatch one enabled element (already active in the engine) to its reader."""
    master = reader.raw.master
    if cls == "vsource":
        reader.vsource(elem)
    elif cls == "line":
        reader.line(elem)
    elif cls == "transformer":
        reader.transformer(elem, regulated)
        reader.magnetizing(elem)
    elif cls == "load":
        reader.load(elem)
    elif cls == "capacitor":
        reader.capacitor(elem)
    elif cls == "reactor":
        reader.reactor(elem)
    elif cls == "pvsystem":
        reader.pv(cls, elem)
    elif cls == "generator":
        reader.generator(elem)
    elif cls == "storage":
        reader.fixed_injection(cls, elem, "storage is not dispatched by the OPF")
    elif cls in _PASSIVE_CLASSES:
        return
    elif cls in _DROPPED_CONTROLS:
        warnings.warn(
            f"{master}: {cls}.{elem} ignored: exported PV units run at fixed setpoints",
            DssImportWarning,
            stacklevel=5,
        )
    else:
        raise DssImportError(f"{master}: element {cls}.{elem}: the extods feeder format has no {cls} elements")


class _Reader:
    """Reads one element at a time (already active in the engine) into ``raw``."""

    def __init__(self, dss: Any, raw: _Raw) -> None:
        self.dss = dss
        self.raw = raw
        self.open_lines: list[_RawBranch] = []

    def error(self, element: str, msg: str) -> DssImportError:
        return DssImportError(f"{self.raw.master}: {element}: {msg}")

    def warn(self, element: str, msg: str) -> None:
        warnings.warn(f"{self.raw.master}: {element}: {msg}", DssImportWarning, stacklevel=5)

    def phase_nodes(self, element: str, nodes: Iterable[int]) -> list[str]:
        nodes = list(nodes)
        if any(not 1 <= n <= 3 for n in nodes):
            raise self.error(element, f"connects to nodes {nodes}; only phase nodes 1, 2, 3 are supported")
        if len(set(nodes)) != len(nodes):
            raise self.error(element, f"connects a node twice ({nodes})")
        return [PHASES[n - 1] for n in nodes]

    # -- source --------------------------------------------------------------------------------------
    def vsource(self, elem: str) -> None:
        dss = self.dss
        element = f"vsource.{elem}"
        if self.raw.source_bus:
            raise self.error(element, f"a second source (after the one at {self.raw.source_bus!r})")
        dss.Vsources.Name(elem)
        nph = dss.Vsources.Phases()
        terms = _terminals(dss)
        if len(terms) > 1 and any(terms[1]):
            raise self.error(element, "its second terminal is not grounded")
        bus = _bus_of(dss.CktElement.BusNames()[0])
        kv_ln = self.raw.bus_kv_ln.get(bus, 0.0)
        if kv_ln <= 0:
            raise self.error(element, f"bus {bus!r} has no base voltage (Set VoltageBases / CalcVoltageBases)")
        self.raw.source_bus = bus
        if nph == 3:
            self.raw.source_v_pu = _sig(dss.Vsources.PU() * dss.Vsources.BasekV() / (kv_ln * SQRT3))
            return
        # a one- or two-phase source: BasekV is the voltage across one phase (OpenDSS); only its phases live
        conductors = self.phase_nodes(element, terms[0][:nph])
        self.raw.bus_phases[bus] = sorted(conductors, key=PHASE_INDEX.__getitem__)
        kv_phase = dss.Vsources.BasekV() if nph == 1 else dss.Vsources.BasekV() / SQRT3
        self.raw.source_v_pu = _sig(dss.Vsources.PU() * kv_phase / kv_ln)
        self.warn(element, f"a {nph}-phase source: bus {bus!r} has phases {self.raw.bus_phases[bus]} only")

    # -- lines ---------------------------------------------------------------------------------------
    def line(self, elem: str) -> None:
        dss = self.dss
        element = f"line.{elem}"
        dss.Lines.Name(elem)
        nph = dss.CktElement.NumPhases()
        t1, t2 = _terminals(dss)
        if len(t1) != nph:
            raise self.error(element, f"has {len(t1)} conductors for {nph} phases (Kron-reduce neutrals)")
        if t1 != t2:
            raise self.error(element, f"connects nodes {t1} to different nodes {t2}")
        conductors = self.phase_nodes(element, t1)
        buses = [_bus_of(b) for b in dss.CktElement.BusNames()]
        closed = not any(dss.CktElement.IsOpen(t, 0) for t in (1, 2))
        br = _RawBranch(
            name=elem,
            bus1=buses[0],
            bus2=buses[1],
            phases=sorted(conductors, key=PHASE_INDEX.__getitem__),
            kind="switch" if (dss.Lines.IsSwitch() or not closed) else "line",
            closed=closed,
            members=conductors,  # conductor order, for the matrices
        )
        if buses[0] == buses[1]:
            raise self.error(element, f"starts and ends at bus {buses[0]!r}")
        if closed:
            self.set_line_matrices(br)
        else:
            self.open_lines.append(br)
        self.raw.branches.append(br)

    def set_line_matrices(self, br: _RawBranch) -> None:
        y = _yprim(self.dss)
        n = len(br.members)
        y11, y12 = y[:n, :n], y[:n, n:]
        try:
            z = np.linalg.inv(-y12)
        except np.linalg.LinAlgError:
            cls = "reactor" if br.kind == "reactor" else "line"
            raise self.error(f"{cls}.{br.name}", "has a singular series admittance") from None
        idx = [PHASE_INDEX[p] for p in br.members]
        br.z_ohm = np.zeros((3, 3), dtype=complex)
        br.z_ohm[np.ix_(idx, idx)] = z
        br.b_s = np.zeros((3, 3))
        br.b_s[np.ix_(idx, idx)] = 2.0 * (y11 + y12).imag

    def reread_open_lines(self) -> None:
        """Open conductors distort a line's YPrim: close the open lines, rebuild, read the true YPrim."""
        if not self.open_lines:
            return
        dss = self.dss
        for br in self.open_lines:
            dss.Lines.Name(br.name)
            for t in (1, 2):
                dss.CktElement.Close(t, 0)
        dss.Solution.BuildYMatrix(0, 0)
        for br in self.open_lines:
            dss.Lines.Name(br.name)
            self.set_line_matrices(br)

    # -- transformers --------------------------------------------------------------------------------
    def transformer(self, elem: str, regulated: bool) -> None:
        dss = self.dss
        element = f"transformer.{elem}"
        dss.Transformers.Name(elem)
        if not is_plain(dss, _terminals(dss)):
            if regulated:
                raise self.error(element, "a RegControl on a transformer other than wye-wye is not supported")
            self.raw.coupled.append(read_unit(dss, elem, lambda msg: self.error(element, msg)))
            return
        nw = dss.Transformers.NumWindings()
        if nw != 2:
            raise self.error(element, f"has {nw} windings; only two-winding transformers are supported")
        nph = dss.CktElement.NumPhases()
        terms = _terminals(dss)
        windings = []
        for w, nodes in zip((1, 2), terms, strict=True):
            dss.Transformers.Wdg(w)
            delta = bool(dss.Transformers.IsDelta())
            if delta and nph == 1:
                raise self.error(element, "a single-phase winding connected phase to phase is not supported")
            if not delta and len(nodes) > nph and nodes[nph] != 0:
                raise self.error(element, f"winding {w} has its neutral on node {nodes[nph]}, not grounded")
            windings.append(
                _Winding(
                    kv=float(dss.Transformers.kV()),
                    kva=float(dss.Transformers.kVA()),
                    r_percent=float(dss.Transformers.R()),
                    delta=delta,
                    tap=float(dss.Transformers.Tap()),
                )
            )
        n1, n2 = terms[0][:nph], terms[1][:nph]
        if n1 != n2:
            raise self.error(element, f"connects nodes {n1} to different nodes {n2}")
        if any(dss.CktElement.IsOpen(t, 0) for t in (1, 2)):
            raise self.error(element, "has an open terminal")
        conductors = self.phase_nodes(element, n1)
        w1, w2 = windings
        ratio = w2.tap / w1.tap
        buses = [_bus_of(b) for b in dss.CktElement.BusNames()]
        self.raw.branches.append(
            _RawBranch(
                name=elem,
                bus1=buses[0],
                bus2=buses[1],
                phases=sorted(conductors, key=PHASE_INDEX.__getitem__),
                kind="regulator" if regulated else "transformer",
                w1=w1,
                w2=w2,
                x_percent=float(dss.Transformers.Xhl()),
                unit_phases=nph,
                taps={p: ratio for p in conductors},
                members=[elem],
            )
        )

    # -- loads ---------------------------------------------------------------------------------------
    def load(self, elem: str) -> None:
        """A load as the engine connects it: each leg between two nodes; a leg to node 0 is phase to ground.

        OpenDSS puts kW / phases on each leg (phase to neutral for wye, phase to next phase for delta,
        leg voltage rated at kV for one-phase and delta loads, kV / sqrt3 for multi-phase wye). A leg whose
        other end is node 0 (a one-phase delta load given one node, a wye on bus.1.0) is a wye leg; a leg
        between two phases is a delta leg; wye legs form one Load, delta legs a delta Load each (all three
        legs of a bus together: one three-leg delta Load).
        """
        dss = self.dss
        element = f"load.{elem}"
        dss.Loads.Name(elem)
        nph = dss.Loads.Phases()
        nodes = _terminals(dss)[0]
        delta = bool(dss.Loads.IsDelta())
        kv = float(dss.Loads.kV())
        code = int(dss.Loads.Model())
        model = _LOAD_MODELS.get(code)
        if model is None:
            model = "constant_power"
            self.warn(element, f"load model {code} is imported as constant_power (nearest supported model)")
        if delta:
            if nph == 2:
                raise self.error(element, "two-phase delta loads are not supported")
            pairs = [(nodes[0], nodes[1])] if nph == 1 else [(nodes[i], nodes[(i + 1) % 3]) for i in range(3)]
            v_rated_kv = kv
        else:
            neutral = nodes[nph] if len(nodes) > nph else 0
            pairs = [(nodes[i], neutral) for i in range(nph)]
            v_rated_kv = kv if nph == 1 else kv / SQRT3
        bus = _bus_of(dss.CktElement.BusNames()[0])
        kv_ln = self.raw.bus_kv_ln.get(bus, 0.0)
        if kv_ln <= 0:
            raise self.error(element, f"bus {bus!r} has no base voltage")
        kw_leg = dss.Loads.kW() * dss.Solution.LoadMult() / nph
        kvar_leg = dss.Loads.kvar() * dss.Solution.LoadMult() / nph
        vmin, vmax = float(dss.Loads.Vminpu()), float(dss.Loads.Vmaxpu())
        dss.Text.Command(f"? load.{elem}.vlowpu")
        vlow = float(dss.Text.Result())
        raw_v = dss.CktElement.Voltages()
        solved_v = {n: complex(raw_v[2 * k], raw_v[2 * k + 1]) for k, n in enumerate(nodes) if n != 0}
        solved_v[0] = 0j
        leg_model: dict[str, str] = {}
        leg_limits: dict[str, tuple[float, float, float]] = {}

        def at_base(conn: str, v_base_kv: float, x: int, y: int) -> tuple[float, float]:
            """Leg power at the bus base voltage, as OpenDSS ran the leg in the solved base case.

            OpenDSS runs a constant-power or constant-current leg as the constant impedance it has at vminpu
            (vmaxpu) while the leg's solved voltage is below (above) that share of its rating; inside the
            limits the leg keeps its model and its limits are rescaled from the rating to the bus base, so the
            leg switches at the same voltage in an exported model (whose loads are rated at the bus base).
            """
            ratio = v_base_kv / v_rated_kv
            solved = abs(solved_v.get(x, 0j) - solved_v.get(y, 0j)) / (1000.0 * v_rated_kv)
            leg_model[conn] = model
            # a rating within 1 % of the base (0.277 kV on a 0.2771 kV bus) keeps its limits as written
            rescale = 1.0 if abs(ratio - 1.0) <= 0.01 or model == "constant_impedance" else ratio
            leg_limits[conn] = (vmin / rescale, vmax / rescale, vlow / rescale)
            scale = ratio ** _LOAD_EXPONENT[model]
            if model != "constant_impedance" and not vmin <= solved <= vmax:
                # below vlowpu OpenDSS uses the rated impedance, else the one the leg has at the limit
                limit = 1.0 if solved <= vlow else vmin if solved < vmin else vmax
                leg_model[conn] = "constant_impedance"
                leg_limits[conn] = (vmin, vmax, vlow)  # an impedance has no limits: kept as written
                scale = (ratio / limit) ** 2 * limit ** _LOAD_EXPONENT[model]
            return _sig(kw_leg * scale), _sig(kvar_leg * scale)

        wye: dict[str, tuple[float, float]] = {}
        legs: list[tuple[str, str, float, float]] = []
        for x, y in pairs:
            if x == y:
                self.warn(element, f"a leg connects node {x} to itself and draws nothing")
                continue
            if max(x, y) > 3:
                raise self.error(element, f"has its neutral on node {max(x, y)}, not grounded (a floating neutral)")
            if x != 0 and y != 0:
                a, b = self.phase_nodes(element, [x, y])
                legs.append((a, b, *at_base("delta", kv_ln * self.leg_factor(bus, x, y), x, y)))
            else:
                (p,) = self.phase_nodes(element, [x or y])
                if p in wye:
                    raise self.error(element, f"connects phase node {x or y} to ground twice")
                wye[p] = at_base("wye", kv_ln, x, y)
        if any(m != model for m in leg_model.values()):
            self.warn(element, f"legs rated {v_rated_kv:g} kV ran outside vminpu/vmaxpu in the solved base case: "
                      "imported as the constant impedance OpenDSS runs them as")

        def limit_or_none(v: float, default: float) -> float | None:
            return None if math.isclose(v, default, rel_tol=1e-9) else _sig(v)

        groups: list[tuple[str, list[str], list[float], list[float]]] = []
        if wye:
            phases = sorted(wye, key=PHASE_INDEX.__getitem__)
            groups.append(("wye", phases, [wye[p][0] for p in phases], [wye[p][1] for p in phases]))
        canonical = {frozenset(pair): pair for pair in (("a", "b"), ("b", "c"), ("c", "a"))}
        by_leg = {canonical[frozenset((a, b))]: (kw, kvar) for a, b, kw, kvar in legs}
        if len(by_leg) != len(legs):
            raise self.error(element, "connects the same pair of phases twice")
        if len(by_leg) == 3:
            order = [("a", "b"), ("b", "c"), ("c", "a")]
            groups.append(("delta", ["a", "b", "c"], [by_leg[g][0] for g in order], [by_leg[g][1] for g in order]))
        else:
            for (a, b), (kw, kvar) in by_leg.items():
                groups.append(("delta", sorted((a, b), key=PHASE_INDEX.__getitem__), [kw], [kvar]))
        shapes = self.shapes(element, dss.Loads.Daily(), dss.Loads.Yearly(), dss.Loads.Duty())
        for conn, phases, kw, kvar in groups:
            suffix = "" if len(groups) == 1 else ("_" + ("y" if conn == "wye" else "".join(phases)))
            self.raw.loads.append(
                Load(
                    name=elem + suffix,
                    bus=bus,
                    phases=phases,  # type: ignore[arg-type]
                    connection=conn,  # type: ignore[arg-type]
                    kw=kw,
                    kvar=kvar,
                    model=leg_model[conn],  # type: ignore[arg-type]
                    vmin_pu=limit_or_none(leg_limits[conn][0], 0.95),
                    vmax_pu=limit_or_none(leg_limits[conn][1], 1.05),
                    vlow_pu=limit_or_none(leg_limits[conn][2], 0.5),
                    **shapes,
                )
            )

    def shapes(self, element: str, daily: str, yearly: str, duty: str) -> dict[str, str | None]:
        """The element's daily/yearly/duty load shapes (read into ``raw.loadshapes`` once each)."""
        out: dict[str, str | None] = {}
        for key, name in (("daily", daily), ("yearly", yearly), ("duty", duty)):
            name = (name or "").strip().lower()
            out[key] = self.loadshape(element, name) if name else None
        return out

    def loadshape(self, element: str, name: str) -> str:
        """Read Loadshape ``name`` from the engine (points rounded to 6 significant digits)."""
        if name in self.raw.loadshapes:
            return name
        dss = self.dss
        dss.LoadShape.Name(name)
        if dss.LoadShape.Name().lower() != name:
            raise self.error(element, f"refers to load shape {name!r}, which the engine does not have")
        npts = int(dss.LoadShape.Npts())
        mult = [_sig6(v) for v in dss.LoadShape.PMult()]
        if npts <= 0 or len(mult) != npts:
            raise self.error(element, f"load shape {name!r} has {len(mult)} multipliers for npts={npts}")
        qmult = [_sig6(v) for v in dss.LoadShape.QMult()]
        if npts == 1:  # a shape without qmult reads back as [0.0] too: ask the engine whether it has one
            dss.Text.Command(f"? loadshape.{name}.qmult")
            if not dss.Text.Result().strip():
                qmult = []
        interval_s = float(dss.LoadShape.SInterval())
        hour = None
        if interval_s <= 0:
            hour = [float(v) for v in dss.LoadShape.TimeArray()]
            if len(hour) != npts:
                raise self.error(element, f"load shape {name!r} has {len(hour)} hours for npts={npts}")
        self.raw.loadshapes[name] = LoadShape(
            name=name,
            interval_s=interval_s if interval_s > 0 else None,
            hour=hour,
            mult=mult,
            qmult=qmult if len(qmult) == npts else None,
            use_actual=bool(dss.LoadShape.UseActual()),
        )
        return name

    def leg_factor(self, bus: str, x: int, y: int) -> float:
        """|V_x - V_y| / |V| of two phase nodes at the angles OpenDSS solved: sqrt3 on a three-phase bus, 2 on
        the two legs of a split-phase (centre-tapped) secondary."""
        dss = self.dss
        active = dss.CktElement.Name()
        dss.Circuit.SetActiveBus(bus)
        mag_ang = dss.Bus.puVmagAngle()
        angle = {n: math.radians(mag_ang[2 * i + 1]) for i, n in enumerate(dss.Bus.Nodes())}
        dss.Circuit.SetActiveElement(active)
        if x not in angle or y not in angle or all(n in angle for n in (1, 2, 3)):
            return SQRT3  # a leg of a three-phase bus (its solved angles may be bent by a floating neutral)
        factor = abs(complex(math.cos(angle[x]), math.sin(angle[x])) - complex(math.cos(angle[y]), math.sin(angle[y])))
        return SQRT3 if abs(factor - SQRT3) <= abs(factor - 2.0) else 2.0

    # -- capacitors ----------------------------------------------------------------------------------
    def capacitor(self, elem: str) -> None:
        dss = self.dss
        element = f"capacitor.{elem}"
        dss.Capacitors.Name(elem)
        nph = dss.CktElement.NumPhases()
        t1, t2 = _terminals(dss)
        delta = bool(dss.Capacitors.IsDelta())
        if not delta and any(t2[:nph]):
            raise self.error(element, f"bus2 is not ground (nodes {t2[:nph]}): series capacitors are not supported")
        conductors = self.phase_nodes(element, t1[:nph])
        bus = _bus_of(dss.CktElement.BusNames()[0])
        v_ln = self.raw.bus_kv_ln.get(bus, 0.0) * 1e3
        if v_ln <= 0:
            raise self.error(element, f"bus {bus!r} has no base voltage")
        if delta:
            self.warn(element, "delta capacitor imported as the wye bank with the same kvar at balanced voltage")
        # per-phase reactive power at balanced base voltages; exact for wye banks
        y11 = _yprim(dss)[:nph, :nph]
        angle = {"a": 0.0, "b": -2 * math.pi / 3, "c": 2 * math.pi / 3}
        v = np.array([v_ln * np.exp(1j * angle[p]) for p in conductors])
        s = v * np.conj(y11 @ v)
        kvar_by_phase = {p: _sig(-float(s[i].imag) / 1e3) for i, p in enumerate(conductors)}
        phases = sorted(conductors, key=PHASE_INDEX.__getitem__)
        self.raw.capacitors.append(
            Capacitor(name=elem, bus=bus, phases=phases, kvar=[kvar_by_phase[p] for p in phases])
        )

    def query(self, prop: str) -> str:
        self.dss.Text.Command(f"? {prop}")
        return str(self.dss.Text.Result())

    def magnetizing(self, elem: str) -> None:
        """A transformer's no-load loss and magnetizing current: a shunt Reactor ``<name>_mag`` at winding 2.

        OpenDSS connects this shunt at the second winding's terminals (the tests pin that down against the
        engine); the transformer itself is then written with ``%noloadloss=0 %imag=0``. A phase-to-phase
        (delta) winding's shunt is taken as its wye equivalent at balanced voltages.
        """
        dss = self.dss
        element = f"transformer.{elem}"
        try:
            imag = float(self.query(f"{element}.%imag"))
            nll = float(self.query(f"{element}.%noloadloss"))
        except ValueError:
            return
        if imag <= 0 and nll <= 0:
            return
        dss.Circuit.SetActiveElement(element)
        dss.Transformers.Name(elem)
        dss.Transformers.Wdg(1)
        kva = float(dss.Transformers.kVA())
        dss.Transformers.Wdg(2)
        kv = float(dss.Transformers.kV())
        delta = bool(dss.Transformers.IsDelta())
        nph = dss.CktElement.NumPhases()
        nodes = _terminals(dss)[1]
        between_phases = delta or (nph == 1 and len(nodes) > 1 and 1 <= nodes[1] <= 3)
        phase_nodes = nodes[:2] if (nph == 1 and between_phases) else nodes[:nph]
        if any(not 1 <= n <= 3 for n in phase_nodes):
            self.warn(element, f"its magnetizing branch on nodes {phase_nodes} is left out")
            return
        bus = _bus_of(dss.CktElement.BusNames()[1])
        kv_ln = self.raw.bus_kv_ln.get(bus, 0.0)
        if kv_ln <= 0:
            return
        v_rated = kv if (nph == 1 or between_phases) else kv / SQRT3
        v_base = kv_ln * (SQRT3 if between_phases else 1.0)
        s_phase = complex(nll, imag) / 100.0 * kva / len(phase_nodes) * (v_base / v_rated) ** 2
        phases = sorted(self.phase_nodes(element, phase_nodes), key=PHASE_INDEX.__getitem__)
        self.raw.reactors.append(
            Reactor(
                name=f"{elem}_mag",
                bus=bus,
                phases=phases,
                kw=[_sig(s_phase.real)] * len(phases),
                kvar=[_sig(s_phase.imag)] * len(phases),
            )
        )

    # -- reactors -------------------------------------------------------------------------------------
    def reactor(self, elem: str) -> None:
        """A series reactor (two buses) is a branch of kind reactor; a shunt one (bus2 ground) a Reactor."""
        dss = self.dss
        element = f"reactor.{elem}"
        nph = dss.CktElement.NumPhases()
        terms = _terminals(dss)
        t1 = terms[0]
        t2 = terms[1] if len(terms) > 1 else [0] * len(t1)
        buses = [_bus_of(b) for b in dss.CktElement.BusNames()]
        dss.Reactors.Name(elem)
        if dss.Reactors.IsDelta():
            raise self.error(element, "a shunt reactor connected phase to phase (delta) is not supported")
        if not any(t2[:nph]):
            bus = buses[0]
            v_ln = self.raw.bus_kv_ln.get(bus, 0.0) * 1e3
            if v_ln <= 0:
                raise self.error(element, f"bus {bus!r} has no base voltage")
            if any(t1[nph:]) or len(set(t1[:nph])) != nph:
                raise self.error(element, "a shunt reactor connected phase to phase (delta) is not supported")
            conductors = self.phase_nodes(element, t1[:nph])
            y11 = _yprim(dss)[:nph, :nph]
            angle = {"a": 0.0, "b": -2 * math.pi / 3, "c": 2 * math.pi / 3}
            v = np.array([v_ln * np.exp(1j * angle[p]) for p in conductors])
            s = v * np.conj(y11 @ v) / 1e3  # kVA drawn per phase at balanced base voltage
            by_phase = {p: s[i] for i, p in enumerate(conductors)}
            phases = sorted(conductors, key=PHASE_INDEX.__getitem__)
            self.raw.reactors.append(
                Reactor(
                    name=elem,
                    bus=bus,
                    phases=phases,
                    kw=[_sig(float(by_phase[p].real)) + 0.0 for p in phases],
                    kvar=[_sig(float(by_phase[p].imag)) + 0.0 for p in phases],
                )
            )
            return
        if len(t1) != nph or t1 != t2:
            raise self.error(element, f"a series reactor from nodes {t1} to nodes {t2} is not supported")
        if buses[0] == buses[1]:
            raise self.error(element, f"starts and ends at bus {buses[0]!r}")
        conductors = self.phase_nodes(element, t1)
        br = _RawBranch(
            name=elem,
            bus1=buses[0],
            bus2=buses[1],
            phases=sorted(conductors, key=PHASE_INDEX.__getitem__),
            kind="reactor",
            members=conductors,
        )
        if any(dss.CktElement.IsOpen(t, 0) for t in (1, 2)):
            raise self.error(element, "has an open terminal")
        self.set_line_matrices(br)
        self.raw.branches.append(br)

    # -- PV systems and generators -------------------------------------------------------------------
    def pv(self, cls: str, elem: str) -> None:
        dss = self.dss
        element = f"{cls}.{elem}"
        if cls == "pvsystem":
            dss.PVsystems.Name(elem)
            kva = float(dss.PVsystems.kVARated())
            kw_avail = float(dss.PVsystems.Pmpp()) * float(dss.PVsystems.Irradiance())
            pf = float(dss.PVsystems.pf())
            shapes = self.shapes(element, dss.PVsystems.daily(), dss.PVsystems.yearly(), dss.PVsystems.duty())
        else:
            dss.Generators.Name(elem)
            kva = float(dss.Generators.kVARated())
            kw_avail = float(dss.Generators.kW()) * float(dss.Solution.GenMult())
            pf = 1.0
            shapes = self.shapes(element, dss.Generators.daily(), dss.Generators.Yearly(), dss.Generators.duty())
        nph = dss.CktElement.NumPhases()
        nodes = _terminals(dss)[0]
        conductors = nodes[:nph]
        if len(nodes) > nph and nodes[nph] != 0:
            if 1 <= nodes[nph] <= 3 and nph == 1:
                conductors = nodes[:2]
                self.warn(element, "connected phase to phase; imported as split equally over both phases")
            else:
                raise self.error(element, f"neutral on node {nodes[nph]}, not grounded")
        phases = sorted(self.phase_nodes(element, conductors), key=PHASE_INDEX.__getitem__)
        if kva <= 0:
            raise self.error(element, f"kVA rating {kva} must be positive")
        self.raw.pvs.append(
            PVUnit(
                name=elem,
                bus=_bus_of(dss.CktElement.BusNames()[0]),
                phases=phases,
                kva_rating=_sig(kva),
                kw_available=_sig(max(kw_avail, 0.0)),
                pf=None if pf == 1.0 else _sig(pf),
                **shapes,
            )
        )


    def generator(self, elem: str) -> None:
        """Constant-PQ (model 1) and current-limited inverter (model 7) units are dispatchable PV-like units;
        other models (voltage-regulating, constant impedance, ...) keep their solved output as a fixed injection.
        """
        dss = self.dss
        dss.Generators.Name(elem)
        model = int(dss.Generators.Model())
        kw = float(dss.Generators.kW()) * float(dss.Solution.GenMult())
        element = f"generator.{elem}"
        if model == 6:
            raise self.error(element, "model 6 is a user-written model (DLL): its behaviour cannot be represented")
        if kw <= 0:
            self.warn(element, "produces 0 kW in the snapshot: left out (no PV unit, no injection)")
            return
        if model in DISPATCHABLE_GENERATOR_MODELS:
            self.pv("generator", elem)
            self.warn(element, f"generator model {model} imported as a dispatchable PV-like unit ({kw:g} kW available)")
            return
        self.fixed_injection("generator", elem, f"generator model {model} cannot be dispatched like a PV unit")

    def fixed_injection(self, cls: str, elem: str, why: str) -> None:
        """The element's solved output per phase as a constant-power (negative) load named ``<cls>_<elem>``."""
        dss = self.dss
        element = f"{cls}.{elem}"
        dss.Circuit.SetActiveElement(element)
        nc = dss.CktElement.NumConductors()
        nodes = _terminals(dss)[0]
        powers = np.asarray(dss.CktElement.Powers(), dtype=float)[: 2 * nc]
        by_phase: dict[str, complex] = {}
        for k, node in enumerate(nodes):
            if 1 <= node <= 3:
                p = PHASES[node - 1]
                by_phase[p] = by_phase.get(p, 0j) + complex(powers[2 * k], powers[2 * k + 1])
        phases = sorted(by_phase, key=PHASE_INDEX.__getitem__)
        if not phases:
            raise self.error(element, f"connects to nodes {nodes}: no phase node")
        total = sum(by_phase.values())
        self.warn(element, f"{why}: imported as a fixed injection of {-total.real:.6g} kW, {-total.imag:.6g} kvar")
        if abs(total) == 0:
            return
        self.raw.loads.append(
            Load(
                name=f"{cls}_{elem}",
                bus=_bus_of(dss.CktElement.BusNames()[0]),
                phases=phases,  # type: ignore[arg-type]
                connection="wye",
                kw=[_sig(by_phase[p].real) + 0.0 for p in phases],
                kvar=[_sig(by_phase[p].imag) + 0.0 for p in phases],
                model="constant_power",
                vmin_pu=0.5,
                vmax_pu=1.5,
            )
        )


# --- topology and assembly -----------------------------------------------------------------------------


def _common_name(names: list[str]) -> str:
    """The merged name of a bank: the units' common prefix ('reg4a', 'reg4b' -> 'reg4'), else all joined."""
    prefix = ""
    for chars in zip(*names, strict=False):
        if len(set(chars)) > 1:
            break
        prefix += chars[0]
    prefix = prefix.rstrip("_-.")
    return prefix if prefix else "+".join(names)


def _merge_banks(raw: _Raw) -> list[_RawBranch]:
    """Single-phase transformers on one bus pair with disjoint phases become one multi-phase branch."""
    groups: dict[tuple[str, str], list[_RawBranch]] = {}
    out: list[_RawBranch] = []
    for br in raw.branches:
        if br.w1 is not None and br.unit_phases == 1:
            groups.setdefault((br.bus1, br.bus2), []).append(br)
        else:
            out.append(br)
    for (bus1, bus2), units in groups.items():
        if len(units) == 1:
            out.append(units[0])
            continue
        first = units[0]
        names = [u.name for u in units]
        phases = [u.phases[0] for u in units]
        if len(set(phases)) != len(phases):
            raise DssImportError(
                f"{raw.master}: transformers {', '.join(names)} between {bus1!r} and {bus2!r} share a phase"
            )
        for u in units[1:]:
            same = (
                math.isclose(u.w1.kv, first.w1.kv, rel_tol=1e-6)  # type: ignore[union-attr]
                and math.isclose(u.w2.kv, first.w2.kv, rel_tol=1e-6)  # type: ignore[union-attr]
                and math.isclose(u.w1.kva, first.w1.kva, rel_tol=1e-6)  # type: ignore[union-attr]
                and math.isclose(u.w1.r_percent, first.w1.r_percent, rel_tol=1e-6, abs_tol=1e-12)  # type: ignore[union-attr]
                and math.isclose(u.w2.r_percent, first.w2.r_percent, rel_tol=1e-6, abs_tol=1e-12)  # type: ignore[union-attr]
                and math.isclose(u.w2.kva, first.w2.kva, rel_tol=1e-6)  # type: ignore[union-attr]
                and math.isclose(u.x_percent, first.x_percent, rel_tol=1e-6, abs_tol=1e-12)
            )
            if not same:
                raise DssImportError(
                    f"{raw.master}: single-phase transformers {first.name} and {u.name} between {bus1!r} and "
                    f"{bus2!r} have different nameplates and cannot be merged into one branch"
                )
        taps: dict[str, float] = {}
        for u in units:
            taps.update(u.taps)
        out.append(
            _RawBranch(
                name=_common_name(names),
                bus1=bus1,
                bus2=bus2,
                phases=sorted(phases, key=PHASE_INDEX.__getitem__),
                kind="regulator" if any(u.kind == "regulator" for u in units) else "transformer",
                w1=first.w1,
                w2=first.w2,
                x_percent=first.x_percent,
                unit_phases=1,
                taps=taps,
                members=names,
            )
        )
    return out


def _merge_phase_lines(branches: list[_RawBranch]) -> list[_RawBranch]:
    """Closed lines (or switches) of disjoint phases between one bus pair become one multi-phase line.

    Models often run a capacitor's or a switch's phases as one single-phase line each (``cap_1a``,
    ``cap_1b``, ``cap_1c``); electrically that is one branch with a block-diagonal impedance.
    """
    groups: dict[tuple[str, str, str], list[_RawBranch]] = {}
    out: list[_RawBranch] = []
    for br in branches:
        if br.w1 is None and br.closed and br.kind in ("line", "switch") and br.z_ohm is not None:
            a, b = sorted((br.bus1, br.bus2))
            groups.setdefault((a, b, br.kind), []).append(br)
        else:
            out.append(br)
    taken = {br.name for br in branches}
    for units in groups.values():
        phases = [p for u in units for p in u.phases]
        if len(units) == 1 or len(set(phases)) != len(phases):
            out.extend(units)  # one line, or overlapping phases (a true loop, named by _check_parallel)
            continue
        first = units[0]
        z = np.zeros((3, 3), dtype=complex)
        b_s = np.zeros((3, 3))
        for u in units:
            z += u.z_ohm  # type: ignore[operator]
            b_s += u.b_s  # type: ignore[operator]
        name = _common_name([u.name for u in units])
        if name in taken:
            name = "+".join(u.name for u in units)
        taken.add(name)
        out.append(
            _RawBranch(
                name=name,
                bus1=first.bus1,
                bus2=first.bus2,
                phases=sorted(phases, key=PHASE_INDEX.__getitem__),
                kind=first.kind,
                z_ohm=z,
                b_s=b_s,
                members=[u.name for u in units],
            )
        )
    return out


def _check_parallel(raw: _Raw, branches: list[_RawBranch]) -> None:
    seen: dict[frozenset[str], str] = {}
    for br in branches:
        if not br.closed:
            continue
        key = frozenset((br.bus1, br.bus2))
        if key in seen:
            raise DssImportError(
                f"{raw.master}: the closed branches {seen[key]} and {br.name} both connect buses "
                f"{br.bus1!r} and {br.bus2!r}, which makes a loop; open one of them (open_switches)"
            )
        seen[key] = br.name


def _build(raw: _Raw, name: str) -> Feeder:
    branches = _merge_phase_lines(_merge_banks(raw))
    for bank in merge_banks(raw.coupled, _common_name):
        for bus2, branch_name in zip(bank.buses[1:], (bank_name(bank), tertiary_name(bank)), strict=False):
            branches.append(
                _RawBranch(name=branch_name, bus1=bank.buses[0], bus2=bus2, phases=[], kind="transformer",
                           coupled=bank, members=bank.names)
            )
    _check_parallel(raw, branches)
    graph = nx.Graph()
    graph.add_nodes_from(raw.bus_phases)
    for br in branches:
        if br.closed:
            graph.add_edge(br.bus1, br.bus2, name=br.name)
    source = raw.source_bus
    energized = nx.node_connected_component(graph, source)
    try:
        cycle = nx.find_cycle(graph.subgraph(energized), source)
    except nx.NetworkXNoCycle:
        cycle = []
    if cycle:
        buses = [u for u, _ in cycle] + [cycle[0][0]]
        names = [graph.edges[u, v]["name"] for u, v in cycle]
        raise DssImportError(
            f"{raw.master}: the closed branches form a loop through buses {' - '.join(buses)} "
            f"(branches {', '.join(names)}); open one of them (open_switches / --open-switch)"
        )

    islanded = [b for b in raw.bus_phases if b not in energized]
    if islanded:
        dropped = [br.name for br in branches if br.bus1 not in energized or br.bus2 not in energized]
        dropped += [
            el.name for el in (*raw.loads, *raw.capacitors, *raw.pvs, *raw.reactors) if el.bus not in energized
        ]
        warnings.warn(
            f"{raw.master}: dropped {len(islanded)} islanded bus(es) {', '.join(islanded)} and their elements "
            f"{', '.join(dropped) or '(none)'}",
            DssImportWarning,
            stacklevel=3,
        )

    order = {b: i for i, b in enumerate(nx.bfs_tree(graph, source, sort_neighbors=sorted))}
    parent = dict(nx.bfs_predecessors(graph, source, sort_neighbors=sorted))
    buses: list[Bus] = []
    for bus in sorted(energized, key=order.__getitem__):
        kv_ln = raw.bus_kv_ln[bus]
        if kv_ln <= 0:
            raise DssImportError(
                f"{raw.master}: bus {bus!r} has no base voltage (Set VoltageBases and CalcVoltageBases)"
            )
        if not raw.bus_phases[bus]:
            raise DssImportError(f"{raw.master}: bus {bus!r} has no phase nodes (1, 2, 3)")
        xy = raw.bus_xy.get(bus)
        buses.append(
            Bus(
                name=bus,
                phases=raw.bus_phases[bus],  # type: ignore[arg-type]
                base_kv=_sig(kv_ln * SQRT3),
                x=xy[0] if xy else None,
                y=xy[1] if xy else None,
            )
        )

    kept: list[tuple[int, Branch]] = []
    for br in branches:
        if br.bus1 not in energized or br.bus2 not in energized:
            continue
        if not br.closed:
            forward, rank = True, len(order)
        elif parent.get(br.bus2) == br.bus1:
            forward, rank = True, order[br.bus2]
        else:
            forward, rank = False, order[br.bus1]
        kept.append((rank, _to_branch(raw, br, forward)))
    kept.sort(key=lambda item: item[0])

    feeder_data = {
        "name": name,
        "source": Source(bus=source, v_pu=raw.source_v_pu),
        "buses": buses,
        "branches": [b for _, b in kept],
        "loads": [el for el in raw.loads if el.bus in energized],
        "capacitors": [el for el in raw.capacitors if el.bus in energized],
        "pvs": [el for el in raw.pvs if el.bus in energized],
        "reactors": [el for el in raw.reactors if el.bus in energized],
    }
    used = {getattr(el, key) for el in (*feeder_data["loads"], *feeder_data["pvs"]) for key in SHAPE_KEYS}
    feeder_data["loadshapes"] = [shape for name, shape in raw.loadshapes.items() if name in used]
    try:
        feeder = Feeder(**feeder_data)
    except ValidationError as exc:  # a bug here rather than bad input; still one line
        first = exc.errors()[0]
        raise DssImportError(f"{raw.master}: imported feeder is invalid: {first['msg']}") from None
    # the version save_feeder writes and load_feeder gives back (a load round trip compares equal)
    feeder.format_version = required_version(feeder)  # type: ignore[assignment]
    return feeder


def _to_branch(raw: _Raw, br: _RawBranch, forward: bool) -> Branch:
    """The format's Branch for ``br``, oriented bus1 -> bus2 if ``forward`` else bus2 -> bus1."""
    from_bus, to_bus = (br.bus1, br.bus2) if forward else (br.bus2, br.bus1)
    if br.coupled is not None:
        names = ", ".join(f"transformer.{n}" for n in br.coupled.names[-len(br.coupled.units):])
        return coupled_branch(br.coupled, from_bus, to_bus, raw.bus_kv_ln,
                              lambda msg: DssImportError(f"{raw.master}: {names}: {msg}"))
    if br.w1 is None:  # line or switch
        assert br.z_ohm is not None and br.b_s is not None
        b_us = br.b_s * 1e6
        return Branch(
            name=br.name,
            from_bus=from_bus,
            to_bus=to_bus,
            phases=br.phases,  # type: ignore[arg-type]
            kind=br.kind,  # type: ignore[arg-type]
            r_ohm=_matrix(br.z_ohm.real),
            x_ohm=_matrix(br.z_ohm.imag),
            b_us=_matrix(b_us) if np.abs(b_us).max() > 1e-9 else None,
            closed=br.closed,
        )
    assert br.w2 is not None
    w_from, w_to = (br.w1, br.w2) if forward else (br.w2, br.w1)
    # voltage ratio to/from in pu of the bus bases: turns ratio x tap ratio / base ratio
    base_ratio = raw.bus_kv_ln[to_bus] / raw.bus_kv_ln[from_bus]
    nominal = (br.w2.kv / br.w1.kv) if forward else (br.w1.kv / br.w2.kv)
    taps = {}
    for p, t21 in br.taps.items():
        t = t21 if forward else 1.0 / t21
        taps[p] = _sig(t * nominal / base_ratio)
    if br.kind == "transformer" and all(abs(t - 1.0) < 1e-9 for t in taps.values()):
        taps = {}
    # nameplate as OpenDSS states it for a transformer with this branch's number of phases
    n = len(br.phases)
    units = n // br.unit_phases if br.unit_phases == 1 else 1
    kv_scale = SQRT3 if (br.unit_phases == 1 and n >= 2) else 1.0
    r_percent = br.w1.r_percent + br.w2.r_percent * br.w1.kva / br.w2.kva
    xf = TransformerData(
        kva=_sig(br.w1.kva * units),
        kv_from=_sig(w_from.kv * kv_scale),
        kv_to=_sig(w_to.kv * kv_scale),
        conn_from="delta" if w_from.delta else "wye",
        conn_to="delta" if w_to.delta else "wye",
        r_percent=_sig(r_percent),
        x_percent=_sig(br.x_percent),
    )
    if xf.conn_from != xf.conn_to:
        warnings.warn(
            f"{raw.master}: transformer {br.name} is {xf.conn_from}-{xf.conn_to}: its 30 degree phase shift is "
            "not represented; voltage magnitudes in pu are unchanged by it under balanced conditions",
            DssImportWarning,
            stacklevel=4,
        )
    # series impedance per phase in ohm on the to side (wye equivalent of the OpenDSS object's phases)
    kv_phase_to = w_to.kv / (SQRT3 if br.unit_phases >= 2 else 1.0)
    z_base = kv_phase_to**2 * 1e3 / (br.w1.kva / br.unit_phases)
    z = complex(r_percent, br.x_percent) / 100.0 * z_base
    idx = [PHASE_INDEX[p] for p in br.phases]
    zm = np.zeros((3, 3), dtype=complex)
    zm[idx, idx] = z
    return Branch(
        name=br.name,
        from_bus=from_bus,
        to_bus=to_bus,
        phases=br.phases,  # type: ignore[arg-type]
        kind=br.kind,  # type: ignore[arg-type]
        r_ohm=_matrix(zm.real),
        x_ohm=_matrix(zm.imag),
        taps=taps or None,  # type: ignore[arg-type]
        transformer=xf,
    )
