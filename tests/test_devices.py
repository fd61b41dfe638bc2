"""Regulators left to their own controls (``[operation] devices = "own-controls"``, issue 20 item 5): the feeder
file holds the RegControls, OpenDSS moves the taps between periods, and the next period's model is built there."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from extods.feeder.dss import import_dss
from extods.feeder.dss_export import export_dss
from extods.feeder.model import load_feeder
from extods.operation.ac_check import ACChecker
from extods.operation.profiles import PeriodInputs, feeder_inputs

ROOT = Path(__file__).resolve().parents[1]


def _loads(feeder, scale: float, period: int) -> PeriodInputs:
    base = feeder_inputs(feeder, period=period)
    return PeriodInputs(period=period, t_start=base.t_start, period_s=900.0,
                        load_kw={k: [scale * x for x in v] for k, v in base.load_kw.items()},
                        load_kvar={k: [scale * x for x in v] for k, v in base.load_kvar.items()},
                        pv_kw_available=dict(base.pv_kw_available))


def test_the_export_carries_the_regcontrols_and_the_import_reads_them_back(tmp_path):
    feeder = load_feeder(ROOT / "feeders" / "ieee13.json")
    reg = next(b for b in feeder.branches if b.kind == "regulator")
    assert [c.phases for c in reg.controls] == [["a"], ["b"], ["c"]] and reg.controls[0].vreg_v == 122.0
    fixed = export_dss(feeder, tmp_path / "fixed").read_text()
    assert "enabled=no" in fixed and "vreg=" not in fixed  # the default: taps held
    master = export_dss(feeder, tmp_path / "own", controls=True)
    assert "New RegControl.reg_a transformer=reg_a winding=2 vreg=122 band=2 ptratio=20 ctprim=700 R=3 X=9" in (
        master.read_text())
    back = next(b for b in import_dss(master, name="ieee13").branches if b.kind == "regulator")
    assert back.controls == reg.controls and back.taps == pytest.approx(reg.taps)


def test_opendss_moves_the_taps_keeps_them_per_strategy_and_counts_the_steps():
    feeder = load_feeder(ROOT / "feeders" / "ieee13.json")
    fixed, own = ACChecker(feeder), ACChecker(feeder, devices="own-controls")
    light = fixed.solve(_loads(feeder, 0.5, 0), strategy="no-control")
    assert light.taps == {} and light.tap_operations == 0 and light.v_max_pu > 1.055  # held at the base case's
    moved = own.solve(_loads(feeder, 0.5, 0), strategy="no-control")
    base = next(b for b in feeder.branches if b.kind == "regulator").taps
    assert moved.tap_operations > 0 and moved.v_max_pu < light.v_max_pu - 0.01
    steps = sum(round(abs(moved.taps["reg"][p] - base[p]) / 0.00625) for p in base)
    assert moved.tap_operations == steps  # 0.00625 pu a step (32 steps over 0.9..1.1)
    again = own.solve(_loads(feeder, 0.5, 1), strategy="no-control")
    assert again.tap_operations == 0 and again.taps == moved.taps  # the state carried to the next period
    other = own.solve(_loads(feeder, 0.5, 1), strategy="volt-var")  # another strategy: its own regulators
    assert other.tap_operations > 0
    heavy = own.solve(_loads(feeder, 1.3, 2), strategy="no-control")
    assert heavy.tap_operations > 0 and all(heavy.taps["reg"][p] > moved.taps["reg"][p] for p in base)


def test_a_day_with_free_regulators_builds_the_next_periods_model_at_the_taps_opendss_moved(tmp_path):
    """IEEE 34 at 40 % load: the base case's taps (set for full load) put regulator bus 852r at 1.155 pu in the
    linear model, so period 0 has no feasible point; OpenDSS's controls then tap down, and period 1's model,
    built at those taps, converges with every node inside the band in OpenDSS. With the AC correction on, its
    offset is taken at the new taps: counted twice (the taps in the model and the tap change in the offset),
    period 1 had no feasible point either."""
    from extods.case.config import load_config
    from extods.case.prepared import prepare_case
    from extods.operation.loop import DaySettings, OperationDay
    from extods.policy import make_policy
    from extods.results.operation import read_periods_csv
    from extods.runtime.sim_day import run_sim_day

    text = (ROOT / "configs" / "ieee34_3area.toml").read_text(encoding="utf-8").replace(
        'feeder = "../feeders/ieee34.json"', f'feeder = "{ROOT / "feeders" / "ieee34.json"}"')
    text += ('\n[operation]\ndevices = "own-controls"\nac_correction = true\nperiods = 2\n'
             '[operation.profiles]\nprecedence = ["csv"]\ncsv = "day.csv"\n')
    (tmp_path / "case.toml").write_text(text, encoding="utf-8")
    (tmp_path / "day.csv").write_text("period,loads,pvs\n0,0.4,0\n1,0.4,0\n", encoding="utf-8")
    case = prepare_case(load_config(tmp_path / "case.toml"))
    day = OperationDay(case, DaySettings.from_section(case.config.operation))
    assert day.settings.devices == "own-controls"
    seen = []  # per period: the taps its model was built at, and those OpenDSS left after it
    summary = run_sim_day(case, make_policy("wait-all"), day, out_dir=tmp_path / "out", plots=False,
                          on_period=lambda row: seen.append(
                              ({b.name: dict(b.taps) for b in day.feeder_p.branches if b.kind == "regulator"},
                               {k: dict(v) for k, v in day.device_taps.items()})))
    rows = read_periods_csv(tmp_path / "out" / "periods.csv")
    base = {b.name: dict(b.taps) for b in case.feeder.branches if b.kind == "regulator"}
    assert seen[0][0] == base and rows[0]["status"] == "infeasible"
    assert seen[0][1] != base and int(rows[0]["tap_operations"]) > 0
    assert seen[1][0] == seen[0][1]  # period 1's model at the taps period 0 ended with
    assert rows[1]["status"] == "converged" and float(rows[1]["linear_v_max_pu"]) <= 1.05 + 1e-6
    assert int(rows[1]["ac_nodes_outside"]) == 0
    ops = json.loads((tmp_path / "out" / "operation_summary.json").read_text())["device_operations"]
    assert ops["devices"] == "own-controls"
    assert ops["tap_operations"] == sum(int(r["tap_operations"]) for r in rows)
    assert ops["strategies"]["dopf"]["tap_operations"] == ops["tap_operations"]
    assert ops["strategies"]["no-control"]["tap_operations"] > 0
    assert summary["device_operations"] == ops


def test_a_capacitor_under_its_own_voltage_control_switches_and_the_next_model_sees_it(tmp_path):
    """IEEE 13's cap1 (675) given a voltage CapControl on line 692675 (on below 118 V, off above 124 V on a
    120 V PT): light load switches it off, the heavy evening on again; the export carries the control and the
    import reads it back."""
    from extods.feeder.model import CapacitorControl
    from extods.operation.devices import apply_devices

    feeder = load_feeder(ROOT / "feeders" / "ieee13.json")
    control = CapacitorControl(mode="voltage", element="692675", terminal=2, on_setting=118.0, off_setting=124.0,
                               pt_ratio=20.0, kvar_rated=[200.0] * 3)
    feeder = feeder.model_copy(update={"capacitors": [
        c.model_copy(update={"control": control}) if c.name == "cap1" else c for c in feeder.capacitors]})
    master = export_dss(feeder, tmp_path / "own", controls=True)
    back = {c.name: c for c in import_dss(master, name="ieee13").capacitors}
    assert back["cap1"].control == control and back["cap2"].control is None
    checker = ACChecker(feeder, devices="own-controls")
    light = checker.solve(_loads(feeder, 0.3, 0), strategy="no-control")
    assert light.capacitor_operations == 1 and light.capacitors_on == {"cap1": 0.0, "cap2": 1.0}
    assert {c.name: c.kvar for c in apply_devices(feeder, light.taps, light.capacitors_on).capacitors}["cap1"] == [
        0.0, 0.0, 0.0]  # the next period's model without it
    assert checker.solve(_loads(feeder, 0.3, 1), strategy="no-control").capacitor_operations == 0
    heavy = checker.solve(_loads(feeder, 1.4, 2), strategy="no-control")
    assert heavy.capacitor_operations == 1 and heavy.capacitors_on["cap1"] == 1.0
    assert {c.name: c.kvar for c in apply_devices(feeder, heavy.taps, heavy.capacitors_on).capacitors}["cap1"] == [
        200.0] * 3
