"""The utility's baselines in OpenDSS (IEEE 1547 Volt-Watt with Volt-VAR, PF 0.95 absorbing) and the day's
metrics every strategy gets (curtailment as a share of the available PV energy, losses, tap operations)."""

from __future__ import annotations

import json
import math
import warnings
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest

from extods.feeder.dss import DssImportWarning, import_dss
from extods.feeder.model import Feeder, load_feeder
from extods.operation.ac_check import ACChecker
from extods.operation.baselines import BASELINES, run_baselines
from extods.operation.inverter_controls import VOLT_WATT_B, fixed_pf_q_kvar, volt_watt_p_pu
from extods.operation.metrics import TapCounter
from extods.operation.profiles import ProfileConfig, ProfileSource

# a long resistive feeder whose 4 MVA PV unit at the far end lifts it above 1.06 pu at full sun, even under
# Volt-VAR; at 30 % sun it stays below 1.06 pu
_CASE = """\
Clear
New Circuit.vw basekv=12.47 pu=1.04 phases=3 bus1=src R1=0 X1=0.0001 R0=0 X0=0.0001
New Line.l1 phases=3 bus1=src bus2=m r1=0.7 x1=0.35 r0=1.2 x0=1.0 c1=0 c0=0 length=4 units=km
New Line.l2 phases=3 bus1=m bus2=far r1=0.7 x1=0.35 r0=1.2 x0=1.0 c1=0 c0=0 length=4 units=km
New Load.m bus1=m phases=3 kV=12.47 kW=450 kvar=150 model=1 vminpu=0.8 vmaxpu=1.2
New Load.far bus1=far phases=3 kV=12.47 kW=600 kvar=200 model=1 vminpu=0.8 vmaxpu=1.2
New PVSystem.pv bus1=far phases=3 kV=12.47 kVA=4000 Pmpp=4000 irradiance=1
Set VoltageBases=[12.47]
CalcVoltageBases
Solve
"""
RATING_KVA = 4000.0
PROFILE = "period,loads,pvs\n0,1.0,0.3\n1,1.0,1.0\n2,0.8,0.9\n"
PERIOD_S = 900.0


@pytest.fixture(scope="module")
def day(tmp_path_factory: pytest.TempPathFactory) -> tuple[Feeder, ProfileSource, ACChecker]:
    folder = tmp_path_factory.mktemp("vw")
    (folder / "case.dss").write_text(_CASE)
    (folder / "day.csv").write_text(PROFILE)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DssImportWarning)
        feeder = import_dss(folder / "case.dss")
    source = ProfileSource(feeder, ProfileConfig(csv=Path("day.csv")), base_dir=folder,
                           start=datetime(2026, 6, 1, 12), period_s=PERIOD_S)
    return feeder, source, ACChecker(feeder)


def test_volt_watt_curtails_in_opendss_when_a_node_exceeds_1_06_pu(day: tuple[Feeder, ProfileSource, ACChecker]):
    """Above V1 = 1.06 pu the 1547 category B Volt-Watt curve limits P (1.0 pu at 1.06 to 0.2 pu at 1.10, in pu
    of the rating), on top of Volt-VAR: OpenDSS's InvControl curtails where Volt-VAR alone does not."""
    _, source, checker = day
    assert VOLT_WATT_B == ((1.06, 1.0), (1.10, 0.2))
    assert volt_watt_p_pu(1.05) == 1.0 and volt_watt_p_pu(1.08) == pytest.approx(0.6) and volt_watt_p_pu(1.2) == 0.2
    noon = source.inputs(1)
    vv = checker.solve(noon, strategy="volt-var")
    vw = checker.solve(noon, strategy="volt-watt")
    assert vv.v_max_pu > 1.06 and vv.pv_v_pu is not None and vv.pv_v_pu["pv"] > 1.06  # Volt-VAR alone: above V1
    assert vw.pv_v_pu is not None and vw.pv_v_pu["pv"] > 1.06
    # curtailed beyond Volt-VAR's own (reactive priority) curtailment, down to the curve's limit at the
    # voltage the control read (OpenDSS's static control loop settles within about 1 % of the rating)
    assert vw.curtailed_kw > vv.curtailed_kw + 0.1 * RATING_KVA
    limit_kw = min(volt_watt_p_pu(vw.pv_v_pu["pv"]) * RATING_KVA, math.sqrt(RATING_KVA**2 - vw.pv_kvar["pv"] ** 2))
    assert vw.pv_kw["pv"] == pytest.approx(limit_kw, abs=0.02 * RATING_KVA)
    assert vw.v_max_pu < vv.v_max_pu and vw.pv_kvar["pv"] < 0  # lower voltages, still absorbing
    # at 30 % sun no node reaches 1.06 pu: Volt-Watt leaves P alone (all of the available power)
    light = checker.solve(source.inputs(0), strategy="volt-watt")
    assert light.v_max_pu < 1.06 and light.curtailed_kw == pytest.approx(0.0, abs=1e-3 * RATING_KVA)


