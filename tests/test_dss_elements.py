"""Element coverage of the OpenDSS importer, each on a small model written here, checked against OpenDSS.

Every case compares three solutions node by node: OpenDSS on the model as written, LinDist3Flow on the
imported feeder, and OpenDSS on the feeder exported again (the round trip).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import pytest

from extods.feeder.dss import DssImportWarning, dss_solution_of, import_dss, solve_dss
from extods.feeder.dss.script import snapshot_script
from extods.feeder.model import Feeder, load_feeder, save_feeder
from extods.model.lindist import solve_powerflow

_HEAD = """\
Clear
New Circuit.el basekv=12.47 pu=1.02 phases=3 bus1=s R1=0 X1=0.0001 R0=0 X0=0.0001
New Line.l1 phases=3 bus1=s bus2=b1 r1=0.25 x1=0.6 r0=0.7 x0=1.8 c1=3.1 c0=1.5 length=1.5 units=mi
New Line.l2 phases=3 bus1=b1 bus2=b2 r1=0.25 x1=0.6 r0=0.7 x0=1.8 c1=3.1 c0=1.5 length=1 units=mi
New Line.l3 phases=3 bus1=b2 bus2=b3 r1=0.3 x1=0.65 r0=0.8 x0=1.9 length=0.8 units=mi
New Load.base bus1=b3 phases=3 kV=12.47 kW=600 kvar=200 model=1
"""
_TAIL = """
Set VoltageBases=[12.47]
CalcVoltageBases
"""


def _write(folder: Path, body: str, tail: str = _TAIL, name: str = "case.dss") -> Path:
    path = folder / name
    path.write_text(_HEAD + body.strip() + "\n" + tail, encoding="utf-8")
    return path


def _import(master: Path, **kw: object) -> tuple[Feeder, list[str]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        feeder = import_dss(master, **kw)  # type: ignore[arg-type]
    assert all(issubclass(w.category, DssImportWarning) for w in caught)
    return feeder, [str(w.message) for w in caught]


def _errors(feeder: Feeder, master: Path, commands: tuple[str, ...] = ()) -> tuple[float, float]:
    """(max |dV| LinDist3Flow vs OpenDSS, max |dV| exported vs original OpenDSS), pu, over the feeder's nodes."""
    original = solve_dss(master, commands=commands)
    lin = solve_powerflow(feeder)
    exported = dss_solution_of(feeder)
    assert set(lin) <= set(original)
    lin_err = max(abs(lin[k] - original[k]) for k in lin)
    trip = max(abs(exported[k] - original[k]) for k in lin)
    return lin_err, trip


def test_one_phase_delta_load_given_one_node_is_phase_to_ground(tmp_path: Path) -> None:
    master = _write(
        tmp_path,
        """
New Load.dg bus1=b2.1 phases=1 conn=delta model=2 kV=12.47 kW=90 kvar=40
New Load.d0 bus1=b3.1.2.0 phases=3 conn=delta model=1 kV=12.47 kW=150 kvar=60
New Load.w0 bus1=b1.3.0 phases=1 conn=wye model=1 kV=7.2 kW=70 kvar=20
""",
    )
    feeder, _ = _import(master)
    loads = {ld.name: ld for ld in feeder.loads}
    dg = loads["dg"]
    # rated 12.47 kV across, connected phase to ground: a constant impedance sees (7.2 / 12.47)^2 of it
    assert (dg.connection, dg.phases) == ("wye", ["a"])
    assert dg.kw[0] == pytest.approx(90 * (12.47 / math.sqrt(3) / 12.47) ** 2, rel=1e-6)
    # delta on nodes 1.2.0: leg 1-2 between phases, legs 2-0 and 0-1 phase to ground; those see 1/sqrt3 of
    # their 12.47 kV rating, below vminpu 0.95, where OpenDSS runs them as the impedance they have at 0.95
    assert (loads["d0_ab"].connection, loads["d0_ab"].kw) == ("delta", [pytest.approx(50)])
    d0_y = loads["d0_y"]
    assert (d0_y.connection, d0_y.phases, d0_y.model) == ("wye", ["a", "b"], "constant_impedance")
    assert d0_y.kw == pytest.approx([50 * (1 / math.sqrt(3) / 0.95) ** 2] * 2, rel=1e-6)
    assert (loads["w0"].phases, loads["w0"].kw) == (["c"], [pytest.approx(70)])
    lin, trip = _errors(feeder, master)
    assert trip <= 1e-4
    assert lin <= 0.005


