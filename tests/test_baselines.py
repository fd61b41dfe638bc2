"""The baselines of a short day (no control, Volt-VAR) and the metrics they and the DOPF share."""

from __future__ import annotations

import warnings
from datetime import datetime
from pathlib import Path

import pytest

from extods.feeder.dss import DssImportWarning, import_dss
from extods.feeder.model import Feeder
from extods.operation.ac_check import ACChecker
from extods.operation.baselines import run_baselines
from extods.operation.metrics import day_metrics, period_metrics
from extods.operation.profiles import ProfileConfig, ProfileSource

_CASE = """\
Clear
New Circuit.day basekv=12.47 pu=1.03 phases=3 bus1=src R1=0 X1=0.0001 R0=0 X0=0.0001
New Line.l1 phases=3 bus1=src bus2=m r1=0.35 x1=0.7 r0=0.8 x0=1.9 c1=0 c0=0 length=4 units=km
New Line.l2 phases=3 bus1=m bus2=far r1=0.35 x1=0.7 r0=0.8 x0=1.9 c1=0 c0=0 length=4 units=km
New Load.m bus1=m phases=3 kV=12.47 kW=900 kvar=300 model=1
New Load.far bus1=far phases=3 kV=12.47 kW=1200 kvar=400 model=1
New PVSystem.pv bus1=far phases=3 kV=12.47 kVA=3000 Pmpp=3000 irradiance=1
Set VoltageBases=[12.47]
CalcVoltageBases
Solve
"""
# 2-hour periods: night, morning, noon (PV over-voltage), afternoon, evening peak (under-voltage), night
PROFILE = "period,loads,pvs\n0,0.4,0\n1,0.6,0.4\n2,0.5,1.0\n3,0.6,0.6\n4,1.6,0\n5,0.7,0\n"


@pytest.fixture(scope="module")
def day(tmp_path_factory: pytest.TempPathFactory) -> tuple[Feeder, ProfileSource]:
    folder = tmp_path_factory.mktemp("day")
    (folder / "case.dss").write_text(_CASE)
    (folder / "day.csv").write_text(PROFILE)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DssImportWarning)
        feeder = import_dss(folder / "case.dss")
    source = ProfileSource(feeder, ProfileConfig(csv=Path("day.csv")), base_dir=folder,
                           start=datetime(2026, 6, 1), period_s=7200.0)
    return feeder, source


def test_baselines_of_a_short_day(day: tuple[Feeder, ProfileSource]) -> None:
    feeder, source = day
    checker = ACChecker(feeder)
    got = run_baselines(feeder, source, 6, checker=checker)
    plain, vv = got["no-control"], got["volt-var"]
    assert plain.periods == vv.periods == 6 and [m.period for m in plain.per_period] == list(range(6))
    # no control: full output at unity, over-voltage at noon and under-voltage in the evening peak
    assert plain.curtailed_kwh == pytest.approx(0.0, abs=1e-3) and plain.reactive_kvarh == pytest.approx(0, abs=1e-3)
    noon, evening = plain.per_period[2], plain.per_period[4]
    assert noon.v_max_pu > 1.05 and evening.v_min_pu < 0.95 and plain.node_periods_outside > 0
    # Volt-VAR absorbs at noon and injects in the evening: a narrower envelope, fewer violations
    assert vv.per_period[2].v_max_pu < noon.v_max_pu and vv.per_period[4].v_min_pu > evening.v_min_pu
    assert vv.reactive_kvarh > 100.0 and vv.node_periods_outside <= plain.node_periods_outside
    assert vv.objective < plain.objective
    assert plain.envelope[2] == (2, noon.v_min_pu, noon.v_max_pu)
    # the metrics are what the AC solves say: recount period 2 of Volt-VAR and period 4 of no control (Volt-VAR
    # re-solved from another starting state settles to within OpenDSS's control tolerance of the same point)
    for strategy, k, metrics, rel in (("volt-var", 2, vv, 0.01), ("no-control", 4, plain, 1e-6)):
        ac = checker.solve(source.inputs(k), setpoints=None, strategy=strategy)  # type: ignore[arg-type]
        m = metrics.per_period[k]
        assert m.nodes_outside == sum(1 for v in ac.v_pu.values() if not 0.95 <= v <= 1.05)
        assert m.objective == pytest.approx(sum((v - 1) ** 2 for v in ac.v_pu.values()), rel=rel)
        assert m.reactive_kvarh == pytest.approx(sum(abs(q) for q in ac.pv_kvar.values()) * 2.0, rel=rel, abs=0.1)
        assert m.curtailed_kwh == pytest.approx(ac.curtailed_kw * 2.0, rel=rel, abs=0.1)
    assert plain.node_periods_outside == sum(m.nodes_outside for m in plain.per_period)
    assert plain.v_max_pu == max(m.v_max_pu for m in plain.per_period)
    as_json = vv.as_dict(per_period=True)
    assert as_json["node_periods_outside"] == vv.node_periods_outside and len(as_json["per_period"]) == 6


def test_the_same_metrics_for_applied_setpoints(day: tuple[Feeder, ProfileSource]) -> None:
    feeder, source = day
    checker = ACChecker(feeder)
    inputs = source.inputs(2)
    # a dispatch that curtails 1 MW and absorbs 600 kvar: energies over the 2-hour period
    rows = [("pv", "far", p, (3000.0 - 1000.0) / 3, -200.0) for p in "abc"]
    ac = checker.solve(inputs, setpoints=rows)
    m = period_metrics(ac, period=2, period_s=inputs.period_s)
    assert m.curtailed_kwh == pytest.approx(1000.0 * 2, rel=1e-5)
    assert m.reactive_kvarh == pytest.approx(600.0 * 2, rel=1e-5)
    total = day_metrics("dopf", [m])
    assert total.curtailed_kwh == m.curtailed_kwh and total.node_periods_outside == m.nodes_outside