def test_fixed_power_factor_absorbs_at_0_95(day: tuple[Feeder, ProfileSource, ACChecker]):
    _, source, checker = day
    for k in (0, 1):
        ac = checker.solve(source.inputs(k), strategy="pf-0.95-absorbing")
        p, q = ac.pv_kw["pv"], ac.pv_kvar["pv"]
        assert q == pytest.approx(fixed_pf_q_kvar(p), rel=1e-3) and q < 0  # pf 0.95, absorbing
        assert math.hypot(p, q) <= RATING_KVA * (1 + 1e-6)
    # at full sun P and Q together would exceed the rating: power-factor priority scales both down
    assert ac.curtailed_kw == pytest.approx(RATING_KVA * (1 - 0.95), rel=1e-3)


def test_every_strategy_gets_consistent_day_metrics(day: tuple[Feeder, ProfileSource, ACChecker]):
    """Curtailed % is curtailed kWh over the available kWh (computed here from the profile and the ratings);
    losses are what OpenDSS's energy balance says: source + PV - loads."""
    feeder, source, checker = day
    got = run_baselines(feeder, source, 3, checker=checker)
    assert list(got) == list(BASELINES) == ["no-control", "volt-var", "volt-watt", "pf-0.95-absorbing"]
    hours = PERIOD_S / 3600.0
    available = sum(min(source.inputs(k).pv_kw_available["pv"], RATING_KVA) * hours for k in range(3))
    assert available == pytest.approx((0.3 + 1.0 + 0.9) * RATING_KVA * hours)
    for name, m in got.items():
        assert m.available_kwh == pytest.approx(available, rel=1e-9)
        assert m.curtailed_percent == pytest.approx(100.0 * m.curtailed_kwh / available, rel=1e-9)
        assert m.as_dict()["curtailed_percent"] == m.curtailed_percent
        assert m.worst_violation_pu == pytest.approx(max(max(p.v_max_pu - 1.05, 0.95 - p.v_min_pu, 0.0)
                                                         for p in m.per_period), abs=1e-12)
        assert m.losses_kwh == pytest.approx(sum(p.losses_kwh for p in m.per_period)) and m.losses_kwh > 0
        assert m.tap_operations == 0 and m.regulators == 0 and m.as_dict()["tap_operations"] is None, name
    plain, vw = got["no-control"], got["volt-watt"]
    assert plain.curtailed_percent == pytest.approx(0.0, abs=1e-6) and vw.curtailed_percent > 5.0
    # the losses are OpenDSS's: its energy balance at noon (constant-power loads draw their kW at any voltage)
    noon = source.inputs(1)
    load_kw = sum(sum(noon.load_kw[ld.name]) for ld in feeder.loads)
    for strategy in ("no-control", "volt-watt"):
        ac = checker.solve(noon, strategy=strategy)  # type: ignore[arg-type]
        assert ac.losses_kw == pytest.approx(ac.source_kw + sum(ac.pv_kw.values()) - load_kw, rel=1e-3)


