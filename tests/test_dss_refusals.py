"""`extods import-dss` on every element kind the reference corpus has, and the awkward ones around them:
each model imports, or is refused in one line naming the file and the element; never a traceback.

The models are small and written here (the corpus itself is not part of the repository). Each goes
through the command as a user runs it (``main(["import-dss", ...])``): exit 0 and a feeder file that
loads, or exit 2, exactly one error line, and no feeder file.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from extods.cli.main import main
from extods.feeder.dss import dss_solution_of, solve_dss
from extods.feeder.model import Feeder, load_feeder

_HEAD = """\
Clear
New Circuit.k basekv=12.47 pu=1.0 phases=3 bus1=s R1=0 X1=0.0001 R0=0 X0=0.0001
New Line.l1 phases=3 bus1=s bus2=b1 r1=0.25 x1=0.6 r0=0.7 x0=1.8 length=1 units=mi
New Load.base bus1=b1 phases=3 kV=12.47 kW=300 kvar=100
"""
_TAIL = """
Set VoltageBases=[12.47, 0.48, 0.24, 0.208]
CalcVoltageBases
Solve
"""
#: the one-phase source of issue 17: 7.2 kV across its phase, on a bus whose base is 7.2 kV line to line
ONE_PHASE_SOURCE = """\
Clear
New Circuit.op basekv=7.2 phases=1 pu=1.0 bus1=src.1
New Line.l1 bus1=src.1 bus2=b2.1 phases=1 r1=0.1 x1=0.2 length=1
New Transformer.t1 phases=1 windings=2 buses=[b2.1 lv.1] conns=[wye wye] kvs=[7.2 0.12] kvas=[50 50] xhl=2
New Load.ld1 bus1=b2.1 phases=1 kv=7.2 kw=100 kvar=30
New Load.ld2 bus1=lv.1 phases=1 kv=0.12 kw=10 kvar=3
Set voltagebases=[7.2, 0.208]
CalcVoltageBases
Solve
"""
#: issue 17's heavily loaded 3-bus line: 4.16 kV, 4-wire overhead sections of 2000 and 2500 ft, 5.4 MW wye at
#: pf 0.9 held constant-power down to 0.75 pu (OpenDSS: about 0.74 / 0.84 / 0.76 pu at its end)
HEAVY_LINE = """\
Clear
New Circuit.heavy basekv=4.16 pu=1.0 phases=3 bus1=sourcebus
New WireData.acsr336 diam=0.721 GMRac=0.0244 Rac=0.306 runits=mi radunits=in gmrunits=ft
New WireData.acsr4_0 diam=0.563 GMRac=0.00814 Rac=0.592 runits=mi radunits=in gmrunits=ft
New LineGeometry.g4w nconds=4 nphases=3 reduce=yes
~ cond=1 wire=acsr336 x=-4 h=28 units=ft
~ cond=2 wire=acsr336 x=-1.5 h=28 units=ft
~ cond=3 wire=acsr336 x=3 h=28 units=ft
~ cond=4 wire=acsr4_0 x=0 h=24 units=ft
New Line.l12 bus1=sourcebus bus2=n2 geometry=g4w length=2000 units=ft
New Line.l23 bus1=n2 bus2=n3 geometry=g4w length=2500 units=ft
New Load.big bus1=n3 phases=3 conn=wye kV=4.16 kW=5400 pf=0.9 model=1 vminpu=0.75
Set VoltageBases=[4.16]
CalcVoltageBases
Solve
"""

IMPORTS = {
    "generators": """
New Generator.g1 bus1=b1 phases=3 kV=12.47 kW=100 kvar=0 model=1
New Generator.g3 bus1=b1 phases=3 kV=12.47 kW=100 model=3
New Generator.g7 bus1=b1 phases=3 kV=12.47 kW=50 model=7
New Generator.g0 bus1=b1 phases=3 kV=12.47 kW=0 model=1
""",
    "storage_meters_protection": """
