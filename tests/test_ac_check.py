"""The per-period AC check in OpenDSS: setpoints reproduced, loads per period, Volt-VAR per IEEE 1547."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from extods.feeder.dss import DssImportWarning, dss_solution_of, import_dss
from extods.feeder.model import Feeder, PVUnit, load_feeder
from extods.operation.ac_check import VOLT_VAR_B, ACChecker, volt_var_q_pu
from extods.operation.profiles import PeriodInputs, apply_inputs, feeder_inputs

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ieee13() -> Feeder:
    feeder = load_feeder(REPO / "feeders" / "ieee13.json")
    return feeder.with_pvs([
        PVUnit(name="pv1", bus="675", phases=["a", "b", "c"], kva_rating=600.0, kw_available=450.0),
        PVUnit(name="pv2", bus="652", phases=["a"], kva_rating=100.0, kw_available=80.0),
        PVUnit(name="pv3", bus="646", phases=["b", "c"], kva_rating=120.0, kw_available=150.0),
    ])


def _scaled(feeder: Feeder, load: float, pv: float) -> PeriodInputs:
    base = feeder_inputs(feeder, period=5)
    return PeriodInputs(
        period=5, t_start=base.t_start, period_s=900.0,
        load_kw={k: [load * x for x in v] for k, v in base.load_kw.items()},
        load_kvar={k: [0.8 * load * x for x in v] for k, v in base.load_kvar.items()},
        pv_kw_available={k: pv * v for k, v in base.pv_kw_available.items()},
    )


def test_setpoints_are_reproduced_exactly(ieee13: Feeder) -> None:
    checker = ACChecker(ieee13)
    setpoints = [
        ("pv1", "675", "a", 120.0, -40.0), ("pv1", "675", "b", 100.0, 35.0), ("pv1", "675", "c", 90.0, -10.0),
        ("pv2", "652", "a", 60.0, 25.0), ("pv3", "646", "b", 30.0, -20.0), ("pv3", "646", "c", 30.0, -20.0),
    ]
    inputs = _scaled(ieee13, 0.7, 1.0)
    res = checker.solve(inputs, setpoints=setpoints)
    assert res.pv_kw == pytest.approx({"pv1": 310.0, "pv2": 60.0, "pv3": 60.0}, abs=1e-4)
    assert res.pv_kvar == pytest.approx({"pv1": -15.0, "pv2": 25.0, "pv3": -40.0}, abs=1e-4)
    # curtailed: available capped at the rating, minus produced (pv3's 150 kW are capped at its 120 kVA)
    assert res.curtailed_kw == pytest.approx((450 - 310) + (80 - 60) + (120 - 60), abs=1e-3)
    # the same voltages as an independent export of that period's feeder with those setpoints
    period = apply_inputs(ieee13, inputs)
    ref = dss_solution_of(period, {(pv, ph): (p, q) for pv, _, ph, p, q in setpoints})
    assert set(res.v_pu) <= set(ref)
    assert max(abs(res.v_pu[k] - ref[k]) for k in res.v_pu) < 1e-5  # (the reference solves to 1e-4)
    assert res.v_min_pu == min(res.v_pu.values()) and res.v_max_pu == max(res.v_pu.values())
    assert res.nodes_outside == sum(1 for v in res.v_pu.values() if not 0.95 <= v <= 1.05)
    # a second period on the same compiled engine: heavier load, other setpoints
    heavy = _scaled(ieee13, 1.3, 0.5)
    res2 = checker.solve(heavy, setpoints={("pv2", "a"): (10.0, 0.0)})
    ref2 = dss_solution_of(apply_inputs(ieee13, heavy), {("pv2", "a"): (10.0, 0.0)})
    assert max(abs(res2.v_pu[k] - ref2[k]) for k in res2.v_pu) < 1e-5
    # phases without a setpoint run at their share of the available power, unity power factor
    assert res2.pv_kw["pv1"] == pytest.approx(225.0, abs=1e-4) and res2.pv_kvar["pv1"] == pytest.approx(0, abs=1e-4)


def test_no_control_runs_full_output_at_unity(ieee13: Feeder) -> None:
    checker = ACChecker(ieee13)
    res = checker.solve(_scaled(ieee13, 1.0, 1.0), setpoints=None, strategy="no-control")
    assert res.pv_kw == pytest.approx({"pv1": 450.0, "pv2": 80.0, "pv3": 120.0}, abs=1e-4)  # pv3 at its kVA
    assert all(abs(q) < 1e-4 for q in res.pv_kvar.values())
    assert res.curtailed_kw == pytest.approx(0.0, abs=1e-3)
    with pytest.raises(ValueError, match="needs setpoints"):
        checker.solve(_scaled(ieee13, 1.0, 1.0), setpoints=None)


_LONG = """\
Clear
New Circuit.long basekv=12.47 pu=1.03 phases=3 bus1=src R1=0 X1=0.0001 R0=0 X0=0.0001
New Line.l1 phases=3 bus1=src bus2=m r1=0.35 x1=0.7 r0=0.8 x0=1.9 c1=0 c0=0 length=4 units=km
New Line.l2 phases=3 bus1=m bus2=far r1=0.35 x1=0.7 r0=0.8 x0=1.9 c1=0 c0=0 length=4 units=km
New Line.l3 phases=1 bus1=m.2 bus2=lat.2 r1=0.5 x1=0.5 r0=0.9 x0=1.2 c1=0 c0=0 length=2 units=km
New Load.m bus1=m phases=3 kV=12.47 kW=300 kvar=100 model=1
New Load.far bus1=far phases=3 kV=12.47 kW=600 kvar=200 model=1
New Load.lat bus1=lat.2 phases=1 kV=7.2 kW=150 kvar=50 model=1
New PVSystem.big bus1=far phases=3 kV=12.47 kVA=3000 Pmpp=3000 irradiance=1
New PVSystem.lat bus1=lat.2 phases=1 kV=7.2 kVA=200 Pmpp=200 irradiance=1
Set VoltageBases=[12.47]
CalcVoltageBases
Solve
"""


@pytest.fixture(scope="module")
def long_feeder(tmp_path_factory: pytest.TempPathFactory) -> Feeder:
    master = tmp_path_factory.mktemp("long") / "long.dss"
    master.write_text(_LONG)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DssImportWarning)
        return import_dss(master)


def test_volt_var_follows_the_1547_category_b_curve(long_feeder: Feeder) -> None:
    assert volt_var_q_pu(0.90) == 0.44 and volt_var_q_pu(1.0) == 0.0 and volt_var_q_pu(1.10) == -0.44
    assert volt_var_q_pu(1.05) == pytest.approx(-0.22) and volt_var_q_pu(0.95) == pytest.approx(0.22)
    assert VOLT_VAR_B == ((0.92, 0.44), (0.98, 0.0), (1.02, 0.0), (1.08, -0.44))
    checker = ACChecker(long_feeder)
    noon = feeder_inputs(long_feeder)
    plain = checker.solve(noon, setpoints=None, strategy="no-control")
    assert plain.v_max_pu > 1.05  # full PV on the long line: over-voltage without control
    vv = checker.solve(noon, setpoints=None, strategy="volt-var")
    assert vv.pv_v_pu is not None
    for pv in long_feeder.pvs:
        v = vv.pv_v_pu[pv.name]
        want = volt_var_q_pu(v) * pv.kva_rating
        # OpenDSS's control loop settles within its var tolerance of the curve
        assert vv.pv_kvar[pv.name] == pytest.approx(want, abs=0.03 * pv.kva_rating), pv.name
    big = vv.pv_v_pu["big"]
    assert big > 1.02 and vv.pv_kvar["big"] < -0.05 * 3000  # absorbs at high voltage
    assert vv.v_max_pu < plain.v_max_pu  # and lowers the peak
    # reactive-power priority: P + Q over the rating curtails P
    assert vv.pv_kw["big"] ** 2 + vv.pv_kvar["big"] ** 2 <= 3000.0**2 * 1.001
    assert vv.curtailed_kw > 1.0
    # the evening: heavy load, no sun -> low voltage, the units inject reactive power
    evening = PeriodInputs(
        period=1, t_start=noon.t_start, period_s=900.0,
        load_kw={k: [3.0 * x for x in v] for k, v in noon.load_kw.items()},
        load_kvar={k: [3.0 * x for x in v] for k, v in noon.load_kvar.items()},
        pv_kw_available={k: 0.0 for k in noon.pv_kw_available},
    )
    ev = checker.solve(evening, setpoints=None, strategy="volt-var")
    assert ev.pv_v_pu is not None and ev.pv_v_pu["big"] < 0.98 and ev.pv_kvar["big"] > 0.05 * 3000
    assert ev.pv_kvar["big"] == pytest.approx(volt_var_q_pu(ev.pv_v_pu["big"]) * 3000, abs=0.03 * 3000)
    # back to setpoints on the same engine: the Volt-VAR elements are out again
    again = checker.solve(noon, setpoints=[("big", "far", p, 1000.0, 0.0) for p in "abc"])
    assert again.pv_kw["big"] == pytest.approx(3000.0, abs=1e-3) and abs(again.pv_kvar["big"]) < 1e-3


def test_split_phase_inverter_setpoints_and_volt_var(tmp_path: Path) -> None:
    """A 240 V inverter across the two legs of a centre-tapped secondary: one generator for setpoints, one
    Volt-VAR twin per leg (each reads its leg's voltage, as OpenDSS's InvControl reads a single-phase unit)."""
    from xfmr_cases import write_case

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DssImportWarning)
        feeder = import_dss(write_case(tmp_path, "centre_tapped"))
    (pv,) = feeder.pvs
    assert pv.phases == ["a", "b"]
    feeder = feeder.with_pvs([pv.model_copy(update={"kva_rating": 30.0, "kw_available": 30.0})])
    checker = ACChecker(feeder)
    inputs = feeder_inputs(feeder)
    res = checker.solve(inputs, setpoints=[(pv.name, pv.bus, "a", 5.0, -1.0), (pv.name, pv.bus, "b", 5.0, -1.0)])
    assert res.pv_kw[pv.name] == pytest.approx(10.0, abs=1e-5) and res.pv_kvar[pv.name] == pytest.approx(-2.0, abs=1e-5)
    plain = checker.solve(inputs, setpoints=None, strategy="no-control")
    legs = [plain.v_pu[(pv.bus, p)] for p in pv.phases]
    assert min(legs) > 1.03  # both legs on the absorbing slope of the curve
    vv = checker.solve(inputs, setpoints=None, strategy="volt-var")
    assert vv.pv_v_pu is not None and 1.02 < vv.pv_v_pu[pv.name] < 1.08
    # on the linear part of the curve the two half-rated legs together give the curve at their mean voltage
    assert vv.pv_kvar[pv.name] == pytest.approx(volt_var_q_pu(vv.pv_v_pu[pv.name]) * 30.0, abs=0.03 * 30.0)
    assert vv.pv_kvar[pv.name] < -3.0 and vv.v_max_pu < plain.v_max_pu