def test_tap_operations_read_the_regulators_taps():
    """IEEE 13's regulator is held at the feeder file's taps (no operations); taps that move count steps."""
    feeder = load_feeder("feeders/ieee13.json")
    reg = next(br for br in feeder.branches if br.kind == "regulator")
    checker = ACChecker(feeder)
    ratios = checker.initial_tap_ratios_pu
    assert sorted(ratios.values()) == pytest.approx(sorted(reg.taps.values()))
    source = ProfileSource(feeder, ProfileConfig(), base_dir=Path("."), start=datetime(2024, 6, 21), period_s=900.0)
    counter = TapCounter(ratios)
    for k in range(2):
        ac = checker.solve(source.inputs(k), strategy="no-control")
        assert ac.tap_ratios_pu == pytest.approx(ratios) and not ac.taps_controlled
        assert counter.operations("no-control", ac.tap_ratios_pu, ac.tap_steps_pu) == 0
    name = next(iter(ratios))
    step = ac.tap_steps_pu[name]
    moved = {**ratios, name: ratios[name] + 3 * step}
    assert counter.operations("no-control", moved, ac.tap_steps_pu) == 3
    assert counter.operations("no-control", moved, ac.tap_steps_pu) == 0
    assert counter.operations("volt-var", moved, ac.tap_steps_pu) == 3  # each strategy from the feeder file's taps


def _strategies_csv(folder: Path, names: list[str]) -> None:
    lines = ["period,t_start,strategy,ok,v_min_pu,v_max_pu,curtailed_kwh,losses_kwh"]
    for p in range(4):
        for i, n in enumerate(names):
            lines.append(f"{p},2024-06-21T12:{15 * p:02d}:00,{n},1,{0.96 + 0.01 * i},{1.04 + 0.01 * i},{i * p},{p + i}")
    (folder / "strategies.csv").write_text("\n".join(lines) + "\n")


def test_the_strategies_figure_tells_strategies_apart_by_line_style(tmp_path: Path, monkeypatch: Any):
    """Greyscale: in the rendered figure (SVG) every strategy's lines have their own dash pattern and marker."""
    import io
    import re

    import extods.plots.strategies as st

    names = ["no-control", "volt-var", "volt-watt", "pf-0.95-absorbing", "dopf"]
    _strategies_csv(tmp_path, names)
    drawn: list[Any] = []
    monkeypatch.setattr(st, "save", lambda fig, *args, **kwargs: drawn.append(fig))
    st.draw_strategies(tmp_path, (0.95, 1.05), tmp_path, pdf=False)
    (fig,) = drawn
    assert len(fig.axes) == 3  # voltage envelope, curtailment, losses, one above the other
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == [st.LABELS[n] for n in names]
    svg = io.StringIO()
    fig.savefig(svg, format="svg")
    groups = re.findall(r'<g id="strategy:([^:"]+):([a-z_]+)">\s*<path [^>]*style="([^"]*)"', svg.getvalue())
    assert {(n, k) for n, k, _ in groups} == {(n, k) for n in names
                                              for k in ("v_max_pu", "v_min_pu", "curtailed_kwh", "losses_kwh")}
    dashes = {n: (re.search(r"stroke-dasharray: ([^;]+)", style) or [None, "solid"])[1] for n, _, style in groups}
    assert len(set(dashes.values())) == len(names), f"two strategies share a line style: {dashes}"
    markers = {ln.get_gid().split(":")[1]: ln.get_marker() for ln in fig.axes[1].get_lines() if ln.get_gid()}
    assert len(set(markers.values())) == len(names)


def test_the_delay_figure_draws_each_areas_median_in_its_own_line_style(tmp_path: Path, monkeypatch: Any):
    """operation_delays in greyscale: besides its marker shape, every area's median is a line of its own dashes."""
    import io
    import re

    import extods.plots.operation as op

    (tmp_path / "iterations.csv").write_text("k,threshold_s\n" + "".join(f"{k},0.2\n" for k in range(8)))
    (tmp_path / "area_iterations.csv").write_text(
        "k,area,d_s\n" + "".join(f"{k},{a},{0.01 * a + 0.001 * k}\n" for k in range(8) for a in (1, 2, 3, 4)))
    rows = [{"period": str(p), "k_first": str(2 * p), "iterations": "2"} for p in range(4)]
    drawn: list[Any] = []
    monkeypatch.setattr(op, "save", lambda fig, *args, **kwargs: drawn.append(fig))
    op.draw_delays(tmp_path, rows, tmp_path, pdf=False)
    svg = io.StringIO()
    drawn[0].savefig(svg, format="svg")
    styles = dict(re.findall(r'<g id="delay-median:(\d+)">\s*<path [^>]*style="([^"]*)"', svg.getvalue()))
    assert sorted(styles) == ["1", "2", "3", "4"]
    dashes = {a: (re.search(r"stroke-dasharray: ([^;]+)", st) or [None, "solid"])[1] for a, st in styles.items()}
    assert len(set(dashes.values())) == 4, f"two areas share a line style: {dashes}"


