"""ALADIN (docs/coordination.md): the agent's condensed curvature, the coordinator's coupled QP, the answer's
wire form and checks, and runs in the simulator against the centralized OPF (also with a stale area)."""

from __future__ import annotations

import csv
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from extods.aladin.coupled import AladinState
from extods.aladin.sensitivity import pack_symmetric, unpack_symmetric
from extods.area.curvature import condensed_answer
from extods.area.payload import build_problem, parse_payload
from extods.case.config import ConfigError, load_config, with_algorithm
from extods.case.prepared import prepare_case
from extods.errors import InputError
from extods.impairment import load_impairment
from extods.policy import make_policy
from extods.sim.runner import Simulation
from extods.wire.body import MalformedBody, MsgType, decode_body, encode_body
from extods.wire.messages import Broadcast, LocalUpdate

ROOT = Path(__file__).resolve().parents[1]
IEEE34 = ROOT / "configs" / "ieee34_3area.toml"


@pytest.fixture(scope="module")
def case():
    return prepare_case(with_algorithm(load_config(IEEE34), "aladin"))


@pytest.fixture(scope="module")
def wait_all(case, tmp_path_factory):
    """(summary, result folder) of the wait-all simulation of IEEE 34 in 3 areas with ALADIN."""
    out = tmp_path_factory.mktemp("aladin-wait-all")
    return Simulation(case, make_policy("wait-all"), tcc_s=0.001).run(out), out


def test_curvature_is_the_jacobian_of_the_proximal_solution(case):
    """W = d gamma / d(rho tau - lambda), checked against finite differences of real Clarabel solves, on the
    area with PV units (active cones and bounds); PSD and at most 1/rho."""
    area = max(case.pv_phases, key=lambda a: len(case.pv_phases[a]))
    problem = build_problem(parse_payload(case.payloads[area]))
    tau, lam = case.tau0[case.index[area]], np.zeros(len(case.index[area]))
    base = problem.solve(tau, lam)
    gradient, packed, _ = condensed_answer(problem, tau, lam)
    w = unpack_symmetric(packed, len(tau))
    rho = problem.rho_entry[0]
    eps = 1e-5
    fd = np.column_stack([(problem.solve(tau, lam - eps * e).gamma - base.gamma) / eps for e in np.eye(len(tau))])
    assert np.max(np.abs(fd - w)) < 0.05 / rho  # within 5 % of W's largest possible entry
    eig = np.linalg.eigvalsh(w)
    assert eig[0] > -1e-6 / rho and eig[-1] < 1.001 / rho
    np.testing.assert_allclose(gradient, rho * (tau - base.gamma) - lam)


def test_symmetric_packing_round_trips():
    w = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 5.0], [3.0, 5.0, 6.0]])
    assert pack_symmetric(w).tolist() == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    np.testing.assert_array_equal(unpack_symmetric(pack_symmetric(w), 3), w)
    with pytest.raises(ValueError, match="expected 6"):
        unpack_symmetric(np.zeros(5), 3)


def test_answer_on_the_wire_and_malformed_triangles_dropped():
    bc = Broadcast(iteration=4, tau=np.ones(2), lam=np.zeros(2), t1=1.5, curvature=True)
    assert decode_body(MsgType.BROADCAST, encode_body(bc), iteration=4) == bc
    bc_rho = Broadcast(iteration=4, tau=np.ones(2), lam=np.zeros(2), t1=1.5, rho=np.full(2, 3.0), curvature=True)
    assert decode_body(MsgType.BROADCAST, encode_body(bc_rho), iteration=4) == bc_rho
    plain = Broadcast(iteration=4, tau=np.ones(2), lam=np.zeros(2), t1=1.5)
    assert decode_body(MsgType.BROADCAST, encode_body(plain), iteration=4) == plain and len(encode_body(plain)) == 3
    up = LocalUpdate(iteration=4, gamma=np.ones(2), t2=1.0, t3=2.0, t_lo_s=0.1, status="Solved", objective=0.5,
                     gradient=np.array([0.1, -0.2]), curvature=np.array([0.01, 0.0, 0.02]), active_set=2**63 + 5)
    assert decode_body(MsgType.LOCAL_UPDATE, encode_body(up), iteration=4) == up
    body = encode_body(up)
    body[8][1] = body[8][1][:16]  # two values for two gradients: not a triangle
    with pytest.raises(MalformedBody):
        decode_body(MsgType.LOCAL_UPDATE, body, iteration=4)


def test_a_lying_gradient_or_curvature_is_caught():
    state = AladinState.start({1: np.array([0, 1])}, 50.0, np.ones(2))
    tau, lam = np.ones(2), np.array([0.1, -0.1])
    gamma = np.array([0.99, 1.01])
    honest = 50.0 * (tau - gamma) - lam
    w = np.array([[0.01, 0.0], [0.0, 0.005]])
    ok = SimpleNamespace(gamma=gamma, gradient=honest, curvature=pack_symmetric(w))
    assert state.check_answer(1, ok, tau, lam) is None
    lie = SimpleNamespace(gamma=gamma, gradient=honest + np.array([0.0, 1.0]), curvature=pack_symmetric(w))
    assert "gradient[1]" in state.check_answer(1, lie, tau, lam)
    steep = SimpleNamespace(gamma=gamma, gradient=honest, curvature=pack_symmetric(np.diag([0.05, 0.0])))
    assert "curvature eigenvalues" in state.check_answer(1, steep, tau, lam)
    missing = SimpleNamespace(gamma=gamma, gradient=np.zeros(0), curvature=np.zeros(0))
    assert "gradient has 0 values" in state.check_answer(1, missing, tau, lam)


