"""Import an OpenDSS model into the extods feeder format.

OpenDSS itself compiles and solves the model; every element is then read back FROM THE ENGINE (never by
parsing the DSS text), so line codes, geometries, units, ``like=`` and in-line RPN math are all handled
the way OpenDSS handles them. ``import_dss`` is a short pipeline:

1. ``solve_master``: run the master to its snapshot (``script.py``), open the named switches, solve;
2. ``read_buses``: every bus's base voltage, phases and coordinates;
3. ``read_elements``: every enabled element through its reader (the table in ``readers.py``);
4. ``assemble_feeder`` (``assemble.py``): merge banks, orient away from the source, validate.

Anything the format cannot hold is either a one-line DssImportError naming the element, or a documented
approximation announced with a DssImportWarning.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from extods.feeder.dss.assemble import assemble_feeder
from extods.feeder.dss.engine import MAX_CONTROL_ITER, dss_call, dss_engine, is_engine_error, one_line, query
from extods.feeder.dss.raw import DssImportError, DssImportWarning, RawModel, ReadContext
from extods.feeder.dss.read_branches import reread_open_lines
from extods.feeder.dss.readers import READERS
from extods.feeder.dss.script import run_snapshot
from extods.feeder.model import PHASES, Feeder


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
    with dss_engine() as dss, one_line_errors(str(master)):
        solve_master(dss, master, open_switches, bus_coords)
        raw = RawModel(master=master, circuit=dss.Circuit.Name())
        read_buses(dss, raw)
        read_elements(dss, raw)
    with one_line_errors(f"{master}: assembling the feeder"):
        return assemble_feeder(raw, name or raw.circuit)


@contextmanager
def one_line_errors(where: str) -> Iterator[None]:
    """Any failure inside becomes a one-line DssImportError starting with ``where`` (no traceback reaches a
    user): a DssImportError passes as it is, a pydantic error gives its first message, an engine error or
    an unforeseen one (a reader's bug on a model nobody tried) its type and text."""
    try:
        yield
    except DssImportError:
        raise
    except ValidationError as exc:
        first = exc.errors()[0]
        raise DssImportError(f"{where}: {first['msg']}") from None
    except OSError as exc:  # a file the master reads, or the master itself
        raise DssImportError(f"{where}: cannot read {exc.filename or 'a file'} ({exc.strerror or exc})") from None
    except (ArithmeticError, LookupError, ValueError, TypeError, AssertionError, np.linalg.LinAlgError) as exc:
        raise DssImportError(f"{where}: cannot be imported ({type(exc).__name__}: {one_line(exc)})") from None
    except Exception as exc:
        if not is_engine_error(exc):
            raise
        raise DssImportError(f"{where}: OpenDSS: {one_line(exc)}") from None


def solve_master(dss: Any, master: Path, open_switches: Sequence[str], bus_coords: str | Path | None) -> None:
    """Run ``master`` to its snapshot in ``dss``, load ``bus_coords``, open ``open_switches`` and solve."""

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


def read_reg_control(ctx: ReadContext, ctl: str, transformer: str) -> dict[str, Any] | None:
    """The settings of the active RegControl (``RegulatorControl``'s fields, its phases set by the
    transformer's reader), or None for a disabled one (the export's marks) or one the format cannot hold
    (a remote monitored bus, a tap on winding 1: a one-line warning, the regulator stays at its tap)."""
    dss = ctx.dss
    element = f"regcontrol.{ctl}"
    dss.Circuit.SetActiveElement(element)
    if not dss.CktElement.Enabled():
        return None
    if dss.RegControls.MonitoredBus() or dss.RegControls.TapWinding() != 2 or dss.RegControls.Winding() != 2:
        ctx.warn(element, "a control of a remote bus or of winding 1 is not held: the regulator keeps its tap")
        return None
    rc = dss.RegControls
    settings: dict[str, Any] = {"vreg_v": float(rc.ForwardVreg()), "band_v": float(rc.ForwardBand()),
                                "pt_ratio": float(rc.PTRatio()), "ct_primary_a": float(rc.CTPrimary()),
                                "r_v": float(rc.ForwardR()), "x_v": float(rc.ForwardX()),
                                "delay_s": float(rc.Delay())}
    with suppress(ValueError):
        settings["pt_phase"] = max(1, min(3, int(float(query(dss, f"{element}.ptphase")))))
    dss.Transformers.Name(transformer)
    dss.Transformers.Wdg(2)
    settings.update(tap_min_pu=float(dss.Transformers.MinTap()), tap_max_pu=float(dss.Transformers.MaxTap()),
                    tap_steps=int(dss.Transformers.NumTaps()))
    return settings


#: CapControl types the format holds (OpenDSS's type -> CapacitorControl.mode)
CAP_CONTROL_MODES = {"voltage": "voltage", "kvar": "kvar", "current": "current"}


def read_cap_control(ctx: ReadContext, ctl: str) -> None:
    """The settings of an enabled CapControl into ``raw.cap_controls`` (assemble maps its monitored element to
    the feeder's branch); a type the format does not hold (time, pf) is warned and the bank keeps its state."""
    dss = ctx.dss
    element = f"capcontrol.{ctl}"
    dss.Circuit.SetActiveElement(element)
    if not dss.CktElement.Enabled():
        return
    cc = dss.CapControls
    cc.Name(ctl)
    mode = CAP_CONTROL_MODES.get(query(dss, f"{element}.type").strip().lower())
    monitored = cc.MonitoredObj().lower()
    if mode is None or not monitored.startswith("line."):
        ctx.warn(element, "only voltage, kvar and current controls on a line are held: the bank keeps its state")
        return
    terminal = int(cc.MonitoredTerm())
    dss.Circuit.SetActiveElement(monitored)
    bus = dss.CktElement.BusNames()[terminal - 1].split(".")[0].lower()
    settings: dict[str, Any] = {
        "mode": mode, "element_raw": monitored.partition(".")[2], "terminal_bus": bus,
        "element_phases": int(dss.CktElement.NumPhases()), "on_setting": float(cc.ONSetting()),
        "off_setting": float(cc.OFFSetting()), "pt_ratio": float(cc.PTRatio()), "ct_ratio": float(cc.CTRatio()),
        "delay_s": float(cc.Delay()), "delay_off_s": float(cc.DelayOff()),
        "voltage_override": bool(cc.UseVoltOverride()), "v_min_v": float(cc.Vmin()), "v_max_v": float(cc.Vmax())}
    for key, prop in (("pt_phase", "ptphase"), ("ct_phase", "ctphase")):
        with suppress(ValueError):
            settings[key] = max(1, min(3, int(float(query(dss, f"{element}.{prop}")))))
    ctx.raw.cap_controls[cc.Capacitor().lower()] = settings


def read_buses(dss: Any, raw: RawModel) -> None:
    """Every bus's line-to-neutral base voltage (kV), phase nodes and coordinates, into ``raw``."""
    for bus in dss.Circuit.AllBusNames():
        dss.Circuit.SetActiveBus(bus)
        bus = bus.lower()
        raw.bus_kv_ln[bus] = float(dss.Bus.kVBase())
        raw.bus_phases[bus] = [PHASES[n - 1] for n in sorted(dss.Bus.Nodes()) if 1 <= n <= 3]
        if dss.Bus.Coorddefined():
            raw.bus_xy[bus] = (float(dss.Bus.X()), float(dss.Bus.Y()))


def read_elements(dss: Any, raw: RawModel) -> None:
    """Every enabled element through its reader (``readers.READERS``), then the open lines' impedances."""
    by_class: dict[str, list[str]] = {}
    for full in dss.Circuit.AllElementNames():
        cls, _, elem = full.partition(".")
        by_class.setdefault(cls.lower(), []).append(elem.lower())
    ctx = ReadContext(dss, raw)
    # a transformer with a RegControl is a regulator, even if the control is disabled (as in our exports)
    for ctl in by_class.pop("regcontrol", []):
        dss.RegControls.Name(ctl)
        transformer = dss.RegControls.Transformer().lower()
        ctx.regulated.add(transformer)
        settings = read_reg_control(ctx, ctl, transformer)
        if settings is not None:
            ctx.reg_controls[transformer] = settings
    for ctl in by_class.get("capcontrol", []):
        read_cap_control(ctx, ctl)
    # the source first: a source whose base is off rebases its zone before loads are read at their buses
    for cls in sorted(by_class, key=lambda c: c != "vsource"):
        reader = READERS.get(cls)
        for elem in by_class[cls]:
            dss.Circuit.SetActiveElement(f"{cls}.{elem}")
            if not dss.CktElement.Enabled():
                continue
            if reader is None:
                raise DssImportError(
                    f"{raw.master}: element {cls}.{elem}: the extods feeder format has no {cls} elements"
                )
            with one_line_errors(f"{raw.master}: {cls}.{elem}"):
                reader(ctx, elem)
    if not raw.source_bus:
        raise DssImportError(f"{raw.master}: no enabled Vsource")
    reread_open_lines(ctx)