def test_the_day_table_has_every_metric():
    from extods.plots.strategies import strategies_table

    m = {"periods": 4, "node_periods_outside": 7, "worst_violation_pu": 0.0123, "objective": 1.5,
         "available_pv_kwh": 2000.0, "curtailed_kwh": 50.0, "curtailed_percent": 2.5, "reactive_kvarh": 300.0,
         "losses_kwh": 40.0, "tap_operations": 0, "regulators": 3, "taps_controlled": False,
         "v_min_pu": 0.97, "v_max_pu": 1.06}
    text = "\n".join(strategies_table({"periods_run": 4, "strategies": {"volt-watt": m}}, (0.95, 1.05)))
    row = next(line for line in text.splitlines() if line.startswith("| Volt-VAR + Volt-Watt"))
    assert [c.strip() for c in row.strip("|").split("|")][1:] == [
        "7", "0.0123", "50.0", "2.50", "300.0", "40.0", "0 (taps fixed)", "1.5", "0.9700", "1.0600"]
    assert "available PV energy 2,000.0 kWh" in text


SMARTDS = Path(__file__).resolve().parents[1] / "configs" / "smartds_4area.toml"


def test_a_day_reports_the_chosen_baselines_with_the_same_numbers_in_every_file(tmp_path: Path):
    """``--baselines`` picks the strategies; operation_summary.json adds up strategies.csv, and report.md shows it."""
    from extods.cli.main import main
    from extods.plots.operation import operation_tables
    from extods.results.operation import read_periods_csv

    out = tmp_path / "day"
    assert main(["operate", "--config", str(SMARTDS), "--periods", "2", "--start", "2024-06-21T12:00",
                 "--baselines", "volt-watt,pf-0.95-absorbing", "--out", str(out), "--quiet", "--no-plots"]) == 0
    summary = json.loads((out / "operation_summary.json").read_text())
    assert list(summary["strategies"]) == ["volt-watt", "pf-0.95-absorbing", "dopf"]
    rows = read_periods_csv(out / "strategies.csv")
    assert [(r["period"], r["strategy"]) for r in rows] == [
        (p, s) for p in ("0", "1") for s in ("volt-watt", "pf-0.95-absorbing", "dopf")]
    report = operation_tables(summary, [])  # report.md's text (extods plot writes it)
    for name, m in summary["strategies"].items():
        mine = [r for r in rows if r["strategy"] == name]
        for key in ("curtailed_kwh", "reactive_kvarh", "losses_kwh"):
            assert m[key] == pytest.approx(sum(float(r[key]) for r in mine), rel=1e-8), (name, key)
        available = sum(float(r["available_pv_kwh"]) for r in mine)
        assert available > 0 and m["available_pv_kwh"] == pytest.approx(available, rel=1e-8)
        assert m["curtailed_percent"] == pytest.approx(100 * m["curtailed_kwh"] / available, rel=1e-8)
        assert m["node_periods_outside"] == sum(int(r["nodes_outside"]) for r in mine)
        assert m["tap_operations"] is None and m["regulators"] == 0  # SMART-DS has no regulator
        assert f"(`{name}`) | {m['node_periods_outside']} |" in report


def test_an_unknown_baseline_is_refused_in_one_line(tmp_path: Path, capsys: Any):
    from extods.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main(["operate", "--config", str(SMARTDS), "--baselines", "volt-var,volt-wat", "--out", str(tmp_path / "d")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--baselines" in err and "'volt-wat'" in err and not (tmp_path / "d").exists()
