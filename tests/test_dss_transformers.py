"""Coupled transformers: centre-tapped split-phase units, delta-wye, floating wye, open-wye/open-delta banks.

Each case (tests/xfmr_cases.py) is imported from OpenDSS, solved by LinDist3Flow and compared with
OpenDSS's AC solution of the exported feeder; the export itself is compared with the original model.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from extods.feeder.dss import DssImportError, DssImportWarning, dss_solution_of, export_dss, import_dss, solve_dss
from extods.feeder.model import Feeder, FeederFormatError, load_feeder, save_feeder
from extods.feeder.phasing import nominal_angles
from extods.model.lindist import solve_powerflow
from extods.model.qp import VoltageLimits
from xfmr_cases import CASES, write_case

REPO = Path(__file__).resolve().parents[1]
#: LinDist3Flow against OpenDSS on these moderately loaded cases (measured: 1.5e-4 to 2.7e-3 pu); the
#: floating neutral's shift (22 % in that case) is linearised around nominal voltage (measured 0.011 pu)
LINDIST_TOL_PU = {"floating_neutral_shift": 0.02, "heavy_delta_wye": 0.01}
LINDIST_DEFAULT_TOL_PU = 0.005
ROUND_TRIP_TOL_PU = 1e-3


def _import(master: Path) -> Feeder:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DssImportWarning)
        return import_dss(master)


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Feeder]]:
    folder = tmp_path_factory.mktemp("xfmr")
    out = {}
    for name in CASES:
        master = write_case(folder, name)
        out[name] = (master, _import(master))
    return out


@pytest.mark.parametrize("name", sorted(CASES))
def test_lindist3flow_matches_opendss(imported: dict[str, tuple[Path, Feeder]], name: str) -> None:
    _, feeder = imported[name]
    lin = solve_powerflow(feeder)
    ac = dss_solution_of(feeder)
    assert set(lin) == set(ac)
    worst = max(abs(lin[k] - ac[k]) for k in lin)
    print(f"{name}: LinDist3Flow vs OpenDSS max {worst:.5f} pu")
    assert worst <= LINDIST_TOL_PU.get(name, LINDIST_DEFAULT_TOL_PU)


@pytest.mark.parametrize("name", sorted(CASES))
def test_export_round_trip_matches_the_original(
    imported: dict[str, tuple[Path, Feeder]], name: str, tmp_path: Path
) -> None:
    master, feeder = imported[name]
    original = solve_dss(master)
    exported = solve_dss(export_dss(feeder, tmp_path / "gen1"))
    assert set(exported) == set(original)
    assert max(abs(exported[k] - original[k]) for k in exported) <= ROUND_TRIP_TOL_PU
    # the file survives save/load and a second import of the export gives the same branch couplings
    save_feeder(feeder, tmp_path / "f.json")
    assert json.loads((tmp_path / "f.json").read_text())["format_version"] == 2
    again = _import(tmp_path / "gen1" / "master.dss")
    by_name = {b.name: b for b in again.branches}
    for br in feeder.branches:
        if br.coupling is not None:
            assert np.allclose(by_name[br.name].coupling, br.coupling, atol=1e-6)


def test_heavy_load_loss_terms_beat_the_lossless_model(imported: dict[str, tuple[Path, Feeder]]) -> None:
    """At 0.82 pu behind a delta-wye unit the loss terms take the error from 0.04 to 0.001 pu."""
    from extods.model.lindist import powerflow_state

    _, feeder = imported["heavy_delta_wye"]
    ac = dss_solution_of(feeder)
    with_losses = solve_powerflow(feeder)
    model, x = powerflow_state(feeder, losses=None)
    lossless = model.voltages_pu(x)
    assert all(math.isfinite(v) for v in with_losses.values())
    assert min(ac.values()) < 0.85
    err = max(abs(with_losses[k] - ac[k]) for k in ac)
    err_lossless = max(abs(lossless[k] - ac[k]) for k in ac)
    assert err < 0.01 < 0.03 < err_lossless


def test_centre_tapped_secondary_maps_legs_to_nodes_a_and_b(imported: dict[str, tuple[Path, Feeder]]) -> None:
    master, feeder = imported["centre_tapped"]
    br = {b.name: b for b in feeder.branches}
    ct1 = br["ct1"]
    # primary phase c; node 1 (phase a) in phase with it, node 2 (phase b) reversed
    assert ct1.from_phases == ["c"] and ct1.phases == ["a", "b"]
    assert np.allclose(ct1.coupling, [[1.0], [-1.0]], atol=2e-3)
    assert {b.name: b.phases for b in feeder.buses}["h1"] == ["a", "b"]
    assert feeder.bus("s1").base_kv == pytest.approx(0.12 * math.sqrt(3), rel=1e-3)
    angles = nominal_angles(feeder)
    assert math.degrees(angles[("s1", "a")]) == pytest.approx(120, abs=1e-6)
    assert abs(math.degrees(angles[("s1", "b")])) == pytest.approx(60, abs=1e-6)
    # the 240 V load is the leg a-b; the PV across both legs is split over them
    ld = next(ld for ld in feeder.loads if ld.name == "h2ab")
    assert ld.connection == "delta" and ld.phases == ["a", "b"]
    pv = next(p for p in feeder.pvs if p.name == "pv3")
    assert pv.phases == ["a", "b"]
    # the export writes it back as one 240 V generator across the legs, as the model had it
    text = export_dss(feeder, master.parent / "ct_export").read_text()
    assert "New Generator.pv3 bus1=h3.1.2 phases=1 kV=0.240177" in text
    # OpenDSS's solved angles agree with the nominal ones to within the drop
    from opendssdirect import dss

    ctx = dss.NewContext()
    ctx.Basic.AllowChangeDir(False)
    ctx.Text.Command(f'Compile "{master}"')
    ctx.Solution.Solve()
    ctx.Circuit.SetActiveBus("h3")
    engine = ctx.Bus.puVmagAngle()[1::2]
    for phase, deg in zip("ab", engine, strict=True):
        assert abs((math.degrees(angles[("h3", phase)]) - deg + 180) % 360 - 180) < 2.0


def test_open_wye_open_delta_is_one_branch_from_two_phases(imported: dict[str, tuple[Path, Feeder]]) -> None:
    _, feeder = imported["open_wye_open_delta"]
    xf = [b for b in feeder.branches if b.kind == "transformer"]
    assert len(xf) == 1
    bank = xf[0]
    assert bank.from_phases == ["a", "b"] and bank.phases == ["a", "b", "c"]
    assert bank.transformer is not None and [u.name for u in bank.transformer.units or []] == ["oa", "ob"]
    n = np.asarray(bank.coupling)
    # zero-sequence free: the three secondary phase voltages add up to zero for any primary voltages
    assert np.allclose(n.sum(axis=0), 0.0, atol=1e-6)


def test_three_winding_tertiary_is_a_twin_branch(imported: dict[str, tuple[Path, Feeder]]) -> None:
    _, feeder = imported["three_winding_tertiary"]
    br = {b.name: b for b in feeder.branches}
    main, tertiary = br["t"], br["t_tertiary"]
    assert (main.from_bus, main.to_bus, tertiary.from_bus, tertiary.to_bus) == ("p", "s", "p", "t")
    assert main.mutual is not None and main.mutual.branch == "t_tertiary"
    assert tertiary.mutual is not None and tertiary.mutual.branch == "t"
    assert main.transformer is not None and tertiary.transformer is None  # the units are written once
    assert [w.end for w in (main.transformer.units or [])[0].windings] == ["from", "to", "tertiary"]
    # the shared (primary) impedance: the tertiary's load drops the secondary's voltage
    assert np.abs(np.asarray(main.mutual.x_ohm)).max() > 0


def test_floating_delta_system_gets_the_neutral_shift_its_capacitances_set(
    imported: dict[str, tuple[Path, Feeder]],
) -> None:
    from extods.model.lindist import nominal_phasors

    master, feeder = imported["floating_neutral_shift"]
    ac = solve_dss(master)
    spread = max(ac[("s2", p)] for p in "abc") - min(ac[("s2", p)] for p in "abc")
    assert spread > 0.3  # the cable's unequal capacitances shift the neutral; a balanced model cannot follow
    _, shifts = nominal_phasors(feeder)
    assert abs(shifts["gyd"]) > 0.1
    lin = solve_powerflow(feeder)
    lin_spread = max(lin[("s2", p)] for p in "abc") - min(lin[("s2", p)] for p in "abc")
    assert lin_spread == pytest.approx(spread, abs=0.03)


def test_floating_neutral_is_eliminated(imported: dict[str, tuple[Path, Feeder]]) -> None:
    _, floating = imported["floating_wye_delta"]
    _, grounded = imported["grounded_wye_delta"]
    f = next(b for b in floating.branches if b.name == "yd")
    g = next(b for b in grounded.branches if b.name == "gyd")
    # a wye-delta unit passes no zero sequence either way: floating or grounded, the same relation
    assert np.allclose(f.coupling, g.coupling, atol=1e-6)
    assert f.transformer is not None and f.transformer.units is not None
    assert f.transformer.units[0].windings[0].nodes == [1, 2, 3, 4]


def test_a_version_1_file_still_loads_and_version_2_fields_need_version_2(
    imported: dict[str, tuple[Path, Feeder]], tmp_path: Path
) -> None:
    # the committed IEEE 123 file has no coupled transformer: it is (and stays) a version-1 file
    assert json.loads((REPO / "feeders" / "ieee123.json").read_text())["format_version"] == 1
    assert load_feeder(REPO / "feeders" / "ieee123.json").format_version == 1
    v1 = json.loads((REPO / "feeders" / "ieee13.json").read_text())
    v1["format_version"] = 1
    for br in v1["branches"]:
        for key in ("from_phases", "coupling"):
            br.pop(key, None)
        if br.get("transformer"):
            br["transformer"].pop("units", None)
    (tmp_path / "v1.json").write_text(json.dumps(v1))
    old = load_feeder(tmp_path / "v1.json")
    assert old.format_version == 1 and all(b.coupling is None for b in old.branches)
    save_feeder(old, tmp_path / "again.json")
    assert json.loads((tmp_path / "again.json").read_text())["format_version"] == 1

    _, feeder = imported["delta_wye"]
    save_feeder(feeder, tmp_path / "v2.json")
    data = json.loads((tmp_path / "v2.json").read_text())
    data["format_version"] = 1
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(FeederFormatError, match=r"bad\.json: .*need format_version 2"):
        load_feeder(tmp_path / "bad.json")
    data["format_version"] = 4
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(FeederFormatError, match=r"format_version: .*versions 1, 2, 3 \(value 4\)"):
        load_feeder(tmp_path / "bad.json")


def test_a_regulated_delta_transformer_is_refused_in_one_line(tmp_path: Path) -> None:
    master = write_case(tmp_path, "delta_wye")
    control = "New RegControl.c transformer=dy winding=2 vreg=120\nSet VoltageBases"
    master.write_text(master.read_text().replace("Set VoltageBases", control))
    with pytest.raises(DssImportError, match=r"transformer\.dy: a RegControl on a transformer other than wye-wye"):
        import_dss(master)


def test_committed_smartds_feeder_and_its_case(tmp_path: Path) -> None:
    """feeders/smartds.json (split-phase secondaries, the model's PVSystems): OPF, partition, export."""
    from extods.case.config import load_config
    from extods.case.prepared import prepare_case
    from extods.model.centralized import solve_centralized

    cfg = load_config(REPO / "configs" / "smartds_4area.toml")
    feeder = cfg.load_case_feeder()
    assert feeder.format_version == 3 and len(feeder.pvs) == 6 and len(feeder.loadshapes) == 32
    secondaries = [b for b in feeder.branches if b.from_phases is not None and len(b.from_phases) == 1]
    assert len(secondaries) == 13 and all(b.phases == ["a", "b"] for b in secondaries)
    # the export and a re-import reproduce the same AC solution
    first = solve_dss(export_dss(feeder, tmp_path / "gen1"))
    again = _import(tmp_path / "gen1" / "master.dss")
    assert max(abs(dss_solution_of(again)[k] - first[k]) for k in first) < 1e-6
    # at full PV output the secondaries rise above 1.05 pu: the OPF has work, and its result holds the band
    assert max(solve_powerflow(feeder).values()) > 1.05
    result = solve_centralized(feeder, cfg.opf.limits)
    assert result.status == "optimal"
    assert max(result.voltages_pu.values()) <= 1.05 + 1e-6
    # a PV unit across both legs of a secondary is one 240 V inverter: the OPF dispatches its legs equally
    legs: dict[str, list[tuple[float, float]]] = {}
    for pv, _, _, p_kw, q_kvar in result.setpoints:
        legs.setdefault(pv, []).append((p_kw, q_kvar))
    split = [pv for pv in feeder.pvs if pv.phases == ["a", "b"]]
    assert len(split) == 5
    for pv in split:
        (pa, qa), (pb, qb) = legs[pv.name]
        assert pa == pytest.approx(pb, abs=1e-6) and qa == pytest.approx(qb, abs=1e-6)
    # and at those setpoints the AC solution stays close to the model's (0.033 pu with free legs)
    ac = dss_solution_of(feeder, {(pv, ph): (p, q) for pv, _, ph, p, q in result.setpoints})
    assert max(abs(result.voltages_pu[k] - ac[k]) for k in ac) < 0.015
    assert len(prepare_case(cfg).partition.areas) == 4


@pytest.mark.parametrize(
    ("name", "areas"),
    [
        # the tertiary's two branches leave the primary bus p: both are ties of the area holding p
        ("three_winding_tertiary", [["src", "p"], ["s", "s2"], ["t", "t2"]]),
        # a split-phase unit (phase c to legs a, b) and a delta-wye unit as ties
        ("centre_tapped", [["src", "p"], ["s1", "h1", "h2"], ["s2", "h3"]]),
        ("delta_wye", [["src", "p"], ["s", "s2"]]),
        ("floating_neutral_shift", [["src", "p"], ["s", "s2"]]),
    ],
)
def test_area_models_agree_with_the_whole_feeder_across_coupled_ties(
    imported: dict[str, tuple[Path, Feeder]], name: str, areas: list[list[str]]
) -> None:
    """Each area's equations (ghost ties, root tie) hold at the whole-feeder solution: coupled ties decompose."""
    from extods.model.lindist import build_model, powerflow_state

    _, feeder = imported[name]
    whole, x = powerflow_state(feeder, losses=None)
    area_of = {bus: i for i, buses in enumerate(areas) for bus in buses}
    assert set(area_of) == {b.name for b in feeder.buses}
    ties = [b for b in feeder.branches if b.closed and area_of[b.from_bus] != area_of[b.to_bus]]
    assert any(b.coupling is not None for b in ties)
    for i, buses in enumerate(areas):
        ghost = [b.name for b in ties if area_of[b.from_bus] == i]
        root = [b.name for b in ties if area_of[b.to_bus] == i]
        model = build_model(feeder, buses=buses, ghost_ties=ghost, root_tie=root[0] if root else None, losses=None)
        xa = np.zeros(model.n_vars)
        for node, j in model.node_index.items():
            xa[j] = x[whole.w_index(node)]
        for (br, ph), _ in model.flow_index.items():
            xa[model.p_index(br, ph)] = x[whole.p_index(br, ph)]
            xa[model.q_index(br, ph)] = x[whole.q_index(br, ph)]
        pv_whole = {(p.pv, p.phase): k for k, p in enumerate(whole.pv_phases)}
        for k, p in enumerate(model.pv_phases):
            xa[model.pv_p_slice.start + k] = x[whole.pv_p_slice.start + pv_whole[(p.pv, p.phase)]]
            xa[model.pv_q_slice.start + k] = x[whole.pv_q_slice.start + pv_whole[(p.pv, p.phase)]]
        residual = model.a_eq @ xa - model.b_eq
        assert np.abs(residual).max() < 1e-9, (name, i)


def test_a_unit_defined_from_its_secondary_is_oriented_from_the_source(
    imported: dict[str, tuple[Path, Feeder]],
) -> None:
    _, forward = imported["delta_wye"]
    _, reversed_ = imported["delta_wye_reversed"]
    f = next(b for b in forward.branches if b.name == "dy")
    r = next(b for b in reversed_.branches if b.name == "dy")
    assert (r.from_bus, r.to_bus) == ("p", "s")
    assert r.transformer is not None and [w.end for w in r.transformer.units[0].windings] == ["to", "from"]
    assert np.allclose(r.coupling, f.coupling, atol=1e-6)
    assert np.allclose(r.x_ohm, f.x_ohm, rtol=1e-3, atol=1e-6)


def test_impedance_grounded_neutral_is_kept(imported: dict[str, tuple[Path, Feeder]], tmp_path: Path) -> None:
    _, feeder = imported["impedance_grounded_wye"]
    br = next(b for b in feeder.branches if b.name == "zg")
    assert br.transformer is not None and br.transformer.units is not None
    secondary = br.transformer.units[0].windings[1]
    assert (secondary.nodes, secondary.rneut_ohm, secondary.xneut_ohm) == ([1, 2, 3, 4], 0.5, 1.0)
    # the neutral impedance couples the phases: every off-diagonal of the secondary's Z holds it
    assert br.r_ohm[0][1] == pytest.approx(0.5, rel=1e-3) and br.x_ohm[1][2] == pytest.approx(1.0, rel=1e-3)
    save_feeder(feeder, tmp_path / "zg.json")
    assert '"rneut_ohm": 0.5' in (tmp_path / "zg.json").read_text()
    assert load_feeder(tmp_path / "zg.json") == feeder


def test_a_three_bus_unit_fed_from_its_secondary_is_refused_in_one_line(tmp_path: Path) -> None:
    master = write_case(tmp_path, "three_winding_tertiary")
    text = master.read_text()
    nodes = {"ta": ("1.0", "1.0", "1.2"), "tb": ("2.0", "2.0", "2.3"), "tc": ("3.0", "3.0", "3.1")}
    for unit, (a, b, c) in nodes.items():
        text = text.replace(f"buses=[p.{a} s.{b} t.{c}]", f"buses=[s.{b} p.{a} t.{c}]")
        assert f"Transformer.{unit} xfmrcode=u3 buses=[s." in text
    master.write_text(text)
    with pytest.raises(DssImportError, match=r"transformer\.ta, .*: a three-bus transformer must be fed from"):
        _import(master)


def test_agent_payload_carries_the_whole_feeders_phasors(imported: dict[str, tuple[Path, Feeder]]) -> None:
    """Areas cut inside a 120/240 V secondary: an agent's own part of the feeder would start its angles at
    0/-120 on the split-phase root bus; the payload's phasors keep the legs 180 degrees apart."""
    from extods.area.payload import AreaSpec, build_payload, build_problem, parse_payload
    from extods.model.lindist import powerflow_state

    _, feeder = imported["centre_tapped"]
    whole, x = powerflow_state(feeder)
    areas = [["src", "p", "s1", "s2", "h3"], ["h1"], ["h2"]]
    area_of = {bus: i for i, buses in enumerate(areas) for bus in buses}
    ties = [b for b in feeder.branches if b.closed and area_of[b.from_bus] != area_of[b.to_bus]]
    assert {b.name for b in ties} == {"tx1", "tx2"}  # triplex lines
    for i, buses in enumerate(areas):
        ghost = tuple(b.name for b in ties if area_of[b.from_bus] == i)
        root = next((b.name for b in ties if area_of[b.to_bus] == i), None)
        mine = [b for b in ties if b.name in (*ghost, root)]
        keys = tuple((q, b.name, b.to_bus, ph) for b in mine for q in ("w", "P", "Q") for ph in b.phases)
        spec = AreaSpec(area=i + 1, buses=tuple(buses), ghost_ties=ghost, root_tie=root, shared_keys=keys)
        config = parse_payload(build_payload(feeder, spec, rho=1.0, limits=VoltageLimits()))
        assert config.payload.nominal is not None
        model = build_problem(config).model
        xa = np.zeros(model.n_vars)
        for node, j in model.node_index.items():
            xa[j] = x[whole.w_index(node)]
        for br, ph in model.flow_index:
            xa[model.p_index(br, ph)] = x[whole.p_index(br, ph)]
            xa[model.q_index(br, ph)] = x[whole.q_index(br, ph)]
        pv_whole = {(p.pv, p.phase): k for k, p in enumerate(whole.pv_phases)}
        for k, p in enumerate(model.pv_phases):
            xa[model.pv_p_slice.start + k] = x[whole.pv_p_slice.start + pv_whole[(p.pv, p.phase)]]
            xa[model.pv_q_slice.start + k] = x[whole.pv_q_slice.start + pv_whole[(p.pv, p.phase)]]
        residual = (model.a_eq @ xa - model.b_eq)[: model.n_flow_rows]
        assert np.abs(residual).max() < 1e-9, i