def test_series_and_shunt_reactors(tmp_path: Path) -> None:
    master = _write(
        tmp_path,
        """
New Reactor.sr phases=3 bus1=b2 bus2=b2r R=0.2 X=2.5
New Line.l4 phases=3 bus1=b2r bus2=b4 r1=0.3 x1=0.65 r0=0.8 x0=1.9 length=0.5 units=mi
New Load.l4 bus1=b4 phases=3 kV=12.47 kW=300 kvar=120
New Reactor.shunt3 phases=3 bus1=b3 kvar=300 kV=12.47
New Reactor.shunt1 phases=1 bus1=b1.2 R=5 X=600
""",
    )
    feeder, _ = _import(master)
    sr = next(b for b in feeder.branches if b.name == "sr")
    assert sr.kind == "reactor" and (sr.from_bus, sr.to_bus) == ("b2", "b2r")
    assert sr.x_ohm[1][1] == pytest.approx(2.5) and sr.r_ohm[0][0] == pytest.approx(0.2)
    shunts = {r.name: r for r in feeder.reactors}
    assert shunts["shunt3"].kvar == pytest.approx([100, 100, 100], rel=1e-6)
    v_ln = 12470 / math.sqrt(3)
    z = complex(5, 600)
    assert shunts["shunt1"].phases == ["b"]
    assert shunts["shunt1"].kvar[0] == pytest.approx((v_ln**2 / z.conjugate()).imag / 1e3, rel=1e-6)
    lin, trip = _errors(feeder, master)
    assert trip <= 1e-4
    assert lin <= 0.005


def test_protection_and_switch_controls_as_the_engine_has_them(tmp_path: Path) -> None:
    master = _write(
        tmp_path,
        """
New Line.fused phases=3 bus1=b2 bus2=b5 r1=0.3 x1=0.65 r0=0.8 x0=1.9 length=0.2 units=mi
New Load.l5 bus1=b5 phases=3 kV=12.47 kW=450 kvar=100
New Fuse.blows MonitoredObj=Line.fused ratedcurrent=5
New Fuse.holds MonitoredObj=Line.l3 ratedcurrent=400
New Recloser.rc MonitoredObj=Line.l1 PhaseTrip=800
New Relay.ry MonitoredObj=Line.l2 type=current PhaseTrip=800
New SwtControl.sc SwitchedObj=Line.l3 SwitchedTerm=1 Normal=closed Action=close
""",
    )
    feeder, _ = _import(master)
    by_name = {b.name: b for b in feeder.branches}
    # the undersized fuse melts in OpenDSS's control loop: its line is an open switch, b5 an island
    assert "fused" not in by_name and "b5" not in {b.name for b in feeder.buses}
    assert all(by_name[n].closed for n in ("l1", "l2", "l3"))
    lin, trip = _errors(feeder, master)
    assert trip <= 1e-4
    assert lin <= 0.005


def test_disabled_elements_are_skipped(tmp_path: Path) -> None:
    master = _write(
        tmp_path,
        """
New Load.off bus1=b2 phases=3 kV=12.47 kW=900 kvar=300 enabled=no
New Capacitor.offcap bus1=b2 phases=3 kvar=600 kV=12.47
Capacitor.offcap.enabled=no
New Reactor.offsr phases=3 bus1=b2 bus2=b6 R=1 X=1 enabled=no
""",
    )
    feeder, _ = _import(master)
    assert {ld.name for ld in feeder.loads} == {"base"}
    assert not feeder.capacitors and not feeder.reactors
    assert "offsr" not in {b.name for b in feeder.branches}
    lin, trip = _errors(feeder, master)
    assert trip <= 1e-4 and lin <= 0.005


