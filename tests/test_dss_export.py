"""OpenDSS export and AC solve: round trips against OpenDSS's own solution, setpoints, errors, CLI."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from dss_cases import write_small_feeder
from extods.cli.main import main
from extods.feeder.dss import (
    DssExportError,
    DssImportWarning,
    DssSolveError,
    dss_solution_of,
    export_dss,
    import_dss,
    read_setpoints_csv,
    solve_dss,
)
from extods.feeder.model import Feeder, load_feeder

REPO = Path(__file__).resolve().parents[1]
# What the importer's round trip must keep (the spec asks 1e-3 pu; the small cases measure ~1e-6)
ROUND_TRIP_TOL_PU = 1e-4


def _quiet_import(master: Path, **kw: object) -> Feeder:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DssImportWarning)
        return import_dss(master, **kw)  # type: ignore[arg-type]


def _max_diff(a: dict[tuple[str, str], float], b: dict[tuple[str, str], float]) -> float:
    assert set(a) == set(b)
    return max(abs(a[k] - b[k]) for k in a)


@pytest.fixture(scope="module")
def small_master(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_small_feeder(tmp_path_factory.mktemp("small"))


@pytest.fixture(scope="module")
def small(small_master: Path) -> Feeder:
    return _quiet_import(small_master, open_switches=["tie"])


def test_small_feeder_round_trip_matches_opendss(small_master: Path, small: Feeder, tmp_path: Path) -> None:
    original = solve_dss(small_master, commands=["Open Line.tie 1"])
    exported = solve_dss(export_dss(small, tmp_path / "gen1"))
    # the island behind sw1 is dead in the original and absent from the export
    assert {k for k, v in original.items() if v > 0.5} == set(exported)
    assert max(abs(exported[k] - original[k]) for k in exported) < ROUND_TRIP_TOL_PU
    # the regulators really regulate: without their taps the far end would sit lower
    assert exported[("b1r", "b")] > exported[("b1", "b")] + 0.02

    again = _quiet_import(tmp_path / "gen1" / "master.dss")
    assert {b.name: b.kind for b in again.branches} == {b.name: b.kind for b in small.branches}
    reg = next(b for b in again.branches if b.kind == "regulator")
    assert reg.taps == pytest.approx(next(b for b in small.branches if b.kind == "regulator").taps)
    assert next(b for b in again.branches if b.name == "tie").closed is False
    assert _max_diff(solve_dss(export_dss(again, tmp_path / "gen2")), exported) < 1e-9


@pytest.mark.parametrize("name", ["ieee13", "ieee123"])
def test_committed_feeders_survive_export_import_export(name: str, tmp_path: Path) -> None:
    feeder = load_feeder(REPO / "feeders" / f"{name}.json")
    first = solve_dss(export_dss(feeder, tmp_path / "gen1"))
    assert len(first) == sum(len(b.phases) for b in feeder.buses)
    again = _quiet_import(tmp_path / "gen1" / "master.dss", name=name)
    assert [(b.name, b.x, b.y) for b in again.buses] == [(b.name, b.x, b.y) for b in feeder.buses]
    assert sorted(b.kind for b in again.branches) == sorted(b.kind for b in feeder.branches)
    second = dss_solution_of(again)
    assert _max_diff(second, first) < 1e-6
    lo, hi = min(first.values()), max(first.values())
    if name == "ieee123":
        # Sw7 and Sw8 open, regulator controls settled in that radial configuration
        assert (lo, hi) == pytest.approx((0.9787, 1.0495), abs=5e-4)
    else:
        assert (lo, hi) == pytest.approx((0.9610, 1.0562), abs=5e-4)


def test_ieee123_file_holds_the_expected_parts() -> None:
    feeder = load_feeder(REPO / "feeders" / "ieee123.json")
    names = {b.name for b in feeder.buses}
    assert len(names) == 130 and {"150", "150r", "149", "610", "61s"} <= names
    assert len(feeder.capacitors) == 4
    regs = [b for b in feeder.branches if b.kind == "regulator"]
    assert sum(len(b.taps or {}) for b in regs) == 7 + 2  # reg1a is one ganged three-phase unit
    assert {b.name: b.closed for b in feeder.branches if b.kind == "switch"}["sw7"] is False
    assert feeder.source.bus == "150"


def test_pv_setpoints_reach_opendss(small: Feeder) -> None:
    base = dss_solution_of(small)
    absorbing = dss_solution_of(small, {("pv5", "c"): (40.0, -30.0)})
    injecting = dss_solution_of(small, {("pv5", "c"): (40.0, 30.0)})
    assert injecting[("b5", "c")] > base[("b5", "c")] > absorbing[("b5", "c")]
    assert base == pytest.approx(dss_solution_of(small, {("pv5", "c"): (40.0, 0.0)}), abs=1e-12)


def test_pv_unity_false_leaves_out_pvs_without_setpoints(small: Feeder, tmp_path: Path) -> None:
    master = export_dss(small, tmp_path, setpoints={("g6", "a"): (5.0, 0.0)}, pv_unity=False)
    text = master.read_text()
    assert "Generator.g6_a " in text and "Generator.g6_b " not in text and "Generator.pv5_c" not in text
    assert solve_dss(master)[("b5", "c")] < dss_solution_of(small)[("b5", "c")]


def test_setpoints_must_name_the_feeders_pvs(small: Feeder, tmp_path: Path) -> None:
    with pytest.raises(DssExportError, match=r"no PV unit named 'nope'"):
        export_dss(small, tmp_path, setpoints={("nope", "a"): (1.0, 0.0)})
    with pytest.raises(DssExportError, match=r"PV 'pv5' has phases \['c'\], not phase 'a'"):
        export_dss(small, tmp_path, setpoints={("pv5", "a"): (1.0, 0.0)})


def test_hand_edited_feeder_unequal_phases_and_no_nameplate(small: Feeder, tmp_path: Path) -> None:
    """Per-phase loads, capacitors and a regulator without nameplate are written as single-phase units."""
    data = small.model_dump()
    for ld in data["loads"]:
        if ld["name"] == "ld9":
            ld["kw"], ld["kvar"] = [60.0, 80.0, 100.0], [20.0, 30.0, 40.0]
        if ld["name"] == "ld3":
            ld["kw"] = [100.0, 150.0, 200.0]
    data["capacitors"][0]["kvar"] = [50.0, 100.0, 150.0]
    for br in data["branches"]:
        if br["kind"] == "regulator":
            br["transformer"] = None
    edited = Feeder.model_validate(data)
    v_edited = solve_dss(export_dss(edited, tmp_path / "a"))
    assert abs(v_edited[("b9", "a")] - dss_solution_of(small)[("b9", "a")]) > 1e-3  # the edit matters
    back = _quiet_import(tmp_path / "a" / "master.dss")
    per_phase = {(ld.bus, ld.phases[0]): ld.kw[0] for ld in back.loads if ld.name.startswith("ld9_")}
    assert per_phase == pytest.approx({("b9", "a"): 60.0, ("b9", "b"): 80.0, ("b9", "c"): 100.0})
    legs = {tuple(ld.phases): ld.kw[0] for ld in back.loads if ld.name.startswith("ld3_")}
    assert legs == pytest.approx({("a", "b"): 100.0, ("b", "c"): 150.0, ("a", "c"): 200.0})
    assert _max_diff(solve_dss(export_dss(back, tmp_path / "b")), v_edited) < 1e-9


# --- setpoint files ----------------------------------------------------------------------------------------


def _csv(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "setpoints.csv"
    path.write_text(text, encoding="utf-8")
    return path


def test_read_setpoints_csv(small: Feeder, tmp_path: Path) -> None:
    path = _csv(tmp_path, "pv,bus,phase,p_kw,q_kvar\npv5,b5,c,35.5,-4\n\ng6,b6,a, 10,2.5\n")
    assert read_setpoints_csv(path, small) == {("pv5", "c"): (35.5, -4.0), ("g6", "a"): (10.0, 2.5)}


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("pv,bus,phase,p_kw\npv5,b5,c,1\n", r"line 1: header lacks column\(s\) q_kvar"),
        ("pv,bus,phase,p_kw,q_kvar\npv5,b5,c,abc,0\n", r"line 2: field p_kw: not a number \(value 'abc'\)"),
        ("pv,bus,phase,p_kw,q_kvar\npv5,b5,c,1,nan\n", r"line 2: field q_kvar: not finite"),
        ("pv,bus,phase,p_kw,q_kvar\npv5,b5,x,1,0\n", r"line 2: field phase: must be a, b or c \(value 'x'\)"),
        ("pv,bus,phase,p_kw,q_kvar\npv5,b5,c,1,0\npv5,b5,c,2,0\n", r"line 3: field phase: a second setpoint"),
        ("pv,bus,phase,p_kw,q_kvar\npv9,b5,c,1,0\n", r"line 2: field pv: no PV unit .* \(value 'pv9'\)"),
        ("pv,bus,phase,p_kw,q_kvar\npv5,b4,c,1,0\n", r"line 2: field bus: PV 'pv5' is at bus 'b5' \(value 'b4'\)"),
        ("pv,bus,phase,p_kw,q_kvar\npv5,b5,a,1,0\n", r"line 2: field phase: PV 'pv5' has phases"),
        ("pv,bus,phase,p_kw,q_kvar\npv5,b5\n", r"line 2: has 2 fields, the header has 5"),
    ],
)
def test_setpoint_file_errors_name_file_line_and_field(small: Feeder, tmp_path: Path, text: str, match: str) -> None:
    path = _csv(tmp_path, text)
    with pytest.raises(DssExportError, match=match) as err:
        read_setpoints_csv(path, small)
    assert str(err.value).startswith(str(path)) and "\n" not in str(err.value)


# --- solve errors and the command line ---------------------------------------------------------------------


def test_solve_errors_are_one_line(tmp_path: Path) -> None:
    with pytest.raises(DssSolveError, match="no such file"):
        solve_dss(tmp_path / "nothing.dss")
    heavy = tmp_path / "heavy.dss"
    heavy.write_text(
        "Clear\nNew Circuit.h basekv=4.16 bus1=s R1=0 X1=0.0001 R0=0 X0=0.0001\n"
        "New Line.l bus1=s bus2=t r1=5 x1=10 r0=5 x0=10 length=1 units=kft\n"
        "New Load.big bus1=t kV=4.16 kW=50000 kvar=30000 model=1 vminpu=0 vlowpu=0\n"
        "Set VoltageBases=[4.16]\nCalcVoltageBases\n"
    )
    with pytest.raises(DssSolveError, match=r"heavy\.dss: OpenDSS power flow did not converge") as err:
        solve_dss(heavy)
    assert "\n" not in str(err.value)


def test_cli_import_and_export(small_master: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "small.json"
    assert main(["import-dss", str(small_master), "-o", str(out), "--open-switch", "tie", "--name", "demo"]) == 0
    captured = capsys.readouterr()
    assert "demo: 9 buses" in captured.out and "1 regulators with 3 phases" in captured.out
    assert "2 PV units" in captured.out and "warning:" in captured.err
    assert load_feeder(out).name == "demo"

    sp = _csv(tmp_path, "pv,bus,phase,p_kw,q_kvar\npv5,b5,c,30,10\n")
    assert main(["export-dss", str(out), "-o", str(tmp_path / "dss"), "--setpoints", str(sp), "--solve"]) == 0
    line = capsys.readouterr().out.strip()
    assert "master.dss" in line and "1 PV setpoints" in line and "OpenDSS: 24 nodes" in line
    assert "kW=30 kvar=10" in (tmp_path / "dss" / "master.dss").read_text()

    assert main(["import-dss", str(small_master), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("extods import-dss: error:") and "loop" in err and err.count("\n") == 1
    bad = _csv(tmp_path, "pv,bus,phase,p_kw,q_kvar\npv5,b5,c,x,0\n")
    assert main(["export-dss", str(out), "-o", str(tmp_path / "dss"), "--setpoints", str(bad)]) == 2
    assert "field p_kw" in capsys.readouterr().err