def test_config_names_the_algorithm(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(IEEE34.read_text().replace('feeder = "../feeders/', f'feeder = "{ROOT}/feeders/')
                   + '\n[dopf]\nalgorithm = "newton"\n')
    with pytest.raises(ConfigError, match=r"dopf\.algorithm"):
        load_config(bad)
    with pytest.raises(InputError, match="--algorithm 'newton'"):
        with_algorithm(load_config(IEEE34), "newton")
    assert load_config(IEEE34).dopf.algorithm == "admm"  # the default stays ADMM


def test_coupled_qp_reaches_the_centralized_optimum(wait_all):
    """Wait-all on IEEE 34 in 3 areas: ALADIN stops at the centralized optimum in at most 20 rounds, the final
    audit (every area re-solved from its payload) agrees, and summary.json names the algorithm."""
    summary, _ = wait_all
    assert summary["status"] == "converged" and summary["algorithm"] == "aladin"
    assert summary["iterations"] <= 20
    assert abs(summary["objective_gap_rel"]) <= 1e-4
    assert summary["final_check"]["agrees"]
    assert summary["admm"]["method"] == "aladin" and summary["admm"]["full_steps"] >= 1


def test_a_stale_area_is_reused_and_convergence_waits_for_a_fresh_round(case, tmp_path):
    """A static threshold the largest area misses 30 % of the time: its last answer stands in (rows ``late``),
    the run still reaches the optimum, and it stops on a round where every area is on time."""
    largest = max(case.partition.areas, key=lambda a: len(a.buses)).area
    imp = tmp_path / "late.toml"
    imp.write_text(
        '[defaults]\ndownlink = { dist = "constant", value_s = 0.005 }\n'
        'uplink = { dist = "constant", value_s = 0.005 }\n'
        'compute = { dist = "constant", value_s = 0.04 }\n'
        f'[areas.{largest}]\ncompute = {{ dist = "empirical", samples_s = [0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, '
        '0.5, 0.5, 0.5] }\n')
    summary = Simulation(case, make_policy("static", threshold_s=0.2), load_impairment(imp), seed=2,
                         tcc_s=0.001).run(tmp_path)
    assert summary["converged"] and abs(summary["objective_gap_rel"]) <= 1e-4
    with open(tmp_path / "area_iterations.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    mine = [r for r in rows if int(r["area"]) == largest]
    assert any(r["outcome"] == "late" for r in mine)
    last = max(int(r["k"]) for r in rows)
    assert {r["outcome"] for r in rows if int(r["k"]) == last} == {"on_time"}


@pytest.mark.slow
def test_live_run_matches_the_simulator(wait_all, tmp_path):
    """``extods run --algorithm aladin``: real agent processes over UDP on loopback answer with the curvature and
    the run takes the simulator's rounds to the same objective (wait-all)."""
    import json
    import subprocess
    import sys

    text = IEEE34.read_text(encoding="utf-8").replace('feeder = "../feeders/', f'feeder = "{ROOT.as_posix()}/feeders/')
    config = tmp_path / "ieee34.toml"
    config.write_text(text.replace("port = 47800", "port = 0"), encoding="utf-8")
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "extods.cli.main", "run", "--config", str(config), "--algorithm", "aladin",
           "--policy", "wait-all", "--out", str(out), "--quiet", "--no-plots"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    live = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    sim, _ = wait_all  # the same case (only the port differs)
    assert live["algorithm"] == sim["algorithm"] == "aladin" and live["converged"] and sim["converged"]
    assert live["iterations"] == sim["iterations"]
    assert live["objective"] == pytest.approx(sim["objective"], rel=1e-6)


@pytest.mark.parametrize("stall_rule", [True, False])
def test_a_full_step_that_does_not_lower_the_residual_damps_the_next(stall_rule):
    """Two areas answering the same every round (a cycle seen from the coordinator): after the first full step
    whose primal residual did not fall by 10 %, the next step is damped, with ``damp_on_stall`` only."""
    from extods.aladin.coupled import AladinMethod

    state = AladinState.start({1: np.array([0]), 2: np.array([0])}, 50.0, np.ones(1),
                              AladinMethod(damp_on_stall=stall_rule))
    answers = {1: SimpleNamespace(gamma=np.array([1.0]), gradient=np.array([0.5]), curvature=np.array([0.01]),
                                  active_set=7),
               2: SimpleNamespace(gamma=np.array([1.2]), gradient=np.array([-0.5]), curvature=np.array([0.01]),
                                  active_set=9)}
    kinds = []
    for _ in range(4):
        for area, msg in answers.items():
            state.accept_update(area, msg)
        before = state.damped_steps
        state.step(fresh=True)
        kinds.append("damped" if state.damped_steps > before else "full")
    # round 1: new active sets (damped); round 2 full, its residual equal to round 1's: round 3 damped under the
    # rule (a damped step never counts as a stall: round 4 full again)
    assert kinds == (["damped", "full", "damped", "full"] if stall_rule else ["damped", "full", "full", "full"])