New Storage.st1 bus1=b1 phases=3 kV=12.47 kWrated=100 kWhrated=400 %stored=50 state=discharging
New EnergyMeter.m1 element=Line.l1 terminal=1
New Monitor.mo1 element=Line.l1 terminal=1
New Fuse.f1 monitoredobj=Line.l1 monitoredterm=1 ratedcurrent=1000
""",
    "split_phase_secondary_pv_and_invcontrol": """
New Transformer.ct phases=1 windings=3 buses=[b1.1 sec.1.0 sec.0.2] conns=[wye wye wye] kvs=[7.2 0.12 0.12]
~ kvas=[25 25 25] %rs=[0.6 1.2 1.2] xhl=2.04 xht=2.04 xlt=1.36
New Line.tp phases=2 bus1=sec.1.2 bus2=house.1.2 r1=0.2 x1=0.1 r0=0.2 x0=0.1 length=0.02 units=km
New Load.h1 bus1=house.1.2 phases=1 kV=0.24 kW=5 kvar=1
New XYcurve.vv npts=4 Xarray=[0.5 0.95 1.05 1.5] Yarray=[1 0 0 -1]
New PVSystem.pv1 bus1=house.1.2 phases=1 kV=0.24 kVA=8 Pmpp=7 irradiance=1
New InvControl.ic1 mode=VOLTVAR vvc_curve1=vv
""",
    "capacitors_wye_delta_capcontrol": """
New Capacitor.cy bus1=b1 phases=3 kvar=300 kV=12.47
New Capacitor.cd bus1=b1 phases=3 kvar=150 kV=12.47 conn=delta
New CapControl.cc capacitor=cy element=Line.l1 terminal=1 type=voltage ON=120 OFF=125 PTratio=60
""",
    "series_and_shunt_reactors": """
New Reactor.rs phases=3 bus1=b1 bus2=b2 R=0.5 X=2
New Reactor.rsh phases=3 bus1=b2 kvar=100 kV=12.47
New Load.l2 bus1=b2 phases=3 kV=12.47 kW=100 kvar=30
""",
    "load_models_and_one_leg_delta": """
New Load.m2 bus1=b1 phases=3 kV=12.47 kW=50 kvar=10 model=2
New Load.m4 bus1=b1 phases=3 kV=12.47 kW=50 kvar=10 model=4
New Load.m5 bus1=b1 phases=3 kV=12.47 kW=50 kvar=10 model=5
New Load.m8 bus1=b1 phases=3 kV=12.47 kW=50 kvar=10 model=8 ZIPV=[0.3 0.3 0.4 0.3 0.3 0.4 0.8]
New Load.d1 bus1=b1.1.2 phases=1 kV=12.47 kW=20 kvar=5 conn=delta
""",
    "delta_wye_and_open_delta_transformers": """
New Transformer.dy phases=3 windings=2 buses=[b1 lv1] conns=[delta wye] kvs=[12.47 0.48] kvas=[500 500] xhl=5
~ %imag=0.5 %noloadloss=0.2
New Load.l1 bus1=lv1 phases=3 kV=0.48 kW=100 kvar=30
New Transformer.od1 phases=1 windings=2 buses=[b1.1.2 lv2.1.2] conns=[delta delta] kvs=[12.47 0.208] kvas=[50 50]
~ xhl=2
New Transformer.od2 phases=1 windings=2 buses=[b1.2.3 lv2.2.3] conns=[delta delta] kvs=[12.47 0.208] kvas=[50 50]
~ xhl=2
New Load.l2 bus1=lv2 phases=3 kV=0.208 kW=30 kvar=10 conn=delta
""",
    "single_phase_regulator_bank": """
New Transformer.reg1 phases=1 windings=2 buses=[b1.1 b2.1] conns=[wye wye] kvs=[7.2 7.2] kvas=[1666 1666] XHL=0.01
New Transformer.reg2 phases=1 windings=2 buses=[b1.2 b2.2] conns=[wye wye] kvs=[7.2 7.2] kvas=[1666 1666] XHL=0.01
New Transformer.reg3 phases=1 windings=2 buses=[b1.3 b2.3] conns=[wye wye] kvs=[7.2 7.2] kvas=[1666 1666] XHL=0.01
New RegControl.r1 transformer=reg1 winding=2 vreg=124 band=2 ptratio=60
New RegControl.r2 transformer=reg2 winding=2 vreg=124 band=2 ptratio=60
New RegControl.r3 transformer=reg3 winding=2 vreg=124 band=2 ptratio=60
New Load.l2 bus1=b2 phases=3 kV=12.47 kW=900 kvar=300
""",
    "open_switch_islands_a_bus": """
