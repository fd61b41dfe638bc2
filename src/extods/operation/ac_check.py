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
- ``"volt-watt"``: the same twins under IEEE 1547-2018 Volt-VAR and Volt-Watt together (category B default
  curves, ``CombiMode=VV_VW``), in a third engine;
- ``"pf-0.95-absorbing"``: the same twins at a fixed power factor of 0.95, absorbing, without an InvControl
  (power-factor priority), in a fourth.

The curves and the controls are in ``extods.operation.inverter_controls``. Every solve also reports the
network's losses (OpenDSS's circuit losses) and the tap of every regulator (the ratio of the winding its
RegControl controls, and the control's tap step, whether that control is enabled or not).

Regulators and capacitors are held per period as the feeder file states them (``devices="fixed"``, the
default): the export writes regulators at their fixed taps (their RegControls disabled) and capacitors
without CapControl, which is what the LinDist3Flow model assumes. With ``devices="own-controls"`` the
regulators that hold their controls in the feeder file move their taps in OpenDSS's control loop, each
strategy from its own previous state (``extods.operation.devices``). docs/operation.md ("AC check")
documents all of it.
"""

from __future__ import annotations

import concurrent.futures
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
from extods.operation.inverter_controls import LOCAL_CONTROLS, VOLT_VAR_B, volt_var_q_pu
from extods.operation.profiles import PeriodInputs

__all__ = ["STRATEGIES", "VOLT_VAR_B", "ACChecker", "ACResult", "ac_correction", "iterated_start", "volt_var_q_pu"]

Node = tuple[str, str]
Setpoint = tuple[str, str, str, float, float]  # pv, bus, phase, p_kw, q_kvar
Setpoints = Sequence[Setpoint] | Mapping[tuple[str, str], tuple[float, float]]  # rows, or {(pv, phase): (p, q)}
Strategy = Literal["setpoints", "no-control", "volt-var", "volt-watt", "pf-0.95-absorbing"]
#: how ACChecker.solve can run the PV units: given setpoints, no control, or one of the local controls
STRATEGIES: tuple[str, ...] = ("setpoints", "no-control", *LOCAL_CONTROLS)
#: control iterations OpenDSS may take for the Volt-VAR loop to settle
MAX_CONTROL_ITER = 500
#: OpenDSS's power flow tolerance (pu voltage change between iterations; its default is 1e-4), tightest first:
#: a feeder that does not converge at one (IEEE 9500 stalls below 1e-5) is solved at the next from then on
TOLERANCES_PU = (1e-8, 1e-6, 1e-5, 1e-4)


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
    pv_v_pu: dict[str, float] | None = None  # local controls: the voltage each unit's control saw (its own base)
    tolerance_pu: float = 1e-8  # the OpenDSS tolerance it was solved to
    available_kw: float = 0.0  # the units' available power, each capped at its kVA rating, summed
    losses_kw: float = math.nan  # the network's losses, OpenDSS's Circuit.Losses (every line, transformer, ...)
    source_kw: float = math.nan  # active power the source (substation) feeds in, OpenDSS's Circuit.TotalPower
    tap_ratios_pu: dict[str, float] = field(default_factory=dict)  # regulator (RegControl) -> its winding's tap
    tap_steps_pu: dict[str, float] = field(default_factory=dict)  # regulator -> one tap step, (max - min) / taps
    taps_controlled: bool = False  # some RegControl is enabled (else the taps stay where the feeder file put them)
    worst_violation_pu: float = 0.0  # the largest distance of a node's |V| outside the band (0: none outside)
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
    pvsystems: list[str]  # local-control twins, in the order of the generators (two for a split-phase one)
    twin_base: list[tuple[float, float]] = field(default_factory=list)  # per twin: its kV, share of the unit
    twins: list[tuple[str, str, int, str, float, float]] = field(default_factory=list)  # name, bus, phases, conn,
    # kV, kVA of each twin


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
        self._local: dict[str, Any] = {}  # a local control's engine, compiled at its first solve
        self._local_loads: dict[str, dict[str, list[tuple[str, str, int]]]] = {}
        # tight enough that the constant-PQ generators give their setpoints to 1e-6 of their size
        self.tolerance_pu = TOLERANCES_PU[0]
        self._dss: Any = self._compile(feeder)
        self._tracker = DeviceTracker.of(feeder, self._dss) if devices == "own-controls" else None
        self._load_elems = self._map_loads()
        self._pvs = self._map_pvs()
        self.nodes: list[Node] = [(b.name, p) for b in feeder.buses for p in b.phases]
        self._node_set = set(self.nodes)
        ratios, steps, _ = self._taps(self._dss)
        self.initial_tap_ratios_pu: dict[str, float] = ratios  # the feeder file's taps
        self.tap_steps_pu: dict[str, float] = steps

    def __del__(self) -> None:
        engines = [self.__dict__.get("_dss"), *self.__dict__.get("_local", {}).values()]
        _IDLE_ENGINES.extend(engine for engine in engines if engine is not None)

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

    def _twin_specs(self) -> None:
        """The PVSystem twin(s) of every PV generator of the main engine (same terminals, kV, kVA), once."""
        main = self._dss
        for unit in self._pvs.values():
            if unit.twins:
                continue
            for gen, unit_phases in unit.generators:
                main.Generators.Name(gen)
                bus = main.CktElement.BusNames()[0]
                conn = "delta" if main.Generators.IsDelta() else "wye"
                kva = float(main.Generators.kva())
                kv = float(main.Generators.kV())
                nph = int(main.Generators.Phases())
                bus_name, *node_text = bus.split(".")
                nodes = [int(n) for n in node_text]
                if nph == 1 and len(nodes) == 2 and all(1 <= n <= 3 for n in nodes):
                    # one inverter across two phases (a 240 V split-phase unit): OpenDSS's InvControl reads a
                    # single-phase unit's first conductor to ground against its kV, so the twin is one unit per
                    # leg, leg to ground, each with half the rating
                    kv_leg = self.feeder.bus(bus_name).base_kv / math.sqrt(3.0)
                    twins = [(f"vv_{gen}_{k}", f"{bus_name}.{n}", 1, conn, kv_leg, kva / 2)
                             for k, n in enumerate(nodes)]
                else:
                    twins = [(f"vv_{gen}", bus, nph, conn, kv, kva)]
                for twin in twins:
                    unit.twins.append(twin)
                    unit.pvsystems.append(twin[0])
                    unit.twin_base.append((twin[4], len(unit_phases) / len(unit.phases) / len(twins)))

    def _setup_local(self, strategy: str) -> Any:
        """The engine of a local inverter control (``inverter_controls.LOCAL_CONTROLS``): the feeder without its
        PV generators, a PVSystem twin of every PV generator of the main engine and the control over them.

        One engine per control, so that nothing is ever disabled or enabled (OpenDSS 0.9.4 crashes on an
        InvControl whose DERList names a disabled PVSystem)."""
        control = LOCAL_CONTROLS[strategy]
        self._twin_specs()
        engine = self._compile(self.feeder.with_pvs([]))
        try:
            names = []
            for unit in self._pvs.values():
                for twin, spec, phases, conn, kv_t, kva_t in unit.twins:
                    self._cmd(
                        f"New PVSystem.{twin} bus1={spec} phases={phases} conn={conn} kV={kv_t:.10g} "
                        f"kVA={kva_t:.10g} kvarMax={kva_t:.10g} kvarMaxAbs={kva_t:.10g} Pmpp={kva_t:.10g} "
                        "irradiance=1 pf=1 %cutin=0 %cutout=0 vminpu=0.5 vmaxpu=1.5 WattPriority=no "
                        f"{control.twin_properties}", engine)
                    names.append(f"PVSystem.{twin}")
            for cmd in control.commands(names):
                self._cmd(cmd, engine)
            loads = self._map_loads(engine)
        except BaseException:
            _IDLE_ENGINES.append(engine)
            raise
        self._local[strategy] = engine
        self._local_loads[strategy] = loads
        return engine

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
        local = strategy in LOCAL_CONTROLS
        dss = (self._local.get(strategy) or self._setup_local(strategy)) if local else self._dss
        self._set_loads(dss, self._local_loads[strategy] if local else self._load_elems, inputs)
        avail = self.available_kw(inputs)
        if strategy == "setpoints":
            assert setpoints is not None
            given = self._setpoint_map(setpoints)
        else:
            given = {}
        for pv in self.feeder.pvs:
            unit = self._pvs[pv.name]
            n = len(pv.phases)
            if local:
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
            for engine in (self._dss, *self._local.values()):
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
            cls, elems = (("pvsystem", unit.pvsystems) if strategy in LOCAL_CONTROLS
                          else ("generator", [g for g, _ in unit.generators]))
            p = q = 0.0
            vs = []
            for el in elems:
                dss.Circuit.SetActiveElement(f"{cls}.{el}")
                pw = dss.CktElement.Powers()
                nc = dss.CktElement.NumConductors()
                p -= sum(pw[0: 2 * nc: 2])
                q -= sum(pw[1: 2 * nc: 2])
                if strategy in LOCAL_CONTROLS:
                    vs.append(self._pv_voltage_pu(dss, unit.twin_base[len(vs)][0]))
            pv_kw[name], pv_kvar[name] = p, q
            if vs:
                pv_v[name] = sum(vs) / len(vs)
        curtailed = sum(max(avail[n] - pv_kw[n], 0.0) for n in pv_kw)
        ratios, steps, controlled = self._taps(dss)
        return {
            "v_pu": v_pu,
            "v_min_pu": min(values) if values else math.nan,
            "v_max_pu": max(values) if values else math.nan,
            "nodes_outside": sum(1 for v in values if v < lo - 1e-9 or v > hi + 1e-9),
            "worst_violation_pu": max((max(lo - v, v - hi, 0.0) for v in values), default=0.0),
            "pv_kw": pv_kw,
            "pv_kvar": pv_kvar,
            "curtailed_kw": curtailed,
            "strategy": strategy,
            "converged": True,
            "pv_v_pu": pv_v or None,
            "available_kw": float(sum(avail.values())),
            "losses_kw": float(dss.Circuit.Losses()[0]) / 1000.0,
            "source_kw": -float(dss.Circuit.TotalPower()[0]),
            "tap_ratios_pu": ratios,
            "tap_steps_pu": steps,
            "taps_controlled": controlled,
        }

    @staticmethod
    def _taps(dss: Any) -> tuple[dict[str, float], dict[str, float], bool]:
        """Every regulator's tap (the ratio of the winding its RegControl names), the size of one tap step of
        that winding, and whether any of the controls is enabled."""
        ratios: dict[str, float] = {}
        steps: dict[str, float] = {}
        controlled = False
        for name in dss.RegControls.AllNames():
            if name.lower() == "none":
                continue
            dss.RegControls.Name(name)
            winding = int(dss.RegControls.Winding())
            dss.Transformers.Name(dss.RegControls.Transformer())
            dss.Transformers.Wdg(winding)
            ratios[name] = float(dss.Transformers.Tap())
            steps[name] = (float(dss.Transformers.MaxTap()) - float(dss.Transformers.MinTap())) / max(
                int(dss.Transformers.NumTaps()), 1)
            dss.Circuit.SetActiveElement(f"RegControl.{name}")
            controlled = controlled or bool(dss.CktElement.Enabled())
        return ratios, steps, controlled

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
