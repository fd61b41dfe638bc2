"""The AC check of a period: the feeder in OpenDSS at that period's loads, PV availability and PV control.

:class:`ACChecker` exports the feeder (``feeder/dss_export.py``) and compiles it in its own OpenDSS engine
once; every :meth:`ACChecker.solve` then only sets the period's loads and PV outputs and re-solves. Three
ways to run the PV units:

- ``"setpoints"``: each PV phase injects the given (p_kw, q_kvar), exactly: the export's constant-PQ
  Generators (``model=1``, constant between 0.5 and 1.5 pu) carry the values;
- ``"no-control"``: every unit at unity power factor and its full available output (capped at its kVA
  rating, as an inverter is), on the same Generators;
- ``"volt-var"``: IEEE 1547-2018 Volt-VAR, category B default curve, on every unit: a second engine (compiled
  at the first volt-var solve) holds the feeder with, in place of each PV Generator, a PVSystem on the same
  terminals (``Pmpp`` the available power, irradiance 1, ``kvarMax`` its kVA) under one OpenDSS InvControl
  in VOLTVAR mode on an XYcurve of the category B points,
  reactive power in per unit of the rated kVA (``RefReactivePower=VARMAX``) and reactive-power priority
  (``WattPriority=no``: where P and Q together exceed the rating, P is curtailed; 1547 allows either).
  The control settles in OpenDSS's static control loop (snapshot): the steady state of the curve, not its
  5 s open-loop response.

Regulators and capacitors are held per period as the feeder file states them (``devices="fixed"``, the
default): the export writes regulators at their fixed taps (their RegControls disabled) and capacitors
without CapControl, which is what the LinDist3Flow model assumes. With ``devices="own-controls"`` the
regulators that hold their controls in the feeder file move their taps in OpenDSS's control loop, each
strategy from its own previous state (``extods.operation.devices``). docs/operation.md ("AC check")
documents all of it.
"""

from __future__ import annotations

import concurrent.futures
import itertools
import math
import tempfile
import threading
import time as _time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

from extods.feeder.dss_export import export_dss
from extods.feeder.dss_script import run_snapshot
from extods.feeder.dss_solve import DssSolveError, dss_call
from extods.feeder.model import PHASES, Feeder
from extods.operation.devices import DEVICE_MODES, DeviceMode, DeviceTracker
from extods.operation.profiles import PeriodInputs

Node = tuple[str, str]
Setpoint = tuple[str, str, str, float, float]  # pv, bus, phase, p_kw, q_kvar
Setpoints = Sequence[Setpoint] | Mapping[tuple[str, str], tuple[float, float]]  # rows, or {(pv, phase): (p, q)}
Strategy = Literal["setpoints", "no-control", "volt-var"]
STRATEGIES: tuple[str, ...] = ("setpoints", "no-control", "volt-var")

#: IEEE 1547-2018 Volt-VAR, category B default: (V pu, Q in pu of rated kVA; + injects)
VOLT_VAR_B: tuple[tuple[float, float], ...] = ((0.92, 0.44), (0.98, 0.0), (1.02, 0.0), (1.08, -0.44))
#: control iterations OpenDSS may take for the Volt-VAR loop to settle
MAX_CONTROL_ITER = 500
#: OpenDSS's power flow tolerance (pu voltage change between iterations; its default is 1e-4), tightest first:
#: a feeder that does not converge at one (IEEE 9500 stalls below 1e-5) is solved at the next from then on
TOLERANCES_PU = (1e-8, 1e-6, 1e-5, 1e-4)


def volt_var_q_pu(v_pu: float, curve: Sequence[tuple[float, float]] = VOLT_VAR_B) -> float:
    """Q in pu of rated kVA the curve asks at ``v_pu`` (linear between the points, flat outside)."""
    if v_pu <= curve[0][0]:
        return curve[0][1]
    for (v0, q0), (v1, q1) in itertools.pairwise(curve):
        if v_pu <= v1:
            return q0 + (v_pu - v0) / (v1 - v0) * (q1 - q0)
    return curve[-1][1]