New Line.sw phases=3 bus1=b1 bus2=b2 switch=yes
New Load.l2 bus1=b2 phases=3 kV=12.47 kW=100 kvar=30
Open Line.sw 1
""",
}

REFUSALS = {
    "series_capacitor": ("New Capacitor.cs bus1=b1 bus2=b2 phases=3 kvar=300 kV=12.47\n"
                         "New Load.l2 bus1=b2 phases=3 kV=12.47 kW=100 kvar=30",
                         r"capacitor\.cs: bus2 is not ground .*series capacitors are not supported"),
    "delta_shunt_reactor": ("New Reactor.rd phases=3 bus1=b1 kvar=100 kV=12.47 conn=delta",
                            r"reactor\.rd: a shunt reactor connected phase to phase \(delta\) is not supported"),
    "two_phase_delta_load": ("New Load.d2 bus1=b1.1.2.3 phases=2 kV=12.47 kW=20 kvar=5 conn=delta",
                             r"load\.d2: two-phase delta loads are not supported"),
    "regcontrol_on_delta": (
        "New Transformer.rd phases=3 windings=2 buses=[b1 b2] conns=[delta delta] kvs=[12.47 12.47] kvas=[5000 5000]"
        " xhl=1\nNew RegControl.rc transformer=rd winding=2 vreg=120 ptratio=60\n"
        "New Load.l2 bus1=b2 phases=3 kV=12.47 kW=100 kvar=30",
        r"transformer\.rd: a RegControl on a transformer other than wye-wye is not supported"),
    "line_with_neutral": ("New Line.n4 phases=4 bus1=b1.1.2.3.4 bus2=b2.1.2.3.4 r1=0.3 x1=0.6 r0=0.9 x0=1.8 length=1",
                          r"line\.n4: connects to nodes \[1, 2, 3, 4\]; only phase nodes 1, 2, 3"),
    "loop": ("New Line.a phases=3 bus1=b1 bus2=b2 r1=0.3 x1=0.6 length=1\n"
             "New Line.b phases=3 bus1=b2 bus2=b3 r1=0.3 x1=0.6 length=1\n"
             "New Line.c phases=3 bus1=b3 bus2=b1 r1=0.3 x1=0.6 length=1",
             r"the closed branches form a loop through buses b1 - b2 - b3 - b1 \(branches a, b, c\)"),
    "class_the_format_lacks": ("New Isource.i1 bus1=b1 amps=5 phases=3",
                               r"element isource\.i1: the extods feeder format has no isource elements"),
    "missing_loadshape_file": ("New Loadshape.day npts=24 interval=1 mult=(file=no_such_shape.csv)\n"
                               "New Load.sh bus1=b1 phases=3 kV=12.47 kW=100 kvar=30 daily=day",
                               r"OpenDSS: .*no_such_shape\.csv"),
}


def _import(tmp_path: Path, text: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, Path, list[str]]:
    """Run ``extods import-dss`` on ``text``: (exit status, output path, stderr lines that are not warnings)."""
    master = tmp_path / "master.dss"
    master.write_text(text, encoding="utf-8")
    out = tmp_path / "feeder.json"
    capsys.readouterr()
    code = main(["import-dss", str(master), "-o", str(out)])
    err = capsys.readouterr().err.splitlines()
    return code, out, [line for line in err if not line.startswith("extods import-dss: warning:")]


@pytest.mark.parametrize("name", sorted(IMPORTS))
def test_each_element_kind_imports(tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str) -> None:
    code, out, errors = _import(tmp_path, _HEAD + IMPORTS[name] + _TAIL, capsys)
    assert (code, errors) == (0, [])
    feeder = load_feeder(out)
    assert feeder.source.bus == "s" and feeder.bus("b1")


@pytest.mark.parametrize("name", sorted(REFUSALS))
def test_each_unsupported_model_is_refused_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                       name: str) -> None:
    body, pattern = REFUSALS[name]
    code, out, errors = _import(tmp_path, _HEAD + body + "\n" + _TAIL, capsys)
    assert code == 2 and len(errors) == 1, errors
    assert errors[0].startswith(f"extods import-dss: error: {tmp_path / 'master.dss'}: ")
    assert re.search(pattern, errors[0]), errors[0]
    assert not out.exists()


def test_a_model_without_voltage_bases_is_refused_naming_the_source(tmp_path, capsys):
    text = _HEAD.replace(" R1=0 X1=0.0001 R0=0 X0=0.0001", "") + "Solve\n"
    code, out, errors = _import(tmp_path, text, capsys)
    assert code == 2 and len(errors) == 1 and not out.exists()
    assert "vsource.source: bus 's' has no base voltage (Set VoltageBases" in errors[0]


def test_the_one_phase_source_at_173_pu_imports_with_its_own_voltage_as_the_base(tmp_path, capsys):
    """basekv=7.2 phases=1 is 7.2 kV across the phase; voltagebases=[7.2] would put it at 1.73 pu. The
    source's zone (up to the transformer) gets the source's own base; the 120 V side keeps its own."""
    code, out, errors = _import(tmp_path, ONE_PHASE_SOURCE, capsys)
    assert (code, errors) == (0, [])
    feeder = load_feeder(out)
    assert feeder.source.v_pu == 1.0
    base = {b.name: b.base_kv for b in feeder.buses}
    assert math.isclose(base["src"], 7.2 * math.sqrt(3), rel_tol=1e-9) and base["b2"] == base["src"]
    assert math.isclose(base["lv"], 0.208, rel_tol=1e-9)
    # the same volts as OpenDSS's own solution of the model, in the new bases
    old_kv_ln = {"src": 7.2 / math.sqrt(3), "b2": 7.2 / math.sqrt(3), "lv": 0.208 / math.sqrt(3)}
    original = solve_dss(tmp_path / "master.dss")
    exported = dss_solution_of(feeder)
    for (bus, phase), v_pu in original.items():
        v_kv = exported[(bus, phase)] * base[bus] / math.sqrt(3)
        assert abs(v_kv - v_pu * old_kv_ln[bus]) < 1e-3 * base[bus], (bus, phase)


def test_a_source_outside_the_format_range_in_its_own_base_is_refused_naming_source_and_base(tmp_path, capsys):
    text = _HEAD.replace("pu=1.0", "pu=1.6") + _TAIL
    code, out, errors = _import(tmp_path, text, capsys)
    assert code == 2 and len(errors) == 1 and not out.exists()
    assert "vsource.source: its basekv=12.47 kV (line to line) at pu=1.6 is 1.6 pu: bus 's' has the base" in errors[0]


def test_the_heavily_loaded_line_imports_each_phase_as_opendss_ran_it(tmp_path, capsys):
    """Phase a ends below vminpu (0.75), where OpenDSS runs the leg as an impedance; b and c stay constant
    power: one Load per model, so the leg powers are not mixed up."""
    code, out, errors = _import(tmp_path, HEAVY_LINE, capsys)
    assert (code, errors) == (0, [])
    feeder: Feeder = load_feeder(out)
    loads = {ld.name: ld for ld in feeder.loads}
    assert set(loads) == {"big_a", "big_bc"}
    assert loads["big_a"].model == "constant_impedance" and loads["big_bc"].model == "constant_power"
    assert loads["big_bc"].kw == [1800.0, 1800.0]
    assert math.isclose(loads["big_a"].kw[0], 1800.0 / 0.75**2, rel_tol=1e-6)  # its impedance at 1 pu
    original = solve_dss(tmp_path / "master.dss")
    exported = dss_solution_of(feeder)
    assert max(abs(exported[k] - original[k]) for k in original) < 0.02
