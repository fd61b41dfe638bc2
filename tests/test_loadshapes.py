"""OpenDSS load shapes: imported into the feeder format (version 3), exported again, and applied per period
exactly as OpenDSS's own daily simulation applies them."""

from __future__ import annotations

import json
import math
import warnings
from datetime import datetime
from pathlib import Path

import pytest

from extods.feeder.dss import DssImportWarning, export_dss, import_dss
from extods.feeder.model import Feeder, FeederFormatError, load_feeder, save_feeder
from extods.operation.profiles import ProfileConfig, ProfileSource

REPO = Path(__file__).resolve().parents[1]

# 96 points of 15 min with 8 significant digits, so the import's rounding to 6 shows
RES = [0.5 + 0.4 * math.sin(2 * math.pi * (i - 30) / 96) + 0.012345678 for i in range(96)]
SUN = [max(0.0, math.sin(math.pi * (i - 24) / 48)) for i in range(96)]

_CASE = """\
Clear
New Circuit.shapes basekv=12.47 pu=1.02 phases=3 bus1=src R1=0 X1=0.0001 R0=0 X0=0.0001
New Line.l1 phases=3 bus1=src bus2=b1 r1=0.2 x1=0.4 r0=0.6 x0=1.2 c1=0 c0=0 length=1 units=km
New Line.l2 phases=1 bus1=b1.2 bus2=b2.2 r1=0.3 x1=0.3 r0=0.6 x0=0.9 c1=0 c0=0 length=1 units=km
New Loadshape.res npts=96 minterval=15 mult=(file=res.csv)
New Loadshape.com npts=24 interval=1 mult=[{com}] qmult=[{comq}]
New Loadshape.sun npts=96 sinterval=900 mult=(file=sun.csv)
New Loadshape.step npts=4 hour=[0 6 12 18] mult=[0.2 0.6 1.0 0.4]
New Loadshape.unused npts=2 interval=1 mult=[1 2]
New Load.house bus1=b1.1 phases=1 kV=7.2 kW=40 kvar=12 model=1 vminpu=0.5 vmaxpu=1.5 daily=res
New Load.shop bus1=b1 phases=3 kV=12.47 kW=300 kvar=90 model=1 vminpu=0.5 vmaxpu=1.5 daily=com
New Load.flat bus1=b2.2 phases=1 kV=7.2 kW=25 kvar=5 model=1 vminpu=0.5 vmaxpu=1.5
New Load.yr bus1=b2.2 phases=1 kV=7.2 kW=10 kvar=2 model=1 vminpu=0.5 vmaxpu=1.5 yearly=step duty=com
New PVSystem.pv1 bus1=b1 phases=3 kV=12.47 kVA=500 Pmpp=400 irradiance=0.8 %cutin=0 %cutout=0 daily=sun
Set VoltageBases=[12.47]
CalcVoltageBases
Solve
"""


def write_case(folder: Path) -> Path:
    (folder / "res.csv").write_text("".join(f"{v:.8f}\n" for v in RES))
    (folder / "sun.csv").write_text("".join(f"{v:.8f}\n" for v in SUN))
    com = [0.3 + 0.7 * math.exp(-(((h - 13) / 4) ** 2)) for h in range(24)]
    text = _CASE.format(com=" ".join(f"{v:.6f}" for v in com), comq=" ".join(f"{0.5 * v:.6f}" for v in com))
    master = folder / "master.dss"
    master.write_text(text)
    return master


def _import(master: Path) -> Feeder:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DssImportWarning)
        return import_dss(master)


@pytest.fixture(scope="module")
def case(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Feeder]:
    master = write_case(tmp_path_factory.mktemp("shapes"))
    return master, _import(master)


def test_import_reads_every_referenced_shape(case: tuple[Path, Feeder]) -> None:
    _, feeder = case
    shapes = {s.name: s for s in feeder.loadshapes}
    assert set(shapes) == {"res", "com", "sun", "step"}  # only the referenced ones
    assert feeder.format_version == 3
    assert shapes["res"].interval_s == 900.0 and len(shapes["res"].mult) == 96 and shapes["res"].qmult is None
    assert shapes["res"].mult[40] == float(f"{RES[40]:.6g}")  # the file's values, to 6 significant digits
    assert shapes["com"].interval_s == 3600.0 and shapes["com"].qmult is not None
    assert shapes["step"].hour == [0.0, 6.0, 12.0, 18.0] and shapes["step"].interval_s is None
    loads = {ld.name: ld for ld in feeder.loads}
    assert loads["house"].daily == "res" and loads["shop"].daily == "com" and loads["flat"].daily is None
    assert loads["yr"].yearly == "step" and loads["yr"].daily is None and loads["yr"].duty == "com"
    (pv,) = feeder.pvs
    assert pv.daily == "sun" and pv.kw_available == pytest.approx(320.0)  # Pmpp x irradiance


