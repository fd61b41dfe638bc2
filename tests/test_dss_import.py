"""OpenDSS import: what the importer reads from the engine, and the errors it gives for what it cannot."""

from __future__ import annotations

import json
import math
import re
import warnings
from collections import deque
from pathlib import Path

import pytest

from dss_cases import write_meshed_feeder, write_small_feeder, write_with_extra
from extods.feeder.dss import DssImportError, DssImportWarning, import_dss
from extods.feeder.model import Feeder, FeederFormatError, load_feeder

V_LN = 4.16 / math.sqrt(3)  # 2.4018 kV: the bus base the 2.4 kV ratings are rescaled to


def _import_quietly(master: Path, **kw: object) -> Feeder:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DssImportWarning)
        return import_dss(master, **kw)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def small_master(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_small_feeder(tmp_path_factory.mktemp("small"))


@pytest.fixture(scope="module")
def small(small_master: Path) -> Feeder:
    return _import_quietly(small_master, open_switches=["TIE"])


def _import_warnings(master: Path, **kw: object) -> tuple[Feeder, list[str]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        feeder = import_dss(master, **kw)  # type: ignore[arg-type]
    assert all(issubclass(w.category, DssImportWarning) for w in caught)
    return feeder, [str(w.message) for w in caught]


def _engine_taps(master: Path) -> dict[str, float]:
    """The regulator taps, read straight from OpenDSS with its own controls (independent of the importer)."""
    from opendssdirect import dss

    ctx = dss.NewContext()
    ctx.Basic.AllowChangeDir(False)
    ctx.Text.Command(f'Compile "{master}"')
    ctx.Text.Command("Set MaxControlIter=100")
    ctx.Text.Command("Open Line.tie 1")
    ctx.Solution.Solve()
    out = {}
    for name in ("rega", "regb", "regc"):
        ctx.Transformers.Name(name)
        ctx.Transformers.Wdg(2)
        out[name[-1]] = ctx.Transformers.Tap()
    return out


def test_buses_phases_bases_and_source(small: Feeder) -> None:
    buses = {b.name: b for b in small.buses}
    assert set(buses) == {"src", "b1", "b1r", "b2", "b3", "b4", "b5", "b6", "b9"}
    assert buses["b4"].phases == ["a", "c"] and buses["b5"].phases == ["c"]
    assert buses["b2"].phases == ["a", "b", "c"]  # the geometry's neutral (node 4) is not a phase
    assert buses["src"].base_kv == pytest.approx(12.47) and buses["b6"].base_kv == pytest.approx(0.48)
    assert buses["b3"].base_kv == pytest.approx(4.16)
    assert small.source.bus == "src" and small.source.v_pu == pytest.approx(1.02)
    assert small.name == "small"


def test_branches_are_oriented_away_from_the_source(small: Feeder) -> None:
    closed = [b for b in small.branches if b.closed]
    parents = {}
    for br in closed:
        assert br.to_bus not in parents, f"{br.to_bus} fed twice"
        parents[br.to_bus] = br.from_bus
    assert small.source.bus not in parents
    # walking up from every bus reaches the source
    for bus in parents:
        seen = deque([bus])
        while seen[-1] != small.source.bus:
            seen.append(parents[seen[-1]])
            assert len(seen) < 20


def test_line_matrices_come_from_the_engine(small: Feeder) -> None:
    br = {b.name: b for b in small.branches}
    l1 = br["l1"]  # matrix linecode per kft, 2 kft long
    assert l1.r_ohm[0][0] == pytest.approx(2 * 0.0868) and l1.r_ohm[2][1] == pytest.approx(2 * 0.0302)
    assert l1.x_ohm[1][1] == pytest.approx(2 * 0.1961)
    b_aa = 2 * math.pi * 60 * 2 * 2.85e-9 * 1e6  # cmatrix 2.85 nF/kft -> total uS
    assert l1.b_us is not None and l1.b_us[0][0] == pytest.approx(b_aa, rel=1e-6)
    l3 = br["l3"]  # conductors given as .3.1: the linecode's first row belongs to phase c
    assert l3.phases == ["a", "c"]
    assert l3.r_ohm[2][2] == pytest.approx(1.2 * 0.2650) and l3.r_ohm[0][0] == pytest.approx(1.2 * 0.2660)
    assert all(l3.r_ohm[1][j] == 0 and l3.x_ohm[j][1] == 0 for j in range(3))
    l4 = br["l4"]  # single-phase line from sequence data: OpenDSS takes Z1 (per kft) for one phase
    assert l4.phases == ["c"] and l4.r_ohm[2][2] == pytest.approx(1.5 * 0.3)
    l2 = br["l2"]  # a Kron-reduced LineGeometry: full, symmetric, positive definite R
    assert l2.r_ohm[0][1] == pytest.approx(l2.r_ohm[1][0]) and l2.r_ohm[0][1] > 0
    assert {b.kind for b in (l1, l2, l3, l4)} == {"line"}


def test_regulator_bank_is_merged_with_the_settled_taps(small: Feeder, small_master: Path) -> None:
    regs = [b for b in small.branches if b.kind == "regulator"]
    assert len(regs) == 1
    reg = regs[0]
    assert (reg.name, reg.from_bus, reg.to_bus, reg.phases) == ("reg", "b1", "b1r", ["a", "b", "c"])
    expected = _engine_taps(small_master)
    assert reg.taps == pytest.approx(expected, abs=1e-9)
    assert all(t != 1.0 for t in expected.values())  # the controls did move the taps
    assert all(round((t - 1) / 0.00625, 6).is_integer() for t in reg.taps.values())
    xf = reg.transformer
    assert xf is not None and xf.kva == pytest.approx(6000) and xf.kv_to == pytest.approx(2.4 * math.sqrt(3))


def test_transformers_keep_nameplate_and_impedance_on_the_to_side(small: Feeder) -> None:
    br = {b.name: b for b in small.branches}
    t1 = br["t1"]
    # defined as buses=[b6 b3] in the DSS: oriented away from the source, nameplate swapped to match
    assert t1.kind == "transformer" and (t1.from_bus, t1.to_bus) == ("b3", "b6")
    assert t1.taps == pytest.approx({"a": 1.025, "b": 1.025, "c": 1.025})  # fixed tap, no RegControl
    xf = t1.transformer
    assert xf is not None
    assert (xf.kv_from, xf.kv_to, xf.kva, xf.r_percent, xf.x_percent) == pytest.approx((4.16, 0.48, 300, 1.2, 3.2))
    z_base = 0.48**2 * 1e3 / 300
    assert t1.r_ohm[1][1] == pytest.approx(0.012 * z_base) and t1.x_ohm[2][2] == pytest.approx(0.032 * z_base)
    sub = br["sub"]
    assert sub.transformer is not None
    assert (sub.transformer.conn_from, sub.transformer.conn_to) == ("delta", "wye")


def test_delta_wye_shift_is_in_the_coupling(small: Feeder, small_master: Path) -> None:
    """The substation's 30 degree shift is held by its coupling matrix and matches OpenDSS's solved angles."""
    from opendssdirect import dss

    from extods.feeder.phasing import nominal_angles

    sub = next(b for b in small.branches if b.name == "sub")
    assert sub.coupling is not None and not sub.taps
    angles = nominal_angles(small)
    ctx = dss.NewContext()
    ctx.Basic.AllowChangeDir(False)
    ctx.Text.Command(f'Compile "{small_master}"')
    ctx.Text.Command("Open Line.tie 1")
    ctx.Solution.Solve()
    ctx.Circuit.SetActiveBus("b1")
    engine_deg = ctx.Bus.puVmagAngle()[1::2]
    for phase, deg in zip("abc", engine_deg, strict=True):
        ours = math.degrees(angles[("b1", phase)])
        assert abs((ours - deg + 180) % 360 - 180) < 2.0, (phase, ours, deg)
    assert abs(math.degrees(angles[("b1", "a")])) == pytest.approx(30, abs=1e-6)


def test_open_switches_and_the_island_behind_one(small: Feeder, small_master: Path) -> None:
    br = {b.name: b for b in small.branches}
    assert br["tie"].kind == "switch" and br["tie"].closed is False and br["tie"].phases == ["a"]
    assert "sw1" not in br and "l6" not in br  # behind the switch the script opens
    assert "ld8" not in {ld.name for ld in small.loads}
    _, messages = _import_warnings(small_master, open_switches=["tie"])
    assert any(re.search(r"dropped 2 islanded bus\(es\) b7, b8 .*sw1, l6, ld8", m) for m in messages)


def test_loads_per_phase_delta_legs_and_rescaling(small: Feeder) -> None:
    loads = {ld.name: ld for ld in small.loads}
    ld3 = loads["ld3"]
    assert (ld3.connection, ld3.phases, ld3.kw, ld3.kvar) == ("delta", ["a", "b", "c"], [150] * 3, [70] * 3)
    ld4 = loads["ld4"]  # single-phase delta on c-a: one leg, rated at the bus's line-to-line base
    assert (ld4.connection, ld4.phases, ld4.kw, ld4.model) == ("delta", ["a", "c"], [80], "constant_impedance")
    ratio = V_LN / 2.4
    assert loads["ld2a"].kw == pytest.approx([120 * ratio**2]) and loads["ld2a"].model == "constant_impedance"
    assert loads["ld2b"].kvar == pytest.approx([40 * ratio]) and loads["ld2b"].model == "constant_current"
    assert loads["ld9"].kw == pytest.approx([70] * 3) and loads["ld9"].model == "constant_power"
    assert loads["ld6"].phases == ["a", "b", "c"] and loads["ld6"].kw == pytest.approx([50] * 3)


def test_capacitors_and_pv_units(small: Feeder) -> None:
    caps = {c.name: c for c in small.capacitors}
    assert caps["c3"].kvar == pytest.approx([100] * 3, rel=1e-9)
    assert caps["c5"].phases == ["c"] and caps["c5"].kvar == pytest.approx([25 * (V_LN / 2.4) ** 2])
    pvs = {p.name: p for p in small.pvs}
    assert (pvs["pv5"].bus, pvs["pv5"].phases) == ("b5", ["c"])
    assert (pvs["pv5"].kva_rating, pvs["pv5"].kw_available) == pytest.approx((60, 40))  # Pmpp x irradiance
    assert (pvs["g6"].phases, pvs["g6"].kva_rating, pvs["g6"].kw_available) == (["a", "b", "c"], 50, 40)


def test_a_closed_tie_is_a_loop_named_by_its_buses(small_master: Path) -> None:
    with pytest.raises(DssImportError) as err:
        _import_quietly(small_master)
    msg = str(err.value)
    assert "loop" in msg and "tie" in msg and "\n" not in msg
    for bus in ("b2", "b3", "b9", "b4"):
        assert f" {bus} " in f" {msg.replace('-', ' ')} "


def test_meshed_ring_names_its_buses(tmp_path: Path) -> None:
    with pytest.raises(DssImportError, match=r"loop through buses m\d - m\d - m\d - m\d - m\d") as err:
        import_dss(write_meshed_feeder(tmp_path))
    assert str(err.value).startswith(str(tmp_path))


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        ("New Isource.inj bus1=b3 phases=3 amps=5", r"isource\.inj: .*no isource"),
        ("New Generator.udm bus1=b3 phases=3 kV=4.16 kW=50 model=6", r"(?i)generator\.udm.*user-written model"),
        (
            "New Transformer.t3 phases=1 windings=2 buses=[b9.1.0 b9.2.0] kvs=[2.4 2.4] kvas=[100 100]",
            r"transformer\.t3: all windings are on bus 'b9'",
        ),
        ("New Reactor.r1 bus1=b9 phases=3 conn=delta kvar=100 kV=4.16", r"reactor\.r1: .*delta"),
        ("New Load.odd bus1=b9.1.4 phases=1 kV=2.4 kW=10", r"load\.odd: .*neutral on node 4"),
    ],
)
def test_unsupported_elements_are_named(tmp_path: Path, extra: str, match: str) -> None:
    with pytest.raises(DssImportError, match=match):
        _import_quietly(write_with_extra(tmp_path, extra), open_switches=["tie"])