def test_one_phase_source(tmp_path: Path) -> None:
    master = tmp_path / "one.dss"
    master.write_text(
        """\
Clear
New Circuit.one phases=1 basekv=7.2 pu=1.03 bus1=s.1 R1=0 X1=0.0001
New Line.a phases=1 bus1=s.1 bus2=b.1 r1=0.4 x1=0.8 length=1 units=mi
New Line.b phases=1 bus1=b.1 bus2=c.1 r1=0.4 x1=0.8 length=0.5 units=mi
New Load.b phases=1 bus1=b.1 kV=7.2 kW=200 kvar=60
New Load.c phases=1 bus1=c.1 kV=7.2 kW=120 kvar=30 model=2
Set VoltageBases=[12.47]
CalcVoltageBases
""",
        encoding="utf-8",
    )
    feeder, messages = _import(master)
    assert feeder.bus("s").phases == ["a"]
    assert feeder.source.v_pu == pytest.approx(1.03 * 7.2 / (12.47 / math.sqrt(3)), rel=1e-6)
    assert any("1-phase source" in m for m in messages)
    lin, trip = _errors(feeder, master)
    assert trip <= 1e-4 and lin <= 0.005


def test_master_with_reports_plots_and_a_study_runs_headless(tmp_path: Path) -> None:
    tail = _TAIL + """
Solve
Show Voltages LN Nodes
Plot Profile Phases=All
Export Voltages
FileEdit [el_EXP_VOLTAGES.CSV]
/* a fault study after the snapshot, in a block comment
New Fault.ignored bus1=b1.1
*/
New Fault.slg phases=1 bus1=b2.1 bus2=b2.0
Batchedit Load..* enabled=no
Solve mode=direct
Show Currents Elements
"""
    master = _write(tmp_path, "New Capacitor.c2 bus1=b2 phases=3 kvar=300 kV=12.47", tail=tail)
    before = sorted(p.name for p in tmp_path.iterdir())
    script = snapshot_script(master)
    assert script.study == "Solve mode=direct"
    assert not any(c.lower().startswith(("show", "plot", "export", "fileedit")) for c in script.commands)
    feeder, messages = _import(master)
    assert sorted(p.name for p in tmp_path.iterdir()) == before, "nothing written next to the master"
    assert {ld.name for ld in feeder.loads} == {"base"}  # the snapshot before the study disabled the loads
    assert any("Solve mode=direct" in m for m in messages)
    lin, trip = _errors(feeder, master)
    assert trip <= 1e-4 and lin <= 0.005


def test_time_series_master_imports_its_snapshot(tmp_path: Path) -> None:
    tail = _TAIL + """
New LoadShape.day npts=4 interval=6 mult=[0.3 0.5 1.0 0.6]
Load.base.daily=day
Set mode=daily stepsize=6h number=4
Solve
Export monitors m1
"""
    master = _write(tmp_path, "", tail=tail)
    feeder, _ = _import(master)
    base = feeder.loads[0]
    assert sum(base.kw) == pytest.approx(600)  # the snapshot: base kW, not the last hour of the day
    lin, trip = _errors(feeder, master)
    assert trip <= 1e-4 and lin <= 0.005


