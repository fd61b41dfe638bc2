"""LinDist3Flow against OpenDSS, the centralized OPF, its AC check, and the area subproblem."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest

from extods.case.config import ConfigError, load_config
from extods.cli.main import main
from extods.feeder.dss import dss_solution_of
from extods.feeder.model import load_feeder
from extods.model.area import AreaProblem
from extods.model.centralized import cvxpy_problem, solve_centralized
from extods.model.lindist import build_model, nodal_load_pu, powerflow_state, solve_powerflow
from extods.model.qp import VoltageLimits, opf_qp

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "configs" / "ieee123_5area.toml"


def lindist_error(feeder) -> tuple[float, float]:
    lin = solve_powerflow(feeder)
    ac = dss_solution_of(feeder)
    assert set(lin) == set(ac), "LinDist3Flow and OpenDSS see the same nodes"
    diff = np.array([abs(lin[n] - ac[n]) for n in lin])
    return float(diff.max()), float(diff.mean())


@pytest.mark.parametrize("name", ["ieee13", "ieee123"])
def test_lindist3flow_matches_opendss_within_0_01_pu(name):
    worst, mean = lindist_error(load_feeder(ROOT / "feeders" / f"{name}.json"))
    print(f"{name}: LinDist3Flow vs OpenDSS max {worst:.5f} pu, mean {mean:.5f} pu")
    assert worst <= 0.01
    assert mean <= 0.005


def test_lindist3flow_tracks_opendss_on_the_default_case_with_pv():
    feeder = load_config(DEFAULT).load_case_feeder()  # 1.5 x load, 20 PV units at available power
    worst, _ = lindist_error(feeder)
    assert worst <= 0.012


def test_delta_leg_c_a_is_allocated_in_cyclic_order():
    feeder = load_feeder(ROOT / "feeders" / "ieee123.json")
    ca = next(ld for ld in feeder.loads if ld.connection == "delta" and ld.phases == ["a", "c"])
    assert ca.legs() == [("c", "a")]
    only = feeder.model_copy(update={"loads": [ca]})
    s = nodal_load_pu(only)
    total = complex(ca.kw[0], ca.kvar[0]) / (feeder.s_base_mva * 1000)
    # phase c leads the leg (-30 degrees), phase a trails it (+30 degrees); the parts add up to the leg
    assert np.angle(s[(ca.bus, "c")] / total, deg=True) == pytest.approx(-30)
    assert np.angle(s[(ca.bus, "a")] / total, deg=True) == pytest.approx(30)
    assert s[(ca.bus, "a")] + s[(ca.bus, "c")] == pytest.approx(total)


def test_more_load_lowers_voltages_and_the_source_stays_fixed():
    """(Single nodes may rise: mutual coupling between phases; the mean and the minimum must fall.)"""
    feeder = load_feeder(ROOT / "feeders" / "ieee13.json")
    base = solve_powerflow(feeder)
    heavier = feeder.model_copy(deep=True)
    for ld in heavier.loads:
        ld.kw = [2 * x for x in ld.kw]
    v2 = solve_powerflow(heavier)
    assert np.mean(list(v2.values())) < np.mean(list(base.values())) - 1e-3
    assert min(v2.values()) < min(base.values()) - 1e-3
    assert v2[(feeder.source.bus, "a")] == pytest.approx(feeder.source.v_pu)


@pytest.fixture(scope="module")
def case_feeder():
    return load_config(DEFAULT).load_case_feeder()


@pytest.fixture(scope="module")
def centralized(case_feeder):
    return solve_centralized(case_feeder, VoltageLimits(0.95, 1.05))


def test_centralized_opf_keeps_every_voltage_in_band_and_beats_unity_pf(case_feeder, centralized):
    assert centralized.status == "optimal"
    v = np.array(list(centralized.voltages_pu.values()))
    assert v.min() >= 0.95 - 1e-6 and v.max() <= 1.05 + 1e-6
    # without control (PVs at available power, unity pf) the objective is worse
    model, x = powerflow_state(case_feeder)
    qp = opf_qp(model, VoltageLimits())
    assert centralized.objective < qp.objective(x) - 1e-3
    # and without PV the base case dips below the band: the OPF has work to do
    assert min(solve_powerflow(case_feeder, use_pv=False).values()) < 0.95
    units = {pv.name: pv for pv in case_feeder.pvs}
    for pv, _bus, _ph, p, q in centralized.setpoints:  # per phase: an equal share of the unit's limits (kW)
        n = len(units[pv].phases)
        assert -1e-3 <= p <= units[pv].kw_available / n + 1e-3
        assert np.hypot(p, q) <= units[pv].kva_rating / n + 1e-3


def test_centralized_setpoints_hold_in_the_ac_model(case_feeder, centralized):
    pv_out = {(pv, ph): (p, q) for pv, _bus, ph, p, q in centralized.setpoints}
    ac = dss_solution_of(case_feeder, pv_out)
    lin = centralized.voltages_pu
    assert max(abs(lin[n] - ac[n]) for n in lin) < 0.012
    assert min(ac.values()) > 0.945  # the linear model's small error can leave a node a hair under 0.95


def test_centralized_command_writes_files_and_validate_reports(tmp_path, capsys):
    out = tmp_path / "cen"
    assert main(["centralized", "--config", str(DEFAULT), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in ("status", "objective", "solve_time_s", "v_min_pu", "v_max_pu"):
        assert key in summary
    assert summary["status"] == "optimal" and summary["v_min_pu"] >= 0.95 - 1e-6
    header = (out / "setpoints.csv").read_text().splitlines()[0]
    assert header == "pv,bus,phase,p_kw,q_kvar"
    assert (out / "voltages.csv").read_text().splitlines()[0] == "bus,phase,v_pu"
    capsys.readouterr()
    code = main(["validate", "--config", str(DEFAULT), "--setpoints", str(out / "setpoints.csv"), "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code in (0, 1)
    assert report["max_abs_diff_lindist_ac_pu"] < 0.012
    assert report["ac_v_min_pu"] > 0.94 and report["ac_v_max_pu"] < 1.06
    assert code == (1 if report["nodes_outside_band"] else 0)


def test_infeasible_opf_reports_status_not_traceback(tmp_path, capsys):
    cfg = tmp_path / "tight.toml"
    text = DEFAULT.read_text().replace("v_min_pu = 0.95", "v_min_pu = 1.045")
    text = text.replace('feeder = "../feeders/ieee123.json"', f'feeder = "{ROOT / "feeders" / "ieee123.json"}"')
    cfg.write_text(text)
    assert main(["centralized", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 1
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert "infeasible" in summary["status"]
    assert summary["objective"] is None


def test_powerflow_command(tmp_path):
    out = tmp_path / "pf.csv"
    assert main(["powerflow", "--feeder", str(ROOT / "feeders" / "ieee13.json"), "--out", str(out)]) == 0
    rows = out.read_text().splitlines()
    assert rows[0] == "bus,phase,v_pu" and len(rows) == 1 + 41
    assert {r.split(",")[1] for r in rows[1:]} == {"a", "b", "c"}


# -- config errors ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (lambda t: t.replace("rho = 50.0", "rho = -1"), "admm.rho"),
        (lambda t: t.replace('bus = "65"', 'bus = "nowhere"'), "pv.0.bus"),
        (lambda t: t.replace("[admm]", "[admm\n"), "not valid TOML"),
        (lambda t: t + "\nbogus = 1\n", "bogus"),
        (lambda t: t.replace('bus = "20"\nphases = ["a"]', 'bus = "20"\nphases = ["b"]'), "pv.6.phases"),
    ],
)
def test_config_errors_are_one_line_naming_file_and_field(tmp_path, edit, expected):
    path = tmp_path / "case.toml"
    shutil.copy(ROOT / "feeders" / "ieee123.json", tmp_path / "ieee123.json")
    path.write_text(edit(DEFAULT.read_text().replace("../feeders/ieee123.json", "ieee123.json")))
    with pytest.raises(ConfigError) as err:
        load_config(path).load_case_feeder()
    message = str(err.value)
    assert "\n" not in message and str(path) in message and expected in message


def test_cli_config_error_exits_2(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text('name = "x"\nfeeder = "missing.json"\n')
    assert main(["centralized", "--config", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "missing.json" in err


# -- the area subproblem ---------------------------------------------------------------------------
def test_area_resolve_by_data_update_equals_cvxpy_from_scratch():
    from extods.case.prepared import prepare_case

    case = prepare_case(load_config(DEFAULT))
    rng = np.random.default_rng(3)
    for a, spec in case.specs.items():
        problem = AreaProblem(case.feeder, buses=spec.buses, ghost_ties=spec.ghost_ties, root_tie=spec.root_tie,
                              shared_keys=spec.shared_keys, rho=50.0)
        for _ in range(3):
            tau = case.tau0[case.index[a]] * (1 + 0.01 * rng.standard_normal(len(spec.shared_keys)))
            lam = 0.05 * rng.standard_normal(len(tau))
            fast = problem.solve(tau, lam)
            assert fast.ok, fast.status
            prob, x = cvxpy_problem(problem.admm_qp(tau, lam))
            prob.solve(solver=cp.CLARABEL)
            slow = np.asarray(x.value)[problem.shared_index]
            np.testing.assert_allclose(fast.gamma, slow, atol=2e-5)


def test_area_problem_reports_bad_input_instead_of_raising():
    feeder = load_config(DEFAULT).load_case_feeder()
    model = build_model(feeder)
    some_bus = feeder.buses[3].name
    problem = AreaProblem(feeder, buses=[b.name for b in feeder.buses], ghost_ties=[], root_tie=None,
                          shared_keys=[("w", "", some_bus, feeder.buses[3].phases[0])], rho=50.0)
    sol = problem.solve(np.ones(3), np.zeros(3))  # wrong length
    assert not sol.ok and sol.status == "BadInput"
    assert model.n_nodes == 274


def test_lindist3flow_matches_opendss_on_the_small_test_feeder(tmp_path):
    """Delta load, regulator, in-line transformer off its nominal tap, open switch, 1- and 2-phase laterals."""
    import warnings

    from dss_cases import write_small_feeder
    from extods.feeder.dss import import_dss

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        feeder = import_dss(write_small_feeder(tmp_path), open_switches=["tie"])
    assert any(b.kind == "transformer" and b.taps for b in feeder.branches), "the case exercises a transformer tap"
    worst, _ = lindist_error(feeder)
    assert worst <= 0.01


def test_a_failed_fast_solve_is_retried_with_iterative_refinement():
    from extods.case.prepared import prepare_case

    case = prepare_case(load_config(DEFAULT))
    spec = case.specs[5]
    problem = AreaProblem(case.feeder, buses=spec.buses, ghost_ties=spec.ghost_ties, root_tie=spec.root_tie,
                          shared_keys=spec.shared_keys, rho=50.0)
    tau, lam = case.tau0[case.index[5]], np.zeros(len(spec.shared_keys))
    reference = problem.solve(tau, lam)

    class Failing:  # stands in for the fast solver hitting a numerical failure
        def update(self, **_: object) -> None:
            pass

        def solve(self) -> object:
            return type("Sol", (), {"status": "InsufficientProgress", "x": []})()

    problem._solver = Failing()
    again = problem.solve(tau, lam)
    assert again.ok and problem.fallbacks == 1
    # same problem, refined vs unrefined solve: equal to Clarabel's default tolerances (weak tie flows ~1e-6)
    np.testing.assert_allclose(again.gamma, reference.gamma, atol=5e-6)


def test_area_payload_carries_the_whole_feeders_loss_terms():
    """An agent holds only its part of the feeder: the loss terms it needs come in the payload, and its
    model then equals the one built from the whole feeder."""
    from extods.area.payload import build_problem, parse_payload
    from extods.case.prepared import prepare_case
    from extods.model.lindist import loss_terms

    case = prepare_case(load_config(DEFAULT))
    terms = loss_terms(case.feeder)
    assert max(abs(v[0]) for v in terms.values()) > 0  # the case has losses to carry
    for a, spec in case.specs.items():
        config = parse_payload(case.payloads[a])
        losses = config.payload.losses
        assert losses and all(losses[k] == pytest.approx(terms[k]) for k in losses)
        remote = build_problem(config)
        local = AreaProblem(case.feeder, buses=spec.buses, ghost_ties=spec.ghost_ties, root_tie=spec.root_tie,
                            shared_keys=spec.shared_keys, rho=config.payload.rho, limits=config.limits)
        assert sorted(remote.model.flows) == sorted(local.model.flows)
        tau, lam = case.tau0[case.index[a]], np.zeros(len(spec.shared_keys))
        got, want = remote.solve(tau, lam), local.solve(tau, lam)
        assert got.ok and want.ok
        np.testing.assert_allclose(got.gamma, want.gamma, atol=1e-6)


def test_ieee34_case_has_work_for_the_opf_and_solves():
    cfg = load_config(ROOT / "configs" / "ieee34_3area.toml")
    feeder = cfg.load_case_feeder()
    assert min(solve_powerflow(feeder, use_pv=False).values()) < cfg.opf.v_min_pu  # the sag at 890
    result = solve_centralized(feeder, cfg.opf.limits)
    assert result.ok
    assert min(result.voltages_pu.values()) >= cfg.opf.v_min_pu - 1e-6


def test_a_missing_feeder_names_the_command_that_writes_it(tmp_path):
    text = (ROOT / "configs" / "ieee9500_20area.toml").read_text(encoding="utf-8")
    cfg_path = tmp_path / "big.toml"
    cfg_path.write_text(text.replace('"../feeders/ieee9500.json.gz"', '"nowhere/ieee9500.json.gz"'), encoding="utf-8")
    with pytest.raises(ConfigError, match=r"no such file; .*`python scripts/import_feeders.py --only ieee9500`"):
        load_config(cfg_path).load_case_feeder()


def test_a_solved_point_outside_the_pv_capability_is_not_sent_as_solved():
    """A solver's "Solved" that leaves the PV capability (a diverging run's huge data) is re-solved carefully,
    and reported as a failed solve when that too is off, so an honest agent is never flagged implausible."""
    from extods.case.prepared import prepare_case
    from extods.model.area import CAPABILITY_SLACK_REL

    case = prepare_case(load_config(DEFAULT))
    spec = case.specs[5]
    problem = AreaProblem(case.feeder, buses=spec.buses, ghost_ties=spec.ghost_ties, root_tie=spec.root_tie,
                          shared_keys=spec.shared_keys, rho=50.0)
    assert problem.model.n_pv > 0, "the case's area 5 has PV units"
    tau, lam = case.tau0[case.index[5]], np.zeros(len(spec.shared_keys))
    reference = problem.solve(tau, lam)
    assert reference.ok and problem.capability_excess(problem.last_x) <= CAPABILITY_SLACK_REL
    bad_x = problem.last_x.copy()
    qp = problem.base_qp
    bad_x[qp.soc_q[0]] = 1.06 * qp.soc_s[0]  # 6 % over the first phase's rating
    assert problem.capability_excess(bad_x) > 0.05

    class OffCapability:  # stands in for a solver that says "Solved" at a point outside the capability
        def update(self, **_: object) -> None:
            pass

        def solve(self) -> object:
            return type("Sol", (), {"status": "Solved", "x": bad_x})()

    problem._solver = OffCapability()
    again = problem.solve(tau, lam)  # the careful solver (real Clarabel) gives the sound point
    assert again.ok and problem.fallbacks == 1
    np.testing.assert_allclose(again.gamma, reference.gamma, atol=5e-6)
    problem._careful = OffCapability()
    failed = problem.solve(tau, lam)
    assert not failed.ok and failed.status == "Inaccurate"