def test_other_load_models_map_to_constant_power_with_a_warning(tmp_path: Path) -> None:
    master = write_with_extra(tmp_path, "New Load.zip bus1=b9.2 phases=1 kV=2.4 kW=10 kvar=2 model=3")
    feeder, messages = _import_warnings(master, open_switches=["tie"])
    assert any("load.zip: load model 3 is imported as constant_power" in m for m in messages)
    assert next(ld for ld in feeder.loads if ld.name == "zip").model == "constant_power"


def test_bad_inputs_give_one_line_errors(tmp_path: Path, small_master: Path) -> None:
    with pytest.raises(DssImportError, match=r"open_switches: there is no line named 'sw99'"):
        import_dss(small_master, open_switches=["sw99"])
    with pytest.raises(DssImportError, match=r"no such file"):
        import_dss(tmp_path / "missing.dss")
    broken = tmp_path / "broken.dss"
    broken.write_text("Clear\nNew Circuit.x basekv=4.16\nNew Line.l1 bus1=sourcebus bus2=b linecod=nope\n")
    with pytest.raises(DssImportError) as err:
        import_dss(broken)
    assert str(broken) in str(err.value) and "nope" in str(err.value) and "\n" not in str(err.value)


# --- the feeder format's own error messages --------------------------------------------------------------