def test_generators_and_storage_are_reported(tmp_path: Path) -> None:
    master = _write(
        tmp_path,
        """
New Generator.pq bus1=b2 phases=3 kV=12.47 kW=200 kva=250 pf=1 model=1
New Generator.pvbus bus1=b3 phases=3 kV=12.47 kW=150 kva=200 model=3 Vpu=1.0 maxkvar=80 minkvar=-80
New Generator.off bus1=b1 phases=3 kV=12.47 kW=0 kva=100 model=1
New Storage.bat bus1=b1 phases=3 kV=12.47 kWrated=100 kWhrated=400 kva=120 state=discharging kW=80 %stored=80
New PVSystem.sun bus1=b2.2 phases=1 kV=7.2 kVA=60 Pmpp=50 irradiance=0.9 pf=1
""",
    )
    feeder, messages = _import(master)
    pvs = {p.name: p for p in feeder.pvs}
    assert set(pvs) == {"pq", "sun"}
    assert pvs["pq"].kw_available == pytest.approx(200)
    assert any("generator.pq: generator model 1 imported as a dispatchable PV-like unit" in m for m in messages)
    assert any("generator.pvbus: generator model 3 cannot be dispatched" in m for m in messages)
    assert any("generator.off: produces 0 kW" in m for m in messages)
    assert any("storage.bat: storage is not dispatched" in m for m in messages)
    loads = {ld.name: ld for ld in feeder.loads}
    assert sum(loads["generator_pvbus"].kw) == pytest.approx(-150, rel=1e-3)
    assert sum(loads["storage_bat"].kw) < 0  # discharging: an injection
    lin, trip = _errors(feeder, master)
    assert trip <= 1e-4
    assert lin <= 0.005


def test_new_fields_round_trip_through_the_feeder_file(tmp_path: Path) -> None:
    master = _write(
        tmp_path,
        """
New Reactor.shunt3 phases=3 bus1=b3 kvar=300 kV=12.47
Load.base.vminpu=0.8
""",
    )
    feeder, _ = _import(master)
    save_feeder(feeder, tmp_path / "f.json")
    again = load_feeder(tmp_path / "f.json")
    assert again.model_dump(exclude={"format_version"}) == feeder.model_dump(exclude={"format_version"})
    assert again.loads[0].vmin_pu == pytest.approx(0.8) and again.reactors[0].name == "shunt3"
    # unset optional fields stay out of the file
    assert '"vmax_pu"' not in (tmp_path / "f.json").read_text()


def test_transformer_magnetizing_branch_is_a_shunt_at_winding_2(tmp_path: Path) -> None:
    master = _write(
        tmp_path,
        """
New Transformer.t3 phases=3 windings=2 buses=[b2 lv3] conns=[wye wye] kvs=[12.47 0.48] kvas=[500 500]
~ xhl=4 %rs=[0.5 0.5] %imag=2 %noloadloss=0.8
New Transformer.t1 phases=1 windings=2 buses=[b1.2 lv1.1] conns=[wye wye] kvs=[7.2 0.24] kvas=[50 50]
~ xhl=2 %rs=[0.6 0.6] %imag=3 %noloadloss=1
New Load.lv3 bus1=lv3 phases=3 kV=0.48 kW=300 kvar=100
New Load.lv1 bus1=lv1.1 phases=1 kV=0.24 kW=30 kvar=10
""",
        tail="\nSet VoltageBases=[12.47, 0.48, 0.416]\nCalcVoltageBases\n",
    )
    feeder, _ = _import(master)
    mag = {r.name: r for r in feeder.reactors}
    assert mag["t3_mag"].bus == "lv3" and mag["t3_mag"].kw == pytest.approx([0.008 * 500 / 3] * 3, rel=1e-6)
    assert mag["t1_mag"].phases == ["a"] and mag["t1_mag"].kvar[0] == pytest.approx(
        0.03 * 50 * (0.416 / math.sqrt(3) / 0.24) ** 2, rel=1e-6
    )
    lin, trip = _errors(feeder, master)
    assert trip <= 1e-4
    assert lin <= 0.005