@dataclass(frozen=True)
class ACResult:
    """One AC solve (the shared interface of issue 12, plus the solve's own facts at the end)."""

    v_pu: dict[Node, float]  # |V| per (bus, phase) node of the feeder model
    v_min_pu: float
    v_max_pu: float
    nodes_outside: int  # nodes outside [v_lo, v_hi] (default 0.95, 1.05)
    pv_kw: dict[str, float]  # what each PV unit actually produced (total over its phases)
    pv_kvar: dict[str, float]
    curtailed_kw: float  # available (capped at the rating) minus produced, summed over the units
    strategy: str = "setpoints"
    converged: bool = True
    solve_time_s: float = 0.0
    control_iterations: int = 0
    pv_v_pu: dict[str, float] | None = None  # volt-var: the voltage each unit's control saw (its own base)
    tolerance_pu: float = 1e-8  # the OpenDSS tolerance it was solved to
    # devices="own-controls": the regulators after the solve (branch -> phase -> ratio), each capacitor's share
    # of steps in service, and the tap steps / capacitor steps moved since this strategy's previous solve
    taps: dict[str, dict[str, float]] = field(default_factory=dict)
    capacitors_on: dict[str, float] = field(default_factory=dict)
    tap_operations: int = 0
    capacitor_operations: int = 0


@dataclass
class _PVElements:
    """How one PV unit sits in the compiled model."""

    name: str
    phases: list[str]
    kva: float
    generators: list[tuple[str, list[str]]]  # (generator name, the unit's phases it carries)
    pvsystems: list[str]  # volt-var twins, in the order of the generators (two for a split-phase one)
    twin_base: list[tuple[float, float]] = field(default_factory=list)  # per twin: its kV, share of the unit


#: OpenDSS engines of checkers that are gone, for the next checker. An engine is never disposed: the garbage
#: collector would dispose it in whatever thread it runs in, while another thread solves in its own engine
#: (a crash of OpenDSSDirect.py 0.9.4 seen with a live day's AC check in a worker thread).
#: (list.append and list.pop are atomic: no lock, which a collection inside it could deadlock on)
_IDLE_ENGINES: list[Any] = []


#: every OpenDSS call of the checkers runs on this one thread, whichever thread calls them: OpenDSSDirect.py
#: 0.9.4 crashed (in Loads.Name) when a live day's worker thread solved late in the full test suite, while the
#: same calls from one thread never did
_DSS_THREAD = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="extods-opendss")
_DSS_THREAD_IDENT: list[int] = []

T = TypeVar("T")