def test_save_load_and_export_round_trip(case: tuple[Path, Feeder], tmp_path: Path) -> None:
    _, feeder = case
    save_feeder(feeder, tmp_path / "f.json")
    data = json.loads((tmp_path / "f.json").read_text())
    assert data["format_version"] == 3 and "qmult" not in data["loadshapes"][0]
    again = load_feeder(tmp_path / "f.json")
    assert again.loadshapes == feeder.loadshapes
    # the export writes the shapes and the references; OpenDSS reads them back the same
    back = _import(export_dss(feeder, tmp_path / "dss"))
    assert {s.name: s for s in back.loadshapes} == {s.name: s for s in feeder.loadshapes}
    assert {ld.name: ld.daily for ld in back.loads} == {ld.name: ld.daily for ld in feeder.loads}
    assert {p.daily for p in back.pvs} == {"sun"}
    # a version-2 file may not hold shapes; an unknown shape is refused
    data["format_version"] = 2
    (tmp_path / "v2.json").write_text(json.dumps(data))
    with pytest.raises(FeederFormatError, match=r"v2\.json: .*need format_version 3"):
        load_feeder(tmp_path / "v2.json")
    data["format_version"] = 3
    data["loads"][0]["daily"] = "nope"
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(FeederFormatError, match=r"loads\.0\.daily: unknown load shape 'nope'"):
        load_feeder(tmp_path / "bad.json")


def _opendss_daily(master: Path, hour: float) -> tuple[dict[str, tuple[float, float]], float]:
    """Load kW/kvar and PV kW in OpenDSS's own daily simulation at ``hour`` (an independent engine)."""
    from opendssdirect import dss

    ctx = dss.NewContext()
    ctx.Basic.AllowChangeDir(False)
    ctx.Text.Command(f"cd \"{master.parent}\"")
    ctx.Text.Command(f'Redirect "{master}"')
    ctx.Text.Command("Set mode=daily stepsize=15m number=1")
    # the step advances time by one step before solving
    before = hour - 0.25
    ctx.Solution.Hour(int(before))
    ctx.Solution.Seconds((before - int(before)) * 3600.0)
    ctx.Solution.Solve()
    assert ctx.Solution.DblHour() == pytest.approx(hour)
    loads = {}
    for name in ctx.Loads.AllNames():
        ctx.Circuit.SetActiveElement(f"load.{name}")
        pw = ctx.CktElement.Powers()
        loads[name] = (sum(pw[0::2]), sum(pw[1::2]))
    ctx.Circuit.SetActiveElement("pvsystem.pv1")
    pv_kw = -sum(ctx.CktElement.Powers()[0::2])
    return loads, pv_kw


@pytest.mark.parametrize("period", [0, 1, 30, 47, 52, 75, 95])
def test_period_values_equal_opendss_daily_simulation(case: tuple[Path, Feeder], period: int) -> None:
    master, feeder = case
    cfg = ProfileConfig(precedence=["loadshapes"], loadshape_mode="daily")
    src = ProfileSource(feeder, cfg, base_dir=master.parent, start=datetime(2026, 6, 1), period_s=900.0)
    inputs = src.inputs(period)
    hour = period * 0.25
    loads, pv_kw = _opendss_daily(master, hour if hour > 0 else 24.0)
    for name in ("house", "shop", "flat"):
        assert sum(inputs.load_kw[name]) == pytest.approx(loads[name][0], rel=1e-5, abs=1e-6), name
        assert sum(inputs.load_kvar[name]) == pytest.approx(loads[name][1], rel=1e-5, abs=1e-6), name
    assert inputs.pv_kw_available["pv1"] == pytest.approx(pv_kw, rel=1e-5, abs=1e-4)
    assert inputs.sources["flat"] == "feeder" and inputs.sources["house"] == "loadshapes"


def test_yearly_mode_uses_the_hour_of_the_year(case: tuple[Path, Feeder]) -> None:
    master, feeder = case
    cfg = ProfileConfig(precedence=["loadshapes"], loadshape_mode="yearly")
    # 2 January 09:00: 33 h into the year, the variable-interval shape wraps at 18 h -> 15 h: between 12 and 18
    src = ProfileSource(feeder, cfg, base_dir=master.parent, start=datetime(2026, 1, 2, 9), period_s=900.0)
    inputs = src.inputs(0)
    yr = next(ld for ld in feeder.loads if ld.name == "yr")
    assert inputs.load_kw["yr"][0] == pytest.approx(yr.kw[0] * (1.0 + (15 - 12) / 6 * (0.4 - 1.0)))
    # yearly falls back to a load's daily shape (house), as OpenDSS does
    assert inputs.sources["house"] == "loadshapes"
    # duty: hours from the run's start (period 6 starts 1.5 h in: the hourly shape's point 2, 0-based 1)
    duty = ProfileSource(feeder, ProfileConfig(loadshape_mode="duty"), base_dir=master.parent,
                         start=datetime(2026, 1, 2, 9), period_s=900.0).inputs(6)
    com = next(s for s in feeder.loadshapes if s.name == "com")
    assert com.qmult is not None
    assert duty.load_kw["yr"][0] == pytest.approx(yr.kw[0] * com.mult[1])
    assert duty.load_kvar["yr"][0] == pytest.approx(yr.kvar[0] * com.qmult[1])