def test_single_phase_lines_of_one_bus_pair_merge_and_dead_phases_get_no_node(tmp_path: Path) -> None:
    master = _write(
        tmp_path,
        """
New Line.capa phases=1 bus1=b2.1 bus2=b2cap.1 r1=0.01 x1=0.01 length=1 units=none
New Line.capb phases=1 bus1=b2.2 bus2=b2cap.2 r1=0.01 x1=0.01 length=1 units=none
New Line.capc phases=1 bus1=b2.3 bus2=b2cap.3 r1=0.01 x1=0.01 length=1 units=none
New Capacitor.cb bus1=b2cap phases=3 kvar=450 kV=12.47
New Line.lat phases=1 bus1=b3.1 bus2=lat.1 r1=0.4 x1=0.8 length=0.5 units=mi
New Load.lat bus1=lat.1 phases=1 kV=7.2 kW=40 kvar=10
New Line.tie phases=1 bus1=b1.3 bus2=lat.3 switch=yes r1=0.001 x1=0 r0=0.001 x0=0 length=1 units=none
Open Line.tie 1
""",
    )
    feeder, _ = _import(master)
    merged = next(b for b in feeder.branches if b.name == "cap")
    assert merged.phases == ["a", "b", "c"] and (merged.from_bus, merged.to_bus) == ("b2", "b2cap")
    assert merged.r_ohm[1][1] == pytest.approx(0.01) and merged.r_ohm[0][1] == 0
    # phase c of 'lat' is reached by the open tie only: on the bus, not a node of the model
    assert feeder.bus("lat").phases == ["a", "c"]
    lin = solve_powerflow(feeder)
    assert ("lat", "a") in lin and ("lat", "c") not in lin
    lin_err, trip = _errors(feeder, master)
    assert trip <= 1e-4 and lin_err <= 0.005


def test_load_rated_off_its_bus_base_runs_as_its_solved_voltage_says(tmp_path: Path) -> None:
    """Loads rated 4.16 kV on a bus OpenDSS gives a 12.47 kV base (the only base listed): a third of the base is
    far outside vminpu/vmaxpu, but the solved voltage is near the rating, so OpenDSS runs them by their own
    model; the importer decides from the solved voltage and rescales vminpu, vmaxpu and vlowpu to the base."""
    master = _write(
        tmp_path,
        """
New Transformer.lv phases=3 windings=2 buses=[b3 lv] conns=[wye wye] kvs=[12.47 4.16] kvas=[2000 2000] xhl=4
New Load.lvp bus1=lv phases=3 kV=4.16 kW=300 kvar=100 model=1 vminpu=0.75
New Load.lvi bus1=lv.3 phases=1 kV=2.4 kW=60 kvar=20 model=5 vminpu=0.8
New Load.lvz bus1=lv.1.2 phases=1 conn=delta kV=4.16 kW=80 kvar=30 model=1 vminpu=1.1 vmaxpu=1.2
""",
    )
    feeder, msgs = _import(master)
    loads = {ld.name: ld for ld in feeder.loads}
    ratio = 12.47 / 4.16
    lvp = loads["lvp"]
    assert feeder.bus("lv").base_kv == pytest.approx(12.47)
    assert (lvp.model, lvp.kw) == ("constant_power", [pytest.approx(100)] * 3)
    assert (lvp.vmin_pu, lvp.vmax_pu, lvp.vlow_pu) == pytest.approx((0.75 / ratio, 1.05 / ratio, 0.5 / ratio))
    lvi = loads["lvi"]
    assert (lvi.model, lvi.kw) == ("constant_current", [pytest.approx(60 * 12.47 / math.sqrt(3) / 2.4)])
    # solved below its vminpu 1.1: the constant impedance it has at 1.1 of its rating
    lvz = loads["lvz"]
    assert (lvz.model, lvz.kw) == ("constant_impedance", [pytest.approx(80 * (ratio / 1.1) ** 2, rel=1e-6)])
    assert any("load.lvz" in m and "constant impedance" in m for m in msgs)
    lin, trip = _errors(feeder, master)
    assert trip <= 1e-4
    assert lin <= 0.01
    # the limits survive the feeder file
    save_feeder(feeder, tmp_path / "f.json")
    again = load_feeder(tmp_path / "f.json")
    assert again.model_dump(exclude={"format_version"}) == feeder.model_dump(exclude={"format_version"})