def _on_dss_thread(fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """``fn(*args, **kwargs)`` on the OpenDSS thread (directly when already there)."""
    if _DSS_THREAD_IDENT and threading.get_ident() == _DSS_THREAD_IDENT[0]:
        return fn(*args, **kwargs)
    return _DSS_THREAD.submit(fn, *args, **kwargs).result()


def _mark_dss_thread() -> None:
    if not _DSS_THREAD_IDENT:
        _DSS_THREAD_IDENT.append(threading.get_ident())


_DSS_THREAD.submit(_mark_dss_thread).result()


def _take_engine() -> Any:
    try:
        engine = _IDLE_ENGINES.pop()
    except IndexError:
        engine = None
    if engine is None:
        from opendssdirect import dss as global_dss

        engine = global_dss.NewContext()
        engine.Basic.AllowChangeDir(False)
    engine.Text.Command("Clear")
    return engine


class ACChecker:
    """The feeder compiled once in its own OpenDSS engine; :meth:`solve` re-solves per period.

    One checker is used by one thread at a time. Its engine goes back to a pool when the checker is
    garbage-collected (never disposed), and the next checker clears and reuses it.
    """

    def __init__(self, feeder: Feeder, *, v_band_pu: tuple[float, float] = (0.95, 1.05),
                 devices: DeviceMode = "fixed") -> None:
        if devices not in DEVICE_MODES:
            raise ValueError(f"devices must be one of {', '.join(DEVICE_MODES)} (value {devices!r})")
        _on_dss_thread(self._init, feeder, v_band_pu, devices)

    def _init(self, feeder: Feeder, v_band_pu: tuple[float, float], devices: DeviceMode = "fixed") -> None:
        self.feeder = feeder
        self.devices = devices
        self.v_band_pu = (float(v_band_pu[0]), float(v_band_pu[1]))
        self._vv: Any = None  # the Volt-VAR engine, compiled at the first volt-var solve
        self._vv_loads: dict[str, list[tuple[str, str, int]]] = {}
        # tight enough that the constant-PQ generators give their setpoints to 1e-6 of their size
        self.tolerance_pu = TOLERANCES_PU[0]
        self._dss: Any = self._compile(feeder)
        self._tracker = DeviceTracker.of(feeder, self._dss) if devices == "own-controls" else None
        self._load_elems = self._map_loads()
        self._pvs = self._map_pvs()
        self.nodes: list[Node] = [(b.name, p) for b in feeder.buses for p in b.phases]
        self._node_set = set(self.nodes)

    def __del__(self) -> None:
        for key in ("_dss", "_vv"):
            engine = self.__dict__.get(key)
            if engine is not None:
                _IDLE_ENGINES.append(engine)

    # -- set up ------------------------------------------------------------------------------------------
    def _fail(self, msg: str) -> DssSolveError:
        return DssSolveError(f"feeder {self.feeder.name}: OpenDSS: {msg}")

    def _compile(self, feeder: Feeder) -> Any:
        """An engine holding ``feeder``'s export (every load phase or leg its own element)."""
        dss = _take_engine()
        try:
            with tempfile.TemporaryDirectory(prefix="extods-ac-") as tmp:
                master = export_dss(feeder, Path(tmp), split_loads=True,
                                    controls=self.__dict__.get("devices") == "own-controls")
                run_snapshot(dss, master, lambda cmd: dss_call(self._fail, lambda: dss.Text.Command(cmd)))
            for cmd in (f"Set MaxControlIter={MAX_CONTROL_ITER}", f"Set Tolerance={self.tolerance_pu:g}"):
                dss_call(self._fail, lambda cmd=cmd: dss.Text.Command(cmd))
        except BaseException:
            _IDLE_ENGINES.append(dss)
            raise
        return dss

    def _cmd(self, text: str, dss: Any = None) -> None:
        engine = self._dss if dss is None else dss
        dss_call(self._fail, lambda: engine.Text.Command(text))

    def _map_loads(self, engine: Any = None) -> dict[str, list[tuple[str, str, int]]]:
        """feeder load -> [(class, element, entry index)] as the split export wrote it."""
        dss = self._dss if engine is None else engine
        loads = {n.lower() for n in dss.Loads.AllNames()}
        gens = {n.lower() for n in dss.Generators.AllNames()}
        out: dict[str, list[tuple[str, str, int]]] = {}
        for ld in self.feeder.loads:
            name = ld.name.lower()
            fixed = ld.connection == "wye" and ld.model == "constant_power" and all(k < 0 for k in ld.kw)
            elems: list[tuple[str, str, int]] = []
            if fixed:
                if name in gens:  # one three-phase delta unit with the total
                    elems = [("generator", name, -1)]
                else:
                    elems = [("generator", f"{name}_{p}", i) for i, p in enumerate(ld.phases)]
            elif ld.connection == "wye":
                elems = [("load", f"{name}_{p}", i) for i, p in enumerate(ld.phases)]
            else:
                legs = ld.legs()
                if len(legs) == 1:
                    elems = [("load", name, 0)]
                else:
                    elems = [("load", f"{name}_{''.join(leg)}", i) for i, leg in enumerate(legs)]
            for cls, el, _ in elems:
                if el not in (gens if cls == "generator" else loads):
                    raise DssSolveError(f"feeder {self.feeder.name}: load {ld.name}: the export has no {cls} {el}")
            out[ld.name] = elems
        return out

    def _map_pvs(self) -> dict[str, _PVElements]:
        gens = {n.lower() for n in self._dss.Generators.AllNames()}
        out: dict[str, _PVElements] = {}
        for pv in self.feeder.pvs:
            name = pv.name.lower()
            if name in gens:  # one inverter across a split-phase secondary's legs, or a delta unit
                elems = [(name, list(pv.phases))]
            else:
                elems = [(f"{name}_{p}", [p]) for p in pv.phases]
                missing = [g for g, _ in elems if g not in gens]
                if missing:
                    raise DssSolveError(f"feeder {self.feeder.name}: PV {pv.name}: the export has no generator "
                                        f"{missing[0]}")
            out[pv.name] = _PVElements(pv.name, list(pv.phases), pv.kva_rating, elems, [])
        return out

    def _setup_volt_var(self) -> None:
        """The Volt-VAR engine: the feeder without its PV generators, and a PVSystem twin of every PV
        generator of the main engine (same terminals, kV, kVA) under one InvControl.

        A separate engine, so that nothing is ever disabled or enabled (OpenDSS 0.9.4 crashes on an
        InvControl whose DERList names a disabled PVSystem)."""
        main = self._dss
        vv = self._compile(self.feeder.with_pvs([]))
        try:
            pts = [(0.5, VOLT_VAR_B[0][1]), *VOLT_VAR_B, (1.5, VOLT_VAR_B[-1][1])]
            self._cmd(f"New XYcurve.vv1547b npts={len(pts)} xarray=[{' '.join(f'{v:g}' for v, _ in pts)}] "
                      f"yarray=[{' '.join(f'{q:g}' for _, q in pts)}]", vv)
            names = []
            for unit in self._pvs.values():
                for gen, unit_phases in unit.generators:
                    main.Generators.Name(gen)
                    bus = main.CktElement.BusNames()[0]
                    conn = "delta" if main.Generators.IsDelta() else "wye"
                    kva = float(main.Generators.kva())
                    kv = float(main.Generators.kV())
                    nph = int(main.Generators.Phases())
                    bus_name, *node_text = bus.split(".")
                    nodes = [int(n) for n in node_text]
                    twins: list[tuple[str, str, int, float, float]] = []  # name, bus spec, phases, kV, kVA
                    if nph == 1 and len(nodes) == 2 and all(1 <= n <= 3 for n in nodes):
                        # one inverter across two phases (a 240 V split-phase unit): OpenDSS's InvControl reads a
                        # single-phase unit's first conductor to ground against its kV, so the volt-var twin is
                        # one unit per leg, leg to ground, each with half the rating
                        kv_leg = self.feeder.bus(bus_name).base_kv / math.sqrt(3.0)
                        twins = [(f"vv_{gen}_{k}", f"{bus_name}.{n}", 1, kv_leg, kva / 2)
                                 for k, n in enumerate(nodes)]
                    else:
                        twins = [(f"vv_{gen}", bus, nph, kv, kva)]
                    for twin, spec, phases, kv_t, kva_t in twins:
                        self._cmd(
                            f"New PVSystem.{twin} bus1={spec} phases={phases} conn={conn} kV={kv_t:.10g} "
                            f"kVA={kva_t:.10g} kvarMax={kva_t:.10g} kvarMaxAbs={kva_t:.10g} Pmpp={kva_t:.10g} "
                            "irradiance=1 pf=1 %cutin=0 %cutout=0 vminpu=0.5 vmaxpu=1.5 WattPriority=no", vv)
                        unit.pvsystems.append(twin)
                        unit.twin_base.append((kv_t, len(unit_phases) / len(unit.phases) / len(twins)))
                        names.append(f"PVSystem.{twin}")
            if names:
                self._cmd(
                    f"New InvControl.vv1547 DERList=[{' '.join(names)}] mode=VOLTVAR vvc_curve1=vv1547b "
                    "voltage_curvex_ref=rated RefReactivePower=VARMAX", vv)
            self._vv_loads = self._map_loads(vv)
        except BaseException:
            for unit in self._pvs.values():
                unit.pvsystems.clear()
                unit.twin_base.clear()
            _IDLE_ENGINES.append(vv)
            raise
        self._vv = vv

    # -- per period --------------------------------------------------------------------------------------
    def _set_loads(self, dss: Any, elems: Mapping[str, list[tuple[str, str, int]]], inputs: PeriodInputs) -> None:
        for ld in self.feeder.loads:
            kw = inputs.load_kw.get(ld.name, ld.kw)
            kvar = inputs.load_kvar.get(ld.name, ld.kvar)
            for cls, el, i in elems[ld.name]:
                p, q = (sum(kw), sum(kvar)) if i < 0 else (kw[i], kvar[i])
                if cls == "load":
                    dss.Loads.Name(el)
                    dss.Loads.kW(float(p))
                    dss.Loads.kvar(float(q))
                else:  # a fixed injection: a generator of minus the load's power
                    dss.Generators.Name(el)
                    dss.Generators.kW(float(-p))
                    dss.Generators.kvar(float(-q))

    def available_kw(self, inputs: PeriodInputs) -> dict[str, float]:
        """Each unit's available power this period, capped at its kVA rating (what an inverter can give)."""
        out = {}
        for pv in self.feeder.pvs:
            avail = float(inputs.pv_kw_available.get(pv.name, pv.kw_available))
            out[pv.name] = min(max(avail, 0.0), pv.kva_rating)
        return out

    def solve(
        self,
        inputs: PeriodInputs,
        *,
        setpoints: Setpoints | None = None,
        strategy: Strategy = "setpoints",
        track: str | None = None,
    ) -> ACResult:
        """Solve the period in OpenDSS with the PV units run by ``strategy`` (module docstring).

        ``setpoints`` (strategy ``"setpoints"``): ``(pv, bus, phase, p_kw, q_kvar)`` rows as the OPF gives them
        (or a ``{(pv, phase): (p_kw, q_kvar)}`` map); a PV phase without one runs at its share of the
        available power at unity power factor. Raises DssSolveError (one line) if OpenDSS does not converge.
        ``track`` (devices="own-controls"): whose regulators and capacitors the solve starts from and moves
        (default: the strategy's own; the day's applied setpoints and its Volt-VAR fallback share "dopf").
        """
        return _on_dss_thread(self._solve, inputs, setpoints=setpoints, strategy=strategy, track=track)

    def _solve(
        self,
        inputs: PeriodInputs,
        *,
        setpoints: Setpoints | None = None,
        strategy: Strategy = "setpoints",
        track: str | None = None,
    ) -> ACResult:
        """``solve``, on the thread that owns the OpenDSS engines."""
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {', '.join(STRATEGIES)} (value {strategy!r})")
        if strategy == "setpoints" and setpoints is None:
            raise ValueError("strategy 'setpoints' needs setpoints")
        start = _time.perf_counter()
        if strategy == "volt-var" and self._vv is None:
            self._setup_volt_var()
        dss = self._vv if strategy == "volt-var" else self._dss
        self._set_loads(dss, self._vv_loads if strategy == "volt-var" else self._load_elems, inputs)
        avail = self.available_kw(inputs)
        if strategy == "setpoints":
            assert setpoints is not None
            given = self._setpoint_map(setpoints)
        else:
            given = {}
        for pv in self.feeder.pvs:
            unit = self._pvs[pv.name]
            n = len(pv.phases)
            if strategy == "volt-var":
                for twin, (_, share) in zip(unit.pvsystems, unit.twin_base, strict=True):
                    dss.PVsystems.Name(twin)
                    dss.PVsystems.Pmpp(max(avail[pv.name] * share, 0.0))
                    dss.PVsystems.Irradiance(1.0)
                continue
            for gen, phases in unit.generators:
                p_kw = q_kvar = 0.0
                for ph in phases:
                    p, q = given.get((pv.name, ph), (avail[pv.name] / n, 0.0))
                    p_kw += p
                    q_kvar += q
                dss.Generators.Name(gen)
                dss.Generators.kW(float(p_kw))
                dss.Generators.kvar(float(q_kvar))
        if self._tracker is not None:
            self._tracker.restore(dss, track or strategy)
        dss_call(self._fail, dss.Solution.Solve)
        converged = bool(dss.Solution.Converged())
        while not converged and self.tolerance_pu < TOLERANCES_PU[-1]:
            self.tolerance_pu = next(t for t in TOLERANCES_PU if t > self.tolerance_pu)
            for engine in (self._dss, self._vv):
                if engine is not None:
                    self._cmd(f"Set Tolerance={self.tolerance_pu:g}", engine)
            dss_call(self._fail, dss.Solution.Solve)
            converged = bool(dss.Solution.Converged())
        if not converged:
            raise DssSolveError(
                f"feeder {self.feeder.name}: period {inputs.period}, strategy {strategy}: OpenDSS did not converge "
                f"({dss.Solution.Iterations()} iterations, {dss.Solution.ControlIterations()} control iterations)"
            )
        result = self._read(dss, strategy, avail)
        if self._tracker is not None:
            moved = self._tracker.record(dss, track or strategy)
            result.update(taps=moved.taps, capacitors_on=moved.capacitors_on, tap_operations=moved.tap_operations,
                          capacitor_operations=moved.capacitor_operations)
        elapsed = _time.perf_counter() - start
        return ACResult(**{**result, "solve_time_s": elapsed, "control_iterations":
                           int(dss.Solution.ControlIterations()), "tolerance_pu": self.tolerance_pu})

    def _setpoint_map(self, setpoints: Setpoints) -> dict[tuple[str, str], tuple[float, float]]:
        if isinstance(setpoints, Mapping):
            return {(str(k[0]), str(k[1])): (float(v[0]), float(v[1])) for k, v in setpoints.items()}
        return {(str(pv), str(ph)): (float(p), float(q)) for pv, _bus, ph, p, q in setpoints}

    def _read(self, dss: Any, strategy: str, avail: Mapping[str, float]) -> dict[str, Any]:
        v_pu: dict[Node, float] = {}
        for node, mag in zip(dss.Circuit.AllNodeNames(), dss.Circuit.AllBusMagPu(), strict=True):
            bus, _, num = node.rpartition(".")
            if num in ("1", "2", "3"):
                key = (bus, PHASES[int(num) - 1])
                if key in self._node_set and mag > 0.0:
                    v_pu[key] = float(mag)
        lo, hi = self.v_band_pu
        values = list(v_pu.values())
        pv_kw: dict[str, float] = {}
        pv_kvar: dict[str, float] = {}
        pv_v: dict[str, float] = {}
        for name, unit in self._pvs.items():
            cls, elems = (("pvsystem", unit.pvsystems) if strategy == "volt-var"
                          else ("generator", [g for g, _ in unit.generators]))
            p = q = 0.0
            vs = []
            for el in elems:
                dss.Circuit.SetActiveElement(f"{cls}.{el}")
                pw = dss.CktElement.Powers()
                nc = dss.CktElement.NumConductors()
                p -= sum(pw[0: 2 * nc: 2])
                q -= sum(pw[1: 2 * nc: 2])
                if strategy == "volt-var":
                    vs.append(self._pv_voltage_pu(dss, unit.twin_base[len(vs)][0]))
            pv_kw[name], pv_kvar[name] = p, q
            if vs:
                pv_v[name] = sum(vs) / len(vs)
        curtailed = sum(max(avail[n] - pv_kw[n], 0.0) for n in pv_kw)
        return {
            "v_pu": v_pu,
            "v_min_pu": min(values) if values else math.nan,
            "v_max_pu": max(values) if values else math.nan,
            "nodes_outside": sum(1 for v in values if v < lo - 1e-9 or v > hi + 1e-9),
            "pv_kw": pv_kw,
            "pv_kvar": pv_kvar,
            "curtailed_kw": curtailed,
            "strategy": strategy,
            "converged": True,
            "pv_v_pu": pv_v or None,
        }

    @staticmethod
    def _pv_voltage_pu(dss: Any, kv: float) -> float:
        """The voltage the active PVSystem's InvControl reads, as OpenDSS computes it: the mean of the
        conductor-to-ground |V| of its phase conductors, in pu of ``kV`` (one phase) or ``kV / sqrt3``."""
        nph = dss.CktElement.NumPhases()
        raw = dss.CktElement.Voltages()
        mags = [abs(complex(raw[2 * k], raw[2 * k + 1])) for k in range(nph)]
        base = kv * 1000.0 if nph == 1 else kv * 1000.0 / math.sqrt(3.0)
        return sum(mags) / nph / base


def ac_correction(
    model_w: Mapping[Node, float], ac: ACResult, *, previous: Mapping[Node, float] | None = None
) -> dict[Node, float]:
    """The AC offset correction (docs/operation.md, "AC correction"): per node ``V_ac^2 - w_lin`` (pu^2).

    ``model_w``: the linear model's w at the operating point whose AC solve is ``ac``. If that model was
    itself corrected by ``previous``, its w is ``w_lin + previous``, and the result is ``previous`` plus the
    remaining difference (the offset of the uncorrected model again). Nodes missing on either side get none.
    """
    prev = previous or {}
    return {
        node: ac.v_pu[node] ** 2 - w + prev.get(node, 0.0)
        for node, w in model_w.items()
        if node in ac.v_pu
    }


def iterated_start(feeder: Feeder, setpoints: Mapping[tuple[str, str], tuple[float, float]]
                   ) -> tuple[dict[Node, float], dict[tuple[str, str], tuple[complex, float]]] | None:
    """Where the AC correction starts: the linear model's own fixed point at the applied setpoints
    (``extods powerflow --iterate``: loss terms re-linearised there, no OpenDSS), as (w per node, its loss
    terms); None where the model has none (its loss terms do not settle). docs/operation.md, "AC correction"."""
    from extods.model.lindist import ModelRangeError, iterated_powerflow

    try:
        model, x, solution = iterated_powerflow(feeder, setpoints)
    except ModelRangeError:
        return None
    return {node: float(x[i]) for i, node in enumerate(model.nodes)}, solution.terms