def _write(tmp_path: Path, data: object, name: str = "f.json") -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data), encoding="utf-8")
    return path


def test_format_errors_name_file_field_and_value(tmp_path: Path, small: Feeder) -> None:
    good = small.model_dump(mode="json")
    path = _write(tmp_path, '{"name": "x", "buses": [', "broken.json")
    with pytest.raises(FeederFormatError, match=r"broken\.json: not JSON: .* line 1 column"):
        load_feeder(path)

    bad_value = json.loads(json.dumps(good))
    bad_value["buses"][2]["base_kv"] = -4.16
    with pytest.raises(FeederFormatError) as err:
        load_feeder(_write(tmp_path, bad_value, "value.json"))
    assert all(s in str(err.value) for s in ("value.json", "buses.2.base_kv", "-4.16"))

    bad_kind = json.loads(json.dumps(good))
    bad_kind["branches"][0]["kind"] = "fuse"
    with pytest.raises(FeederFormatError) as err:
        load_feeder(_write(tmp_path, bad_kind, "kind.json"))
    assert all(s in str(err.value) for s in ("kind.json", "branches.0", "kind", "fuse"))

    unknown_bus = json.loads(json.dumps(good))
    unknown_bus["branches"][3]["to_bus"] = "nowhere"
    with pytest.raises(FeederFormatError) as err:
        load_feeder(_write(tmp_path, unknown_bus, "bus.json"))
    assert all(s in str(err.value) for s in ("bus.json", "branches.3.to_bus", "nowhere"))
    assert "\n" not in str(err.value)
