"""Period inputs: CSV profiles, load shapes, their precedence, and the feeder's own values."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

import pytest

from extods.feeder.model import Feeder, LoadShape, PVUnit, load_feeder
from extods.operation.profiles import (
    PeriodInputs,
    ProfileConfig,
    ProfileError,
    ProfileSource,
    apply_inputs,
    feeder_inputs,
    merge_agent_values,
    read_profile_csv,
    shape_multiplier,
)

REPO = Path(__file__).resolve().parents[1]
START = datetime(2026, 6, 1, 0, 0)


@pytest.fixture(scope="module")
def ieee13() -> Feeder:
    feeder = load_feeder(REPO / "feeders" / "ieee13.json")
    return feeder.with_pvs([
        PVUnit(name="pv1", bus="675", phases=["a", "b", "c"], kva_rating=300.0, kw_available=240.0),
        PVUnit(name="pv2", bus="652", phases=["a"], kva_rating=50.0, kw_available=40.0),
    ])


def _source(feeder: Feeder, tmp_path: Path, text: str | None, **cfg: object) -> ProfileSource:
    if text is not None:
        (tmp_path / "p.csv").write_text(text)
        cfg.setdefault("csv", Path("p.csv"))
    return ProfileSource(feeder, ProfileConfig(**cfg), base_dir=tmp_path, start=START, period_s=900.0)


def test_feeder_values_without_any_profile(ieee13: Feeder, tmp_path: Path) -> None:
    src = _source(ieee13, tmp_path, None)
    got = src.inputs(3)
    assert got.t_start == datetime(2026, 6, 1, 0, 45) and got.period == 3 and got.period_s == 900.0
    assert got.load_kw == {ld.name: ld.kw for ld in ieee13.loads}
    assert got.pv_kw_available == {"pv1": 240.0, "pv2": 40.0}
    assert set(got.sources.values()) == {"feeder"}
    assert feeder_inputs(ieee13).load_kvar == got.load_kvar
    # applying the feeder's own values gives the same feeder
    assert apply_inputs(ieee13, got).model_dump() == ieee13.model_dump()


def test_csv_by_period_class_and_specific_columns(ieee13: Feeder, tmp_path: Path) -> None:
    text = "period,loads,loads_q,pvs,load:671,pv2\n0,0.5,0.25,0.0,2.0,\n1,0.8,0.8,0.5,,1.0\n"
    src = _source(ieee13, tmp_path, text)
    p0, p1 = src.inputs(0), src.inputs(1)
    ld = {x.name: x for x in ieee13.loads}
    # the specific column wins over the class column; kvar follows loads_q only for class-column loads
    assert p0.load_kw["671"] == [2 * x for x in ld["671"].kw]
    assert p0.load_kvar["671"] == [2 * x for x in ld["671"].kvar]
    assert p0.load_kw["645"] == [0.5 * x for x in ld["645"].kw]
    assert p0.load_kvar["645"] == [0.25 * x for x in ld["645"].kvar]
    # an empty cell falls back to the class column
    assert p0.pv_kw_available == {"pv1": 0.0, "pv2": 0.0}
    assert p1.pv_kw_available == {"pv1": 120.0, "pv2": 40.0}
    assert p1.load_kw["671"] == [0.8 * x for x in ld["671"].kw] and p1.sources["671"] == "csv"
    with pytest.raises(ProfileError, match=r"p\.csv: no row for period 2"):
        src.inputs(2)
    applied = apply_inputs(ieee13, p1)
    assert next(p for p in applied.pvs if p.name == "pv1").kw_available == 120.0
    assert ieee13.pvs[0].kw_available == 240.0  # the original is untouched


def test_csv_time_of_day_repeats_and_holds_the_last_row(ieee13: Feeder, tmp_path: Path) -> None:
    text = "# a comment line\ntime,pvs\n06:00,0.1\n12:00,1.0\n18:00,0.0\n"
    src = _source(ieee13, tmp_path, text)
    assert src.inputs(0).pv_kw_available["pv1"] == 0.0  # 00:00: the previous day's 18:00 row
    assert src.inputs(24).pv_kw_available["pv1"] == pytest.approx(24.0)  # 06:00
    assert src.inputs(47).pv_kw_available["pv1"] == pytest.approx(24.0)  # 11:45
    assert src.inputs(48).pv_kw_available["pv1"] == 240.0
    assert src.inputs(96 + 48).pv_kw_available["pv1"] == 240.0  # the next day


def test_csv_datetimes(ieee13: Feeder, tmp_path: Path) -> None:
    text = "time,loads\n2026-06-01T00:00,1.5\n2026-06-01T01:00,0.5\n"
    src = _source(ieee13, tmp_path, text)
    assert src.inputs(3).load_kw["671"] == [1.5 * x for x in ieee13.loads[[x.name for x in ieee13.loads].index(
        "671")].kw]
    assert src.inputs(4).sources["671"] == "csv"
    late = ProfileSource(ieee13, ProfileConfig(csv=Path("p.csv")), base_dir=tmp_path,
                         start=datetime(2026, 5, 31, 23, 0), period_s=900.0)
    with pytest.raises(ProfileError, match=r"before the first row"):
        late.inputs(0)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("when,loads\n0,1\n", r"row 1, column 1: must be 'period' or 'time' \(value 'when'\)"),
        ("period,loads\n0,abc\n", r"row 2, column 'loads': not a number \(value 'abc'\)"),
        ("period,loads\n0,1\n0,1\n", r"row 3, column period: not after the previous row \(value '0'\)"),
        ("period,loads\nx,1\n", r"row 2, column period: not an integer \(value 'x'\)"),
        ("period,loads\n0,1,2\n", r"row 2: 3 fields, the header has 2"),
        ("time,loads\n25:00,1\n", r"row 2, column time: not an ISO date-time or HH:MM\[:SS\] \(value '25:00'\)"),
        ("period,nowhere\n0,1\n", r"column 'nowhere': feeder .* has no load or PV unit"),
        ("period,pv:671\n0,1\n", r"column 'pv:671': feeder .* has no PV unit '671'"),
        ("period,pvs\n0,-1\n", r"row 2, column 'pvs': a PV multiplier must be >= 0 \(value -1.0\)"),
        ("period,loads\n0,nan\n", r"row 2, column 'loads': not finite"),
        # rows are the file's line numbers: comment and blank lines count
        ("# a comment\n\nperiod,loads\n0,1\n# another\n1,abc\n", r"row 6, column 'loads': not a number"),
        ("# a comment\nperiod,pvs\n\n0,-1\n", r"row 4, column 'pvs': a PV multiplier must be >= 0"),
    ],
)
def test_bad_csv_files_give_one_line(ieee13: Feeder, tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ProfileError, match=message) as err:
        _source(ieee13, tmp_path, text).inputs(0)
    assert "\n" not in str(err.value) and "p.csv" in str(err.value)


def test_missing_file_and_repeated_precedence(tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match=r"nope\.csv: cannot read"):
        read_profile_csv(tmp_path / "nope.csv")
    latin = tmp_path / "latin.csv"
    latin.write_bytes("period,loads\n0,1 \xb0\n".encode("latin-1"))  # not UTF-8: a one-line error, no traceback
    with pytest.raises(ProfileError, match=r"latin\.csv: not UTF-8 text \(byte 17"):
        read_profile_csv(latin)
    with pytest.raises(ValueError, match="names a source twice"):
        ProfileConfig(precedence=["csv", "csv"])


def _with_shapes(feeder: Feeder) -> Feeder:
    shapes = [
        LoadShape(name="res", interval_s=3600.0, mult=[0.1 * (i + 1) for i in range(24)]),
        LoadShape(name="sun", hour=[0.0, 12.0, 24.0], mult=[0.0, 1.0, 0.0]),
    ]
    data = feeder.model_dump()
    data["loadshapes"] = [s.model_dump() for s in shapes]
    data["loads"][0]["daily"] = "res"
    data["pvs"][0]["yearly"] = "sun"
    data["format_version"] = 3
    return Feeder.model_validate(data)


def test_shape_multiplier_follows_opendss_conventions() -> None:
    shape = LoadShape(name="s", interval_s=900.0, mult=[1.0, 2.0, 3.0, 4.0], qmult=[5.0, 6.0, 7.0, 8.0])
    # point i applies at (i + 1) * interval; hour 0 is the last point; the shape repeats
    assert shape_multiplier(shape, 0.25) == (1.0, 5.0)
    assert shape_multiplier(shape, 0.0) == (4.0, 8.0)
    assert shape_multiplier(shape, 1.0) == (4.0, 8.0)
    assert shape_multiplier(shape, 1.25) == (1.0, 5.0)
    var = LoadShape(name="v", hour=[1.0, 2.0, 4.0], mult=[1.0, 3.0, 5.0])
    assert shape_multiplier(var, 3.0) == (4.0, 4.0)
    assert shape_multiplier(var, 4.0 + 3.0) == (4.0, 4.0)


def test_precedence_between_loadshapes_and_csv(ieee13: Feeder, tmp_path: Path) -> None:
    feeder = _with_shapes(ieee13)
    first = feeder.loads[0]
    text = "period,loads,pvs\n" + "".join(f"{k},0.5,0.25\n" for k in range(96))
    # loadshapes first (the default): the shaped load and PV follow their shapes, the others the CSV
    src = _source(feeder, tmp_path, text)
    got = src.inputs(48)  # 12:00 on 1 June; the daily shape's hourly point 12 (0-based 11) applies
    assert got.load_kw[first.name] == pytest.approx([1.2 * x for x in first.kw])
    assert got.sources[first.name] == "loadshapes"
    assert got.load_kw[feeder.loads[1].name] == [0.5 * x for x in feeder.loads[1].kw]
    assert got.sources[feeder.loads[1].name] == "csv"
    assert got.pv_kw_available["pv1"] == pytest.approx(240.0) and got.sources["pv1"] == "loadshapes"
    assert got.pv_kw_available["pv2"] == pytest.approx(10.0) and got.sources["pv2"] == "csv"
    # csv first: the CSV's class columns cover everything
    src = _source(feeder, tmp_path, text, precedence=["csv", "loadshapes"])
    got = src.inputs(48)
    assert got.load_kw[first.name] == [0.5 * x for x in first.kw] and got.sources[first.name] == "csv"
    assert got.pv_kw_available["pv1"] == pytest.approx(60.0)
    # loadshapes only: the CSV is not read, unshaped elements keep the feeder's values
    src = _source(feeder, tmp_path, "garbage", precedence=["loadshapes"])
    got = src.inputs(48)
    assert got.sources[feeder.loads[1].name] == "feeder" and got.pv_kw_available["pv2"] == 40.0
    # daily mode: the PV's yearly shape does not apply
    got = _source(feeder, tmp_path, None, loadshape_mode="daily").inputs(48)
    assert got.sources["pv1"] == "feeder" and got.sources[first.name] == "loadshapes"


def test_agent_values_where_agent_ranks_first(ieee13: Feeder, tmp_path: Path) -> None:
    feeder = _with_shapes(ieee13)
    text = "period,pvs\n0,0.5\n"
    cfg = ProfileConfig(precedence=["loadshapes", "agent", "csv"], csv=Path("p.csv"))
    (tmp_path / "p.csv").write_text(text)
    src = ProfileSource(feeder, cfg, base_dir=tmp_path, start=START, period_s=900.0)
    inputs: PeriodInputs = src.inputs(0)
    merged = merge_agent_values(inputs, cfg, pv_kw_available={"pv1": 1.0, "pv2": 7.0})
    assert merged.pv_kw_available["pv1"] == inputs.pv_kw_available["pv1"]  # its shape ranks first
    assert merged.pv_kw_available["pv2"] == 7.0 and merged.sources["pv2"] == "agent"  # above the CSV
    name = feeder.loads[1].name
    merged = merge_agent_values(inputs, cfg, load_kw={name: [2 * x for x in feeder.loads[1].kw]})
    assert merged.load_kvar[name] == pytest.approx([2 * x for x in feeder.loads[1].kvar])


def test_committed_ieee123_day_profile_and_case(tmp_path: Path) -> None:
    """configs/profiles/ieee123_day.csv is what scripts/make_daily_profile.py writes, and the day case reads it."""
    import subprocess
    import sys

    from extods.case.config import load_config

    out = tmp_path / "day.csv"
    subprocess.run([sys.executable, str(REPO / "scripts" / "make_daily_profile.py"), "--out", str(out)],
                   check=True, capture_output=True)
    committed = REPO / "configs" / "profiles" / "ieee123_day.csv"
    assert out.read_text() == committed.read_text()
    table = read_profile_csv(committed)
    assert table.kind == "time_of_day" and len(table.keys) == 96
    cfg = load_config(REPO / "configs" / "ieee123_5area_day.toml")
    feeder = cfg.load_case_feeder()
    op = cfg.operation
    src = ProfileSource(feeder, op.profiles, base_dir=cfg.base_dir, start=op.start, period_s=op.period_s)
    noon, evening, night = src.inputs(52), src.inputs(78), src.inputs(12)
    assert all(pv.kw_available == pv.kva_rating for pv in feeder.pvs)
    assert sum(noon.pv_kw_available.values()) > 0.9 * sum(pv.kva_rating for pv in feeder.pvs)
    assert sum(evening.pv_kw_available.values()) < sum(noon.pv_kw_available.values()) / 10
    assert sum(map(sum, evening.load_kw.values())) > 1.3 * sum(map(sum, night.load_kw.values()))
    assert set(noon.sources.values()) == {"csv"}


@pytest.mark.parametrize("value", [float("inf"), float("nan"), 0, -900, "0min"])
def test_period_must_be_positive_and_finite(value: object) -> None:
    """An infinite period passed the check and then overflowed the period's start time (a traceback)."""
    from extods.case.operation import OperationSection, parse_period_s

    with pytest.raises(ValueError, match="must be positive"):
        parse_period_s(value)
    with pytest.raises(ValueError, match="must be positive"):
        OperationSection(period=value)  # type: ignore[arg-type]
