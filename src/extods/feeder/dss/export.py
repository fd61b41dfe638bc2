"""Export an extods feeder as a self-contained OpenDSS model, with PV units at given setpoints.

The model is written so that OpenDSS reproduces the feeder file exactly, not the model it was imported
from: a stiff source at ``source.v_pu``; lines with explicit ``rmatrix``/``xmatrix``/``cmatrix`` in ohm and
nF (``units=none length=1``); regulators as fixed-tap transformers (no RegControl); transformers from their
nameplate; loads with their model; capacitors; each PV unit as one single-phase constant-PQ Generator per
phase. Bus base voltages are set bus by bus (``SetkVBase``) so OpenDSS's per-unit voltages are in the
feeder's own bases.

``WRITERS`` lists one writer per element kind, in the order the file needs them; each mirrors the reader
of that kind (``readers.READERS``) and returns its lines.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from extods.feeder.dss.setpoints import DssExportError, Setpoints, check_setpoints
from extods.feeder.model import PHASE_INDEX, SHAPE_KEYS, Branch, Feeder, Load, LoadShape, PVUnit, TransformerUnit
from extods.feeder.phasing import is_floating, leg_voltage_pu, nominal_angles

SQRT3 = math.sqrt(3.0)
#: The frequency the export writes and converts susceptance (b_us) to capacitance (cmatrix) at.
BASE_FREQUENCY_HZ = 60.0
#: Series resistance given to a branch phase whose impedance is zero (OpenDSS needs a finite admittance).
MIN_IMPEDANCE_OHM = 1e-6
MASTER_NAME = "master.dss"

_NAME_OK = re.compile(r"^[A-Za-z0-9_\-+#@$%:()]+$")


def _num(x: float) -> str:
    return f"{x:.12g}"


def _nodes(phases: list[str]) -> str:
    return ".".join(str(PHASE_INDEX[p] + 1) for p in phases)


def _lower_triangle(m: list[list[float]], phases: list[str]) -> str:
    idx = [PHASE_INDEX[p] for p in phases]
    rows = [" ".join(_num(m[i][j]) for j in idx[: k + 1]) for k, i in enumerate(idx)]
    return "[" + " | ".join(rows) + "]"


def _check_names(feeder: Feeder) -> None:
    seen: dict[str, str] = {}
    groups = {
        "bus": [b.name for b in feeder.buses],
        "branch": [b.name for b in feeder.branches],
        "load": [x.name for x in feeder.loads],
        "capacitor": [x.name for x in feeder.capacitors],
        "pv": [x.name for x in feeder.pvs],
        "reactor": [x.name for x in feeder.reactors] + [b.name for b in feeder.branches if b.kind == "reactor"],
    }
    for kind, names in groups.items():
        seen.clear()
        for name in names:
            if not _NAME_OK.match(name):
                raise DssExportError(
                    f"{kind} {name!r}: OpenDSS names may hold letters, digits and _-+#@$%:() only"
                )
            if name.lower() in seen:
                raise DssExportError(f"{kind} {name!r}: same OpenDSS name as {seen[name.lower()]!r} (case-blind)")
            seen[name.lower()] = name


@dataclass(frozen=True)
class ExportContext:
    """What every writer may need: the feeder, its bus bases, and the options of ``export_dss``."""

    feeder: Feeder
    setpoints: Setpoints
    pv_unity: bool
    split_loads: bool
    base_kv: dict[str, float]
    angles: dict[tuple[str, str], float]  # nominal phase angles (split-phase secondaries: 180 degrees apart)
    delta_buses: set[str]  # buses of ungrounded delta systems
    controls: bool = False  # regulators with controls: their RegControls enabled (``export_dss(controls=)``)


Writer = Callable[[ExportContext], list[str]]


def export_dss(
    feeder: Feeder,
    out_dir: str | Path,
    *,
    setpoints: Mapping[tuple[str, str], tuple[float, float]] | None = None,
    pv_unity: bool = True,
    split_loads: bool = False,
    controls: bool = False,
) -> Path:
    """Write ``feeder`` as ``out_dir/master.dss`` and return that path.

    ``setpoints`` maps (pv name, phase) to (p_kw, q_kvar) injected on that phase. A PV phase without a
    setpoint runs at its share of ``kw_available`` (split evenly over the unit's phases) at unity power
    factor if ``pv_unity``, and is left out (zero output) otherwise. ``split_loads`` writes every load as one
    single-phase element per phase or leg (``NAME_a``, ``NAME_ab``, ...), also where all are equal, so each
    can be set on its own later (the AC checker's per-period loads). ``controls``: a regulator that holds
    its own controls (``Branch.controls``) is written as one transformer unit per control with that
    control's tap range, under an enabled RegControl with its settings, so OpenDSS moves its taps; without
    it (the default) every regulator stays at its fixed taps.
    """
    _check_names(feeder)
    setpoints = dict(setpoints or {})
    check_setpoints(feeder, setpoints)
    ctx = ExportContext(
        feeder=feeder,
        setpoints=setpoints,
        pv_unity=pv_unity,
        split_loads=split_loads,
        base_kv={b.name: b.base_kv for b in feeder.buses},
        angles=nominal_angles(feeder),
        delta_buses=ungrounded_delta_buses(feeder),
        controls=controls,
    )
    out: list[str] = []
    for writer in WRITERS:
        out += writer(ctx)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    master = out_dir / MASTER_NAME
    master.write_text("\n".join(out), encoding="utf-8")
    return master


# --- one writer per element kind, in the order OpenDSS needs them (the readers' table: readers.py) ------


def write_source(ctx: ExportContext) -> list[str]:
    """The circuit: a stiff three-phase source at ``source.v_pu`` of its bus base (readers: read_vsource)."""
    feeder = ctx.feeder
    circuit = re.sub(r"[^A-Za-z0-9_]", "_", feeder.name) or "feeder"
    return [
        f"! OpenDSS model of extods feeder {feeder.name!r}, written by extods export-dss.",
        "! Impedances in ohm (units=none, length=1), capacitance in nF; regulators at fixed taps.",
        "Clear",
        f"Set DefaultBaseFrequency={_num(BASE_FREQUENCY_HZ)}",
        f"New Circuit.{circuit} bus1={feeder.source.bus} basekv={_num(ctx.base_kv[feeder.source.bus])} "
        f"pu={_num(feeder.source.v_pu)} phases=3 angle=0 R1=0 X1=0.0001 R0=0 X0=0.0001",
        "",
    ]


def write_lines(ctx: ExportContext) -> list[str]:
    """Lines and switches with explicit matrices (read_line)."""
    out = ["! lines and switches"]
    for br in ctx.feeder.branches:
        if br.kind in ("line", "switch"):
            out += _line(br)
    return out


def write_series_reactors(ctx: ExportContext) -> list[str]:
    """Series reactors (read_reactor, two buses)."""
    series = [br for br in ctx.feeder.branches if br.kind == "reactor"]
    return ["", "! series reactors"] + [_series_reactor(br) for br in series] if series else []


def _transformer_units(ctx: ExportContext) -> list[tuple[Branch, str, str]]:
    """(branch, unit name, DSS line) of every transformer unit, in branch order."""
    to_bus_of = {br.name: br.to_bus for br in ctx.feeder.branches}
    out = []
    for br in ctx.feeder.branches:
        if br.kind in ("regulator", "transformer"):
            if br.mutual is not None and br.transformer is None:
                continue  # the tertiary's branch: its units are written with their twin
            tertiary = to_bus_of[br.mutual.branch] if br.mutual is not None else None
            if ctx.controls and br.controls:
                out += [(br, unit, line) for unit, line in _controlled_regulator(br, ctx.base_kv)]
            else:
                out += [(br, unit, line) for unit, line in _transformer(br, ctx.base_kv, tertiary)]
    return out


def regulator_units(br: Branch) -> list[tuple[str, list[str]]]:
    """(unit name, phases) of each transformer unit a controlled regulator is written as: one per control,
    ``NAME`` for a control of all its phases, else ``NAME_<phases>`` (``NAME_a`` for one phase)."""
    controls = br.controls or []
    if len(controls) == 1 and sorted(controls[0].phases) == sorted(br.phases):
        return [(br.name, list(br.phases))]
    return [(f"{br.name}_{''.join(c.phases)}", list(c.phases)) for c in controls]


def _controlled_regulator(br: Branch, base_kv: Mapping[str, float]) -> list[tuple[str, str]]:
    """(unit name, DSS line) of a regulator with controls: one wye-wye unit per control, its tap range."""
    xf = br.transformer
    if xf is not None and (xf.conn_from, xf.conn_to) != ("wye", "wye"):
        raise DssExportError(f"branch {br.name!r}: only a wye-wye regulator can be written with its controls")
    n = len(br.phases)
    kv_from_ll, kv_to_ll = ((xf.kv_from, xf.kv_to) if xf is not None
                            else (base_kv[br.from_bus], base_kv[br.to_bus]))
    kva = xf.kva if xf is not None else 1000.0 * n
    nominal = kv_to_ll / kv_from_ll
    base_ratio = base_kv[br.to_bus] / base_kv[br.from_bus]
    out = []
    for (name, phases), ctl in zip(regulator_units(br), br.controls or [], strict=True):
        taps = {(br.taps or {}).get(p, 1.0) * base_ratio / nominal for p in phases}
        if len(taps) != 1:
            raise DssExportError(f"branch {br.name!r}: a control moves phases {phases} whose taps differ")
        scale = SQRT3 if (len(phases) == 1 and n >= 2) or (xf is None and len(phases) == 1) else 1.0
        z_base = (kv_to_ll / SQRT3) ** 2 * 1e3 / (kva / n)  # per phase, wye
        i = PHASE_INDEX[phases[0]]
        r_pct = xf.r_percent if xf is not None else max(br.r_ohm[i][i], 0.0) / z_base * 100
        x_pct = xf.x_percent if xf is not None else max(br.x_ohm[i][i], 1e-9) / z_base * 100
        nodes = _nodes(phases)
        out.append((name, (
            f"New Transformer.{name} phases={len(phases)} windings=2 "
            f"buses=[{br.from_bus}.{nodes} {br.to_bus}.{nodes}] conns=[wye wye] "
            f"kvs=[{_num(kv_from_ll / scale)} {_num(kv_to_ll / scale)}] "
            f"kvas=[{_num(kva * len(phases) / n)} {_num(kva * len(phases) / n)}] taps=[1 {_num(taps.pop())}] "
            f"%rs=[{_num(r_pct / 2)} {_num(r_pct / 2)}] xhl={_num(x_pct)} maxtap={_num(ctl.tap_max_pu)} "
            f"mintap={_num(ctl.tap_min_pu)} numtaps={ctl.tap_steps} %noloadloss=0 %imag=0"
        )))
    return out


def write_transformers(ctx: ExportContext) -> list[str]:
    """Regulators (at fixed taps) and transformers (read_transformer)."""
    return ["", "! regulators and transformers"] + [line for _, _, line in _transformer_units(ctx)]


def write_loadshapes(ctx: ExportContext) -> list[str]:
    """The load shapes loads and PV units refer to (read_loadshape)."""
    if not ctx.feeder.loadshapes:
        return []
    return ["", "! load shapes (daily/yearly/duty on loads and PV units; a snapshot solve ignores them)"] + [
        _loadshape(shape) for shape in ctx.feeder.loadshapes
    ]


def write_loads(ctx: ExportContext) -> list[str]:
    """Loads with their model; fixed injections as generators (read_load, read_storage, read_generator)."""
    out = ["", "! loads"]
    for load in ctx.feeder.loads:
        refs = _shape_refs(load)
        lines = _load(load, ctx.base_kv[load.bus], ctx.angles, delta_bus=load.bus in ctx.delta_buses,
                      split=ctx.split_loads)
        out += [line + refs for line in lines]
    return out


def write_capacitors(ctx: ExportContext) -> list[str]:
    """Shunt capacitors, one per phase where the phases differ (read_capacitor)."""
    out = ["", "! capacitors"]
    for cap in ctx.feeder.capacitors:
        kv_ll = ctx.base_kv[cap.bus]
        if ctx.controls and cap.control is not None:  # at its rating, switched as in the base case
            kv = kv_ll if len(cap.phases) > 1 else kv_ll / SQRT3
            state = 1 if any(abs(q) > 1e-9 for q in cap.kvar) else 0
            out.append(
                f"New Capacitor.{cap.name} bus1={cap.bus}.{_nodes(cap.phases)} phases={len(cap.phases)} "
                f"kvar={_num(sum(cap.control.kvar_rated))} kV={_num(kv)} states=[{state}]"
            )
            continue
        if len(set(cap.kvar)) == 1:
            kv = kv_ll if len(cap.phases) > 1 else kv_ll / SQRT3
            out.append(
                f"New Capacitor.{cap.name} bus1={cap.bus}.{_nodes(cap.phases)} phases={len(cap.phases)} "
                f"kvar={_num(sum(cap.kvar))} kV={_num(kv)}"
            )
        else:
            for p, q in zip(cap.phases, cap.kvar, strict=True):
                out.append(
                    f"New Capacitor.{cap.name}_{p} bus1={cap.bus}.{_nodes([p])} phases=1 "
                    f"kvar={_num(q)} kV={_num(kv_ll / SQRT3)}"
                )
    return out


def write_shunt_reactors(ctx: ExportContext) -> list[str]:
    """Shunt reactors, magnetizing branches among them: R + jX per phase to ground (read_reactor)."""
    if not ctx.feeder.reactors:
        return []
    out = ["", "! shunt reactors (wye, grounded): R + jX per phase to ground"]
    for rx in ctx.feeder.reactors:
        kv_ln = ctx.base_kv[rx.bus] / SQRT3
        for p, kw, kvar in zip(rx.phases, rx.kw, rx.kvar, strict=True):
            s_va = complex(kw, kvar) * 1e3
            if s_va == 0:
                continue
            z = (kv_ln * 1e3) ** 2 / s_va.conjugate()
            name = rx.name if len(rx.phases) == 1 else f"{rx.name}_{p}"
            out.append(f"New Reactor.{name} phases=1 bus1={rx.bus}.{_nodes([p])} R={_num(z.real)} X={_num(z.imag)}")
    return out


def write_pv_units(ctx: ExportContext) -> list[str]:
    """PV units at their setpoints as constant-PQ generators (read_pvsystem, read_generator)."""
    out = ["", "! PV units: one single-phase constant-PQ generator per phase (three-phase delta on delta systems)"]
    for pv in ctx.feeder.pvs:
        refs = _shape_refs(pv)
        out += [line + refs for line in _pv_unit(ctx, pv)]
    return out


def write_regulator_controls(ctx: ExportContext) -> list[str]:
    """Disabled RegControls: they mark the regulators (read_transformer), whose taps stay fixed; with
    ``controls``, a regulator's own controls enabled with their settings (read_reg_control)."""
    controls = []
    for br, unit, _ in _transformer_units(ctx):
        if br.kind != "regulator":
            continue
        if ctx.controls and br.controls:
            ctl = br.controls[[name for name, _ in regulator_units(br)].index(unit)]
            controls.append(
                f"New RegControl.{unit} transformer={unit} winding=2 vreg={_num(ctl.vreg_v)} band={_num(ctl.band_v)} "
                f"ptratio={_num(ctl.pt_ratio)} ctprim={_num(ctl.ct_primary_a)} R={_num(ctl.r_v)} X={_num(ctl.x_v)} "
                f"delay={_num(ctl.delay_s)} ptphase={ctl.pt_phase}"
            )
        else:
            controls.append(f"New RegControl.{unit} transformer={unit} winding=2 enabled=no")
    if not controls:
        return []
    head = "! disabled controls: they mark those transformers as regulators; the taps stay fixed"
    if any("enabled=no" not in line for line in controls):
        head = "! regulator controls: enabled ones move their taps; disabled ones only mark a regulator at fixed taps"
    return ["", head, *controls]


def write_capacitor_controls(ctx: ExportContext) -> list[str]:
    """With ``controls``: each capacitor's own CapControl (read_cap_control); none otherwise."""
    if not ctx.controls:
        return []
    out = []
    for cap in ctx.feeder.capacitors:
        c = cap.control
        if c is None:
            continue
        out.append(
            f"New CapControl.{cap.name}_ctrl capacitor={cap.name} element=line.{c.element} terminal={c.terminal} "
            f"type={c.mode} ONsetting={_num(c.on_setting)} OFFsetting={_num(c.off_setting)} "
            f"PTratio={_num(c.pt_ratio)} CTratio={_num(c.ct_ratio)} Delay={_num(c.delay_s)} "
            f"DelayOFF={_num(c.delay_off_s)} VoltOverride={'yes' if c.voltage_override else 'no'} "
            f"Vmin={_num(c.v_min_v)} Vmax={_num(c.v_max_v)} PTPhase={c.pt_phase} CTPhase={c.ct_phase}"
        )
    return ["", "! capacitor controls", *out] if out else []


def write_open_switches(ctx: ExportContext) -> list[str]:
    """Open the switches that are open (read_line: an open terminal)."""
    opened = [br.name for br in ctx.feeder.branches if br.kind in ("line", "switch") and not br.closed]
    return ["", "! open switches"] + [f"Open Line.{name} 1" for name in opened] if opened else []


def write_bases_and_solve(ctx: ExportContext) -> list[str]:
    """Each bus's own base voltage and coordinates (read_buses), then the solve."""
    buses = ctx.feeder.buses
    out = [
        "",
        f"Set VoltageBases=[{', '.join(_num(v) for v in sorted(set(ctx.base_kv.values()), reverse=True))}]",
        "CalcVoltageBases",
    ]
    out += [f"SetkVBase bus={b.name} kVLL={_num(b.base_kv)}" for b in buses]
    out += [f"SetBusXY bus={b.name} x={_num(b.x)} y={_num(b.y)}" for b in buses if b.x is not None and b.y is not None]
    return [*out, "", "Set MaxIterations=1000", "Solve", ""]


#: the writers, in file order
WRITERS: tuple[Writer, ...] = (
    write_source,
    write_lines,
    write_series_reactors,
    write_transformers,
    write_loadshapes,
    write_loads,
    write_capacitors,
    write_shunt_reactors,
    write_pv_units,
    write_regulator_controls,
    write_capacitor_controls,
    write_open_switches,
    write_bases_and_solve,
)


def _pv_unit(ctx: ExportContext, pv: PVUnit) -> list[str]:
    """The generators of one PV unit: per phase, one 240 V unit across a split-phase pair, or delta."""
    n = len(pv.phases)
    base_kv = ctx.base_kv[pv.bus]
    values: dict[str, tuple[float, float]] = {}
    for p in pv.phases:
        if (pv.name, p) in ctx.setpoints:
            values[p] = ctx.setpoints[(pv.name, p)]
        elif ctx.pv_unity:
            values[p] = (pv.kw_available / n, 0.0)
    if not values:
        return []
    if pv.bus in ctx.delta_buses and n == 3 and len(values) == 3:
        # a delta winding has no ground: a wye generator would inject into the floating neutral
        return [
            f"New Generator.{pv.name} bus1={pv.bus}.1.2.3 phases=3 conn=delta kV={_num(base_kv)} "
            f"kW={_num(sum(v[0] for v in values.values()))} kvar={_num(sum(v[1] for v in values.values()))} "
            f"kva={_num(pv.kva_rating)} model=1 vminpu=0.5 vmaxpu=1.5"
        ]
    if n == 2 and len(values) == 2 and len(set(values.values())) == 1:
        x, y = pv.phases
        leg = leg_voltage_pu(ctx.angles[(pv.bus, x)], ctx.angles[(pv.bus, y)])
        if abs(leg - 2.0) < 1e-6:
            # one 240 V inverter across the two legs of a split-phase secondary (its legs carry equal power)
            return [
                f"New Generator.{pv.name} bus1={pv.bus}.{_nodes(pv.phases)} phases=1 "
                f"kV={_num(leg * base_kv / SQRT3)} kW={_num(2 * values[x][0])} "
                f"kvar={_num(2 * values[x][1])} kva={_num(pv.kva_rating)} model=1 vminpu=0.5 vmaxpu=1.5"
            ]
    return [
        f"New Generator.{pv.name}_{p} bus1={pv.bus}.{_nodes([p])} phases=1 "
        f"kV={_num(base_kv / SQRT3)} kW={_num(p_kw)} kvar={_num(q_kvar)} "
        f"kva={_num(pv.kva_rating / n)} model=1 vminpu=0.5 vmaxpu=1.5"
        for p, (p_kw, q_kvar) in values.items()
    ]


def ungrounded_delta_buses(feeder: Feeder) -> set[str]:
    """Buses behind a transformer whose to-side winding is delta, through lines and switches (no ground)."""
    children: dict[str, list[Branch]] = {}
    for br in feeder.branches:
        if br.closed:
            children.setdefault(br.from_bus, []).append(br)
    stack = [
        br.to_bus
        for br in feeder.branches
        if br.closed and ((br.transformer and br.transformer.conn_to == "delta") or is_floating(br))
    ]
    out = set(stack)
    while stack:
        for br in children.get(stack.pop(), []):
            if br.transformer is None and br.coupling is None and br.to_bus not in out:
                out.add(br.to_bus)
                stack.append(br.to_bus)
    return out


def _series_reactor(br: Branch) -> str:
    """A series reactor: ``R``/``X`` per phase when its matrices are diagonal and equal, else a Line.

    (An OpenDSS Reactor given by Rmatrix/Xmatrix does not behave as the series impedance it states.)
    """
    nodes = _nodes(br.phases)
    idx = [PHASE_INDEX[p] for p in br.phases]
    diag_r = {br.r_ohm[i][i] for i in idx}
    diag_x = {br.x_ohm[i][i] for i in idx}
    off = [v for m in (br.r_ohm, br.x_ohm) for i in idx for j in idx if i != j for v in (m[i][j],)]
    if len(diag_r) == 1 and len(diag_x) == 1 and not any(off):
        return (
            f"New Reactor.{br.name} phases={len(br.phases)} bus1={br.from_bus}.{nodes} bus2={br.to_bus}.{nodes} "
            f"R={_num(diag_r.pop())} X={_num(diag_x.pop())}"
        )
    head = f"New Line.{br.name} phases={len(br.phases)} bus1={br.from_bus}.{nodes} bus2={br.to_bus}.{nodes}"
    zero = [[0.0] * 3 for _ in range(3)]
    return "! a series reactor with coupled phases: written as a line\n" + _matrix_line(
        head, br.r_ohm, br.x_ohm, zero, br.phases
    )


def _sequence_form(m: list[list[float]], phases: list[str]) -> tuple[float, float] | None:
    """(self, mutual) if ``m`` on ``phases`` has one diagonal and one off-diagonal value, else None."""
    idx = [PHASE_INDEX[p] for p in phases]
    diag = [m[i][i] for i in idx]
    off = [m[i][j] for i in idx for j in idx if i != j]
    scale = max(abs(v) for v in diag + off + [1e-30])

    def same(vals: list[float]) -> bool:
        return max(vals) - min(vals) <= 1e-9 * scale

    if not same(diag) or (off and not same(off)):
        return None
    return sum(diag) / len(diag), (sum(off) / len(off) if off else 0.0)


def _line(br: Branch) -> list[str]:
    r = [row[:] for row in br.r_ohm]
    x = [row[:] for row in br.x_ohm]
    for p in br.phases:
        i = PHASE_INDEX[p]
        if abs(r[i][i]) < 1e-12 and abs(x[i][i]) < 1e-12:
            r[i][i] = MIN_IMPEDANCE_OHM
    # total shunt susceptance in uS -> capacitance in nF at the base frequency
    c_scale = 1e3 / (2 * math.pi * BASE_FREQUENCY_HZ)
    c = [[v * c_scale for v in row] for row in (br.b_us or [[0.0] * 3 for _ in range(3)])]
    nodes = _nodes(br.phases)
    head = f"New Line.{br.name} phases={len(br.phases)} bus1={br.from_bus}.{nodes} bus2={br.to_bus}.{nodes}"
    if br.kind == "switch":
        # OpenDSS replaces a switch's impedance matrices by its own; sequence data after switch=yes stick
        seq = [_sequence_form(m, br.phases) for m in (r, x, c)]
        if all(s is not None for s in seq):
            (rs, rm), (xs, xm), (cs, cm) = seq  # type: ignore[misc]
            return [
                f"{head} switch=yes r1={_num(rs - rm)} r0={_num(rs + 2 * rm)} x1={_num(xs - xm)} "
                f"x0={_num(xs + 2 * xm)} c1={_num(cs - cm)} c0={_num(cs + 2 * cm)} units=none length=1"
            ]
        note = "! a switch whose impedance matrix is not of sequence form: written as a plain line"
        return [note, _matrix_line(head, r, x, c, br.phases)]
    return [_matrix_line(head, r, x, c, br.phases)]


def _matrix_line(
    head: str, r: list[list[float]], x: list[list[float]], c: list[list[float]], phases: list[str]
) -> str:
    return (
        f"{head} rmatrix={_lower_triangle(r, phases)} xmatrix={_lower_triangle(x, phases)} "
        f"cmatrix={_lower_triangle(c, phases)} units=none length=1"
    )


def _transformer(br: Branch, base_kv: Mapping[str, float], tertiary: str | None = None) -> list[tuple[str, str]]:
    """(unit name, DSS line) of each OpenDSS transformer written for ``br``.

    One n-phase transformer if all phases share a tap, else one single-phase unit per phase (wye-wye only;
    a wye-wye pair of phases is always written as two units, avoiding OpenDSS's two-phase transformer).
    """
    n = len(br.phases)
    taps = {p: (br.taps or {}).get(p, 1.0) for p in br.phases}
    xf = br.transformer
    fixed = "maxtap=1.5 mintap=0.5 %noloadloss=0 %imag=0"

    def unit(name: str, phases: list[str], conns: tuple[str, str], kvs: tuple[float, float], kva: float,
             tap: float, r_percent: float, x_percent: float) -> tuple[str, str]:
        nodes = _nodes(phases)
        return name, (
            f"New Transformer.{name} phases={len(phases)} windings=2 "
            f"buses=[{br.from_bus}.{nodes} {br.to_bus}.{nodes}] conns=[{conns[0]} {conns[1]}] "
            f"kvs=[{_num(kvs[0])} {_num(kvs[1])}] kvas=[{_num(kva)} {_num(kva)}] taps=[1 {_num(tap)}] "
            f"%rs=[{_num(r_percent / 2)} {_num(r_percent / 2)}] xhl={_num(x_percent)} {fixed}"
        )

    if xf is not None and xf.units:
        return [_unit(br, u, tertiary) for u in xf.units]
    if xf is None:
        # no nameplate: single-phase wye units at the bus base voltages, impedance from r_ohm / x_ohm
        kva_unit = 1000.0
        kvs = (base_kv[br.from_bus] / SQRT3, base_kv[br.to_bus] / SQRT3)
        z_base = kvs[1] ** 2 * 1e3 / kva_unit
        out = []
        for p in br.phases:
            i = PHASE_INDEX[p]
            r_pct = max(br.r_ohm[i][i], 0.0) / z_base * 100
            x_pct = max(br.x_ohm[i][i], 1e-9) / z_base * 100
            out.append(unit(f"{br.name}_{p}", [p], ("wye", "wye"), kvs, kva_unit, taps[p], r_pct, x_pct))
        return out
    # winding-2 tap that gives the ratio ``taps`` (in pu of the bus bases) with this nameplate
    base_ratio = base_kv[br.to_bus] / base_kv[br.from_bus]
    nominal = xf.kv_to / xf.kv_from
    winding_tap = {p: t * base_ratio / nominal for p, t in taps.items()}
    conns = (xf.conn_from, xf.conn_to)
    wye_wye = conns == ("wye", "wye")
    if len(set(winding_tap.values())) == 1 and not (n == 2 and wye_wye):
        tap = next(iter(winding_tap.values()))
        kvs = (xf.kv_from, xf.kv_to)
        return [unit(br.name, br.phases, conns, kvs, xf.kva, tap, xf.r_percent, xf.x_percent)]
    if not wye_wye:
        raise DssExportError(
            f"branch {br.name!r}: taps differ by phase on a {conns[0]}-{conns[1]} transformer; "
            "only wye-wye banks can be written as single-phase units"
        )
    kv_scale = SQRT3 if n >= 2 else 1.0
    kvs = (xf.kv_from / kv_scale, xf.kv_to / kv_scale)
    return [
        unit(f"{br.name}_{p}", [p], conns, kvs, xf.kva / n, winding_tap[p], xf.r_percent, xf.x_percent)
        for p in br.phases
    ]


def _unit(br: Branch, unit: TransformerUnit, tertiary: str | None) -> tuple[str, str]:
    """An OpenDSS transformer unit exactly as the importer read it (nodes, connections, windings, taps)."""
    bus = {"from": br.from_bus, "to": br.to_bus, "tertiary": tertiary}
    if tertiary is None and any(w.end == "tertiary" for w in unit.windings):
        raise DssExportError(f"branch {br.name!r}: unit {unit.name!r} has a tertiary winding but no mutual branch")
    buses = " ".join(f"{bus[w.end]}.{'.'.join(str(n) for n in w.nodes)}" for w in unit.windings)
    neutrals = "".join(
        f" wdg={i} rneut={_num(w.rneut_ohm)} xneut={_num(w.xneut_ohm or 0.0)}"
        for i, w in enumerate(unit.windings, start=1)
        if w.rneut_ohm is not None
    )
    x_names = ("xhl",) if len(unit.windings) == 2 else ("xhl", "xht", "xlt")
    reactances = " ".join(f"{k}={_num(v)}" for k, v in zip(x_names, unit.x_percent, strict=True))

    def listed(values: list[float]) -> str:
        return "[" + " ".join(_num(v) for v in values) + "]"

    return unit.name, (
        f"New Transformer.{unit.name} phases={unit.phases} windings={len(unit.windings)} buses=[{buses}] "
        f"conns=[{' '.join(w.conn for w in unit.windings)}] kvs={listed([w.kv for w in unit.windings])} "
        f"kvas={listed([w.kva for w in unit.windings])} %rs={listed([w.r_percent for w in unit.windings])} "
        f"taps={listed([w.tap for w in unit.windings])} {reactances} maxtap=1.5 mintap=0.5 %noloadloss=0 %imag=0 "
        f"ppm_antifloat={_num(unit.ppm_antifloat)}{neutrals}"
    )


def _loadshape(shape: LoadShape) -> str:
    """One OpenDSS Loadshape (fixed interval in seconds, or an hour per point)."""
    pts = f"npts={len(shape.mult)} "
    if shape.interval_s is not None:
        pts += f"sinterval={_num(shape.interval_s)}"
    else:
        assert shape.hour is not None
        pts += f"hour=[{' '.join(_num(h) for h in shape.hour)}]"
    line = f"New Loadshape.{shape.name} {pts} mult=[{' '.join(_num(v) for v in shape.mult)}]"
    if shape.qmult is not None:
        line += f" qmult=[{' '.join(_num(v) for v in shape.qmult)}]"
    return line + (" useactual=yes" if shape.use_actual else "")


def _shape_refs(el: Load | PVUnit) -> str:
    return "".join(f" {key}={getattr(el, key)}" for key in SHAPE_KEYS if getattr(el, key) is not None)


_MODEL_CODE = {"constant_power": 1, "constant_impedance": 2, "constant_current": 5}
_LEG_NODES = {("a", "b"): "1.2", ("b", "c"): "2.3", ("c", "a"): "3.1", ("a", "c"): "1.3"}


def _load(
    load: Load,
    kv_ll: float,
    angles: Mapping[tuple[str, str], float] | None = None,
    *,
    delta_bus: bool = False,
    split: bool = False,
) -> list[str]:
    """One OpenDSS load if every phase (leg) has the same power, else one single-phase load per entry."""
    model = _MODEL_CODE[load.model]
    limits = "".join(
        f" {key}={_num(v)}" for key, v in (("vminpu", load.vmin_pu), ("vmaxpu", load.vmax_pu), ("vlowpu", load.vlow_pu))
        if v is not None
    )
    n = len(load.phases)
    uniform = len(set(zip(load.kw, load.kvar, strict=True))) == 1 and not split
    if load.connection == "wye" and load.model == "constant_power" and all(kw < 0 for kw in load.kw):
        # a fixed injection (an imported generator or storage unit): written as the constant-PQ generators it
        # is; OpenDSS converges badly with negative-power loads, whose admittance goes into the Y matrix
        if delta_bus and n == 3:
            # an ungrounded delta system has no ground to inject into: one balanced three-phase delta unit
            return [
                f"New Generator.{load.name} bus1={load.bus}.1.2.3 phases=3 conn=delta kV={_num(kv_ll)} "
                f"kW={_num(-sum(load.kw))} kvar={_num(-sum(load.kvar))} model=1{limits}"
            ]
        return [
            f"New Generator.{load.name}_{p} bus1={load.bus}.{_nodes([p])} phases=1 kV={_num(kv_ll / SQRT3)} "
            f"kW={_num(-kw)} kvar={_num(-kvar)} model=1{limits}"
            for p, kw, kvar in zip(load.phases, load.kw, load.kvar, strict=True)
        ]
    if load.connection == "wye":
        if uniform:
            kv = kv_ll if n > 1 else kv_ll / SQRT3
            return [
                f"New Load.{load.name} bus1={load.bus}.{_nodes(load.phases)} phases={n} conn=wye "
                f"model={model} kV={_num(kv)} kW={_num(sum(load.kw))} kvar={_num(sum(load.kvar))}{limits}"
            ]
        return [
            f"New Load.{load.name}_{p} bus1={load.bus}.{_nodes([p])} phases=1 conn=wye model={model} "
            f"kV={_num(kv_ll / SQRT3)} kW={_num(kw)} kvar={_num(kvar)}{limits}"
            for p, kw, kvar in zip(load.phases, load.kw, load.kvar, strict=True)
        ]
    if n == 3 and uniform:
        return [
            f"New Load.{load.name} bus1={load.bus}.1.2.3 phases=3 conn=delta model={model} "
            f"kV={_num(kv_ll)} kW={_num(sum(load.kw))} kvar={_num(sum(load.kvar))}{limits}"
        ]
    legs = load.legs()
    lines = []
    for leg, kw, kvar in zip(legs, load.kw, load.kvar, strict=True):
        name = load.name if len(legs) == 1 else f"{load.name}_{''.join(leg)}"
        # the leg's voltage at 1 pu: kv_ll on a three-phase bus, twice the phase voltage on a split-phase one
        kv = kv_ll
        if angles is not None:
            kv = leg_voltage_pu(angles[(load.bus, leg[0])], angles[(load.bus, leg[1])]) * kv_ll / SQRT3
        lines.append(
            f"New Load.{name} bus1={load.bus}.{_LEG_NODES[tuple(leg)]} phases=1 conn=delta model={model} "
            f"kV={_num(kv)} kW={_num(kw)} kvar={_num(kvar)}{limits}"
        )
    return lines