def test_committed_smartds_feeder_has_its_week_of_profiles() -> None:
    feeder = load_feeder(REPO / "feeders" / "smartds.json")
    assert (REPO / "feeders" / "smartds.json").stat().st_size < 1_500_000
    assert feeder.format_version == 3
    shapes = {s.name: s for s in feeder.loadshapes}
    assert all(len(s.mult) == 672 and s.interval_s == 900.0 for s in shapes.values())
    assert all(ld.yearly in shapes for ld in feeder.loads) and all(pv.yearly in shapes for pv in feeder.pvs)
    src = ProfileSource(feeder, ProfileConfig(), base_dir=REPO, start=datetime(2026, 1, 1), period_s=900.0)
    noon, night = src.inputs(48), src.inputs(8)
    assert sum(noon.pv_kw_available.values()) > 0.5 * sum(pv.kw_available for pv in feeder.pvs)
    assert sum(night.pv_kw_available.values()) == 0.0


def test_one_point_shape_without_qmult_keeps_q_following_p(tmp_path: Path) -> None:
    """OpenDSS reports a one-point shape's missing qmult as [0.0]: imported as such, it zeroed the kvar."""
    master = tmp_path / "one.dss"
    master.write_text(
        "Clear\n"
        "New Circuit.one basekv=12.47 pu=1.0 phases=3 bus1=src R1=0 X1=0.0001 R0=0 X0=0.0001\n"
        "New Line.l1 phases=3 bus1=src bus2=b1 r1=0.2 x1=0.4 r0=0.6 x0=1.2 c1=0 c0=0 length=1 units=km\n"
        "New Loadshape.flat npts=1 interval=1 mult=[0.5]\n"
        "New Loadshape.flatq npts=1 interval=1 mult=[0.5] qmult=[0]\n"
        "New Load.a bus1=b1.1 phases=1 kV=7.2 kW=40 kvar=12 model=1 vminpu=0.5 vmaxpu=1.5 daily=flat\n"
        "New Load.b bus1=b1.2 phases=1 kV=7.2 kW=40 kvar=12 model=1 vminpu=0.5 vmaxpu=1.5 daily=flatq\n"
        "Set VoltageBases=[12.47]\nCalcVoltageBases\nSolve\n"
    )
    feeder = _import(master)
    shapes = {s.name: s for s in feeder.loadshapes}
    assert shapes["flat"].qmult is None
    assert shapes["flatq"].qmult == [0.0]
    source = ProfileSource(feeder, ProfileConfig(loadshape_mode="daily"), base_dir=tmp_path,
                           start=datetime(2024, 1, 1), period_s=900.0)
    inputs = source.inputs(0)
    assert inputs.load_kvar["a"] == pytest.approx([6.0]) and inputs.load_kvar["b"] == pytest.approx([0.0])


def test_use_actual_shape_without_qmult_keeps_the_power_factor(tmp_path: Path) -> None:
    """A use_actual shape without qmult gave the load as many kvar as kW; OpenDSS keeps the load's power factor
    (for a load with pf= given) and so does the profile source now."""
    from opendssdirect import dss

    text = (
        "Clear\n"
        "New Circuit.ua basekv=12.47 pu=1.0 phases=3 bus1=src R1=0 X1=0.0001 R0=0 X0=0.0001\n"
        "New Line.l1 phases=3 bus1=src bus2=b1 r1=0.2 x1=0.4 r0=0.6 x0=1.2 c1=0 c0=0 length=1 units=km\n"
        "New Loadshape.act npts=2 interval=1 mult=[30 40] useactual=yes\n"
        "New Load.a bus1=b1.1 phases=1 kV=7.2 kW=10 pf=0.9 model=1 vminpu=0.5 vmaxpu=1.5 daily=act\n"
        "Set VoltageBases=[12.47]\nCalcVoltageBases\nSolve\n"
    )
    master = tmp_path / "ua.dss"
    master.write_text(text)
    feeder = _import(master)
    source = ProfileSource(feeder, ProfileConfig(loadshape_mode="daily"), base_dir=tmp_path,
                           start=datetime(2024, 1, 1, 1, 0), period_s=3600.0)
    got = source.inputs(0)  # 01:00: the shape's first point
    engine = dss.NewContext()
    engine.Text.Command(f"Redirect [{master}]")
    engine.Text.Command("Set mode=daily stepsize=1h number=1")
    engine.Text.Command("Solve")
    engine.Circuit.SetActiveElement("load.a")
    p_kw, q_kvar = engine.CktElement.Powers()[:2]
    assert got.load_kw["a"] == pytest.approx([p_kw], rel=1e-6) and p_kw == pytest.approx(30.0, rel=1e-6)
    assert got.load_kvar["a"] == pytest.approx([q_kvar], rel=1e-5)
