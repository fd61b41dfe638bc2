"""The ADMM methods: physical stopping rule, residual balancing, over-relaxation, Anderson; the guarded policy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from extods.admm.acceleration import Anderson, AndersonSettings
from extods.admm.consensus import ADMMMethod, ConsensusState
from extods.admm.penalty import BalancingSettings, ResidualBalancing, entry_rho
from extods.admm.stopping import Quantities, QuantityResidual, Tolerances, quantity_residuals
from extods.case.config import load_config
from extods.case.prepared import prepare_case
from extods.policy import DelaySample, make_policy
from extods.sim.runner import Simulation
from extods.wire.body import MsgType, decode_body, encode_body
from extods.wire.messages import Broadcast

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "configs" / "ieee123_5area.toml"

# two areas sharing one w entry (0) and one P entry (1)
INDEX = {1: np.array([0, 1]), 2: np.array([0, 1])}


def test_physical_residuals_do_not_depend_on_the_power_base():
    """The same physical state written in two power bases gives the same norms, tolerances and verdict."""
    tol = Tolerances(eps_abs_w=1e-4, eps_abs_kw=0.5, eps_rel=1e-3)
    out = {}
    for s_base_kw in (1000.0, 10000.0):
        q = Quantities.from_names(["w", "P"], s_base_kw)
        pu = np.array([1.0, 1.0 / s_base_kw])  # P entries: kW -> pu of this base
        lam_pu = np.array([1.0, s_base_kw])  # a dual per pu scales the other way
        rho = np.array([50.0, 50.0 * (s_base_kw / 1000.0) ** 2])  # entry_rho's scaling
        gammas = {1: np.array([1.01, 300.0]) * pu, 2: np.array([1.0102, 300.4]) * pu}
        lams = {1: np.array([0.01, 1e-4]) * lam_pu, 2: np.array([-0.01, -1e-4]) * lam_pu}
        tau = np.array([1.0101, 300.2]) * pu
        tau_prev = np.array([1.0100, 300.1]) * pu
        out[s_base_kw] = quantity_residuals(gammas=gammas, lams=lams, rhos={1: rho, 2: rho}, index=INDEX,
                                            tau=tau, tau_prev=tau_prev, quantities=q, tol=tol)
    a, b = out[1000.0], out[10000.0]
    for name in ("w", "P"):
        for field in ("primal", "dual", "eps_primal", "eps_dual", "rel_primal", "rel_dual"):
            assert getattr(a[name], field) == pytest.approx(getattr(b[name], field), rel=1e-9), (name, field)
    # P is off by 0.2 kW per area against tau: primal sqrt(2) * 0.2; eps = sqrt(2) * 0.5 + 1e-3 * ||300.x||
    assert a["P"].primal == pytest.approx(np.hypot(0.2, 0.2))
    assert a["P"].ok and a["w"].primal == pytest.approx(np.hypot(1e-4, 1e-4))


def test_entry_rho_is_the_same_penalty_in_every_base():
    for s_base_mva in (1.0, 5.0, 10.0, 20.0):
        q = Quantities.from_names(["w", "P", "Q"], 1000.0 * s_base_mva)
        rho = entry_rho(q, rho_w=50.0, rho_pq_mw=0.5)
        assert rho[0] == 50.0 and rho[1] == rho[2] == pytest.approx(0.5 * s_base_mva**2)


def test_physical_stopping_iterations_do_not_depend_on_the_power_base():
    """The default case at 1, 5 and 20 MVA with the robust method: the same iteration count within 1.5x."""
    counts = []
    for s_base in (1.0, 5.0, 20.0):
        cfg = load_config(DEFAULT)
        cfg.opf.s_base_mva = s_base
        cfg.admm = cfg.admm.model_copy(update={"method": "adaptive-accelerated", "stopping": "physical", "rho": None})
        summary = Simulation(prepare_case(cfg), make_policy("wait-all"), seed=1, tcc_s=0.001).run(None)
        assert summary["converged"] and abs(summary["objective_gap_rel"]) < 1e-3
        counts.append(summary["iterations"])
    assert max(counts) <= 1.5 * min(counts), counts


def _two_area(method: ADMMMethod, rho: float = 2.0) -> ConsensusState:
    return ConsensusState.start({1: np.array([0]), 2: np.array([0])}, rho, np.array([0.0]), method)


def test_over_relaxed_step_against_hand_computation():
    """alpha = 1.5, rho = 2, tau = 0, gammas 1 and 3: gamma_hat = 1.5 and 4.5, tau = 3, lambda = -3, +3."""
    state = _two_area(ADMMMethod(alpha=1.5))
    state.accept(1, np.array([1.0]))
    state.accept(2, np.array([3.0]))
    res = state.step()
    assert state.tau[0] == pytest.approx(3.0)
    assert state.lams[1][0] == pytest.approx(2.0 * (1.5 - 3.0))
    assert state.lams[2][0] == pytest.approx(2.0 * (4.5 - 3.0))
    assert res.primal == pytest.approx(2.0)  # |gamma - tau| with the unrelaxed gamma: |1 - 3|
    assert res.dual == pytest.approx(3.0)


def test_weighted_global_update_with_per_entry_rho():
    q = Quantities.from_names(["w"], 1000.0)
    state = ConsensusState.start({1: np.array([0]), 2: np.array([0])}, 1.0, np.array([0.0]),
                                 ADMMMethod(quantities=q, rho=np.array([4.0])))
    assert state.rho_entry.tolist() == [4.0] and not state.fixed_rho
    state.accept(1, np.array([1.0]))
    state.accept(2, np.array([2.0]))
    state.step()
    assert state.tau[0] == pytest.approx(1.5)  # (4*1 + 0 + 4*2 + 0) / 8
    assert state.broadcast_rho(1).tolist() == [4.0]


def _qres(rel_primal: float, rel_dual: float) -> QuantityResidual:
    return QuantityResidual(primal=1.0, dual=1.0, eps_primal=1e-6, eps_dual=1e-6, rel_primal=rel_primal,
                            rel_dual=rel_dual)


def test_residual_balancing_against_hand_computed_steps():
    q = Quantities.from_names(["w", "P"], 1000.0)
    rb = ResidualBalancing(q, np.array([2.0, 2.0]), BalancingSettings(mu=10, t=2, interval=3, after_iteration=0))
    rho = np.array([2.0, 2.0])
    # primal 20x the dual on w: w's rho doubles; P balanced: unchanged
    mult = rb.factors(0, {"w": _qres(1.0, 0.05), "P": _qres(1.0, 1.0)}, rho, fresh=True)
    assert mult.tolist() == [2.0, 1.0]
    rho = rho * mult
    # within the interval: no change even though the residuals ask for one
    assert rb.factors(2, {"w": _qres(1.0, 0.05)}, rho, fresh=True) is None
    # an iteration with a reused gamma: no verdict
    assert rb.factors(3, {"w": _qres(0.05, 1.0)}, rho, fresh=False) is None
    # dual 20x the primal on P: P's rho halves
    mult = rb.factors(3, {"w": _qres(1.0, 1.0), "P": _qres(0.05, 1.0)}, rho, fresh=True)
    assert mult.tolist() == [1.0, 0.5]


def test_adaptive_step_keeps_the_unscaled_dual_and_broadcasts_the_new_rho():
    q = Quantities.from_names(["w"], 1000.0)
    method = ADMMMethod(quantities=q, rho=np.array([2.0]), stopping="physical",
                        balancing=BalancingSettings(mu=10, t=2, interval=1, after_iteration=0, near_tolerance=0))
    state = _two_area(method)
    state.accept(1, np.array([1.0]))
    state.accept(2, np.array([3.0]))
    state.step()  # tau = 2, lambdas -2 and +2; primal ||(-1, 1)|| / ||(1, 3)||, dual ||2*(2, 2)|| / ||(-2, 2)||
    assert state.tau[0] == pytest.approx(2.0)
    assert [state.lams[1][0], state.lams[2][0]] == pytest.approx([-2.0, 2.0])
    # rel primal = sqrt(2)/sqrt(10) = 0.447, rel dual = sqrt(32)/sqrt(8) = 2: no 10x imbalance, rho stays
    assert state.rho_entry.tolist() == [2.0]
    state.accept(1, np.array([2.0]))
    state.accept(2, np.array([2.0]))
    state.step()  # primal 0, dual 0 (tau stays 2): both zero, no ratio above mu: unchanged
    assert state.rho_entry.tolist() == [2.0]
    state.accept(1, np.array([10.0]))
    state.accept(2, np.array([-6.0]))
    lam_before = {a: state.lams[a].copy() for a in (1, 2)}
    state.step()  # tau = (2*10 - 2 + 2*(-6) + 2) / 4 = 2; primal ||(8, -8)|| / 10 = 1.13, dual 0: rho doubles
    assert state.tau[0] == pytest.approx(2.0)
    assert state.lams[1][0] == pytest.approx(lam_before[1][0] + 2.0 * 8.0)  # the old rho made this dual step
    assert state.rho_entry.tolist() == [4.0]
    assert state.broadcast_rho(2).tolist() == [4.0]


def test_anderson_against_a_hand_computed_step():
    """On the affine map g(x) = 0.5 x + 1 (fixed point 2) type-II Anderson with memory 1 is the secant step:
    from x0 = 0, x1 = g(x0) = 1, it lands on 2 exactly."""
    aa = Anderson(AndersonSettings(memory=1, regularization=0.0, stale="clear"))
    g = lambda x: 0.5 * x + 1.0  # noqa: E731
    x0 = np.array([0.0])
    x1 = aa.step(x0, g(x0))
    assert x1.tolist() == [1.0]  # one sample: the plain step
    x2 = aa.step(x1, g(x1))
    assert x2[0] == pytest.approx(2.0)
    x3 = aa.step(x2, g(x2))  # residual 0 < residual at x1: accepted
    assert aa.accepted == 1 and x3[0] == pytest.approx(2.0)


def test_anderson_rejects_a_step_whose_residual_grew_and_clears_on_stale():
    aa = Anderson(AndersonSettings(memory=2, regularization=0.0, stale="clear"))
    x0, g0 = np.array([0.0]), np.array([1.0])
    aa.step(x0, g0)
    cand = aa.step(np.array([1.0]), np.array([1.5]))  # secant on f: -> 2
    assert cand[0] == pytest.approx(2.0)
    # the areas answer the candidate with a larger residual (the map is not what the memory said): rejected,
    # the plain step from the previous point (1.5) is broadcast instead and the memory is gone
    back = aa.step(cand, np.array([5.0]))
    assert aa.rejected == 1 and back[0] == pytest.approx(1.5)
    aa.step(back, np.array([1.7]))
    nxt = aa.step(np.array([1.7]), np.array([1.8]), fresh=False)  # a reused gamma: plain step, memory cleared
    assert nxt[0] == pytest.approx(1.8) and aa.cleared == 1


def test_broadcast_rho_round_trip_and_absent_rho_keeps_the_old_body():
    b = Broadcast(iteration=3, tau=[1.0, 2.0], lam=[0.0, 0.5], t1=1.0, rho=[50.0, 2.0])
    body = encode_body(b)
    assert len(body) == 4
    assert decode_body(MsgType.BROADCAST, body, iteration=3) == b
    plain = Broadcast(iteration=3, tau=[1.0, 2.0], lam=[0.0, 0.5], t1=1.0)
    assert len(encode_body(plain)) == 3
    bad = [*encode_body(plain), np.array([1.0]).tobytes()]
    with pytest.raises(ValueError):
        decode_body(MsgType.BROADCAST, bad, iteration=3)


# -- the guarded dynamic policy in the lock-out regime, on a fake clock ------------------------------------
def _drive(policy, iterations: int = 60) -> dict[int, float]:
    """A fake coordinator: 1 ms links, area 3's Tlo 0.12 s (others less); an update is on time iff D <= Thr."""
    rng = np.random.default_rng(0)
    t_lo_mean = {1: 0.06, 2: 0.09, 3: 0.12}
    on_time = dict.fromkeys(t_lo_mean, 0)
    for k in range(iterations):
        thr = policy.threshold_s(k)
        for area, mean in t_lo_mean.items():
            rtt = 0.001
            t_lo = mean + 0.002 * rng.standard_normal()
            d = rtt + t_lo
            ok = d <= thr
            on_time[area] += ok
            policy.observe(DelaySample(area, k, rtt, t_lo, d, 0.0005, 0.0005, ok))
        policy.iteration_ended(k)
    return {a: 100.0 * n / iterations for a, n in on_time.items()}


def test_paper_dynamic_locks_the_slowest_area_out_and_the_guarded_one_does_not():
    lu_paper = _drive(make_policy("dynamic"))
    lu_guarded = _drive(make_policy("dynamic-guarded"))
    assert lu_paper[3] < 30.0  # Thr = 1.27 * 1 ms + 0.92 * ~0.123 s sits below area 3's own D
    assert lu_guarded[3] > 85.0 and min(lu_guarded.values()) > 85.0


def test_guarded_policy_recovers_an_area_whose_updates_are_all_lost():
    policy = make_policy("dynamic-guarded", thr0_s=0.1, batch=5)
    for k in range(5):
        policy.threshold_s(k)
        policy.observe(DelaySample(1, k, 0.001, 0.05, 0.051, None, None, True))
        policy.observe_lost(2, k)
        policy.iteration_ended(k)
    # the paper's value from area 1 would be ~0.048 s, its floor ~0.058 s; area 2 sent nothing: back off
    assert policy.threshold_s(5) > 0.058


def test_guarded_policy_converges_in_the_lockout_regime_in_simulation():
    """configs/impairments/lockout.toml (1 ms links, Tlo about 0.12 s): the guarded policy keeps every area in."""
    from extods.impairment import load_impairment

    case = prepare_case(load_config(DEFAULT))
    imp = load_impairment(ROOT / "configs" / "impairments" / "lockout.toml")
    summary = Simulation(case, make_policy("dynamic-guarded"), imp, seed=3, tcc_s=0.001).run(None)
    assert summary["converged"]
    assert min(a["lu_percent"] for a in summary["areas"]) > 80.0


def test_live_run_with_the_robust_defaults_matches_the_simulator(tmp_path):
    """Real agent processes over UDP take the per-entry rho from the broadcasts: same iterates as in simulation."""
    import json
    import subprocess
    import sys

    text = (ROOT / "configs" / "ieee123_5area_robust.toml").read_text(encoding="utf-8")
    feeder = (ROOT / "feeders" / "ieee123.json").as_posix()
    text = text.replace('feeder = "../feeders/ieee123.json"', f'feeder = "{feeder}"')
    text = text.replace("port = 47800", "port = 0")
    config = tmp_path / "robust.toml"
    config.write_text(text, encoding="utf-8")
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "extods.cli.main", "run", "--config", str(config), "--policy", "wait-all",
           "--out", str(out), "--quiet", "--no-plots"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    live = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    sim = Simulation(prepare_case(load_config(config)), make_policy("wait-all")).run(None)
    assert live["converged"] and sim["converged"]
    assert live["admm"]["method"] == "adaptive-accelerated" and live["admm"]["rho_changes"] >= 1
    assert live["iterations"] == sim["iterations"]
    assert live["objective"] == pytest.approx(sim["objective"], rel=1e-6)
    assert live["setpoint_gap_rating_rel"] < 0.01


def test_per_area_balancing_against_hand_computed_steps():
    """Three areas share one w entry, rho 2, mu 2, t 2, tau0 = 0.

    Step 1, gammas 1, 1, 10: tau = 4, lambda = 2 (gamma - tau) = -6, -6, 12; areas 1 and 2: r_rel 3 / 4 = 0.75,
    s_rel 8 / 6 = 1.33; area 3: r_rel 6 / 10 = 0.6, s_rel 8 / 12 = 0.67: within 2x, no change.
    Step 2, gammas 4, 4.1, 4.5: tau = mean(gamma + lambda / 2) = (1 + 1.1 + 10.5) / 3 = 4.2, s = 2 x 0.2 = 0.4;
    area 1: r_rel 0.2 / 4.2 = 0.048, lambda -6.4, s_rel 0.0625: balanced;
    area 2: r_rel 0.1 / 4.2 = 0.024, lambda -6.2, s_rel 0.065 > 2 r_rel: rho halves;
    area 3: r_rel 0.3 / 4.5 = 0.067, lambda 12.6, s_rel 0.032 < r_rel / 2: rho doubles."""
    q = Quantities.from_names(["w"], 1000.0)
    method = ADMMMethod(quantities=q, rho=np.array([2.0]), stopping="physical",
                        balancing=BalancingSettings(mu=2, t=2, interval=1, after_iteration=0, near_tolerance=0,
                                                    scope="area"))
    index = {1: np.array([0]), 2: np.array([0]), 3: np.array([0])}
    state = ConsensusState.start(index, 2.0, np.array([0.0]), method)
    for a, g in zip((1, 2, 3), (1.0, 1.0, 10.0), strict=True):
        state.accept(a, np.array([g]))
    state.step()
    assert state.tau[0] == pytest.approx(4.0)
    assert [state.area_rho(a)[0] for a in (1, 2, 3)] == [2.0, 2.0, 2.0]
    for a, g in zip((1, 2, 3), (4.0, 4.1, 4.5), strict=True):
        state.accept(a, np.array([g]))
    state.step()
    assert state.tau[0] == pytest.approx(4.2)
    assert [state.lams[a][0] for a in (1, 2, 3)] == pytest.approx([-6.4, -6.2, 12.6])
    assert [state.area_rho(a)[0] for a in (1, 2, 3)] == [2.0, 1.0, 4.0]
    assert state.broadcast_rho(3).tolist() == [4.0] and state.rho_changes == 1


def test_nesterov_against_hand_computed_steps():
    """g(x) = 0.5 x + 1: x0 = 0 -> y0 = 1 (no momentum yet, a1 = 1.618); x1 = 1 -> y1 = 1.5, a2 = 2.1935,
    x2 = 1.5 + (1.618 - 1) / 2.1935 (1.5 - 1) = 1.6409; a residual that does not drop restarts."""
    from extods.admm.acceleration import Nesterov

    nv = Nesterov()
    g = lambda x: 0.5 * x + 1.0  # noqa: E731
    x1 = nv.step(np.array([0.0]), g(np.array([0.0])))
    assert x1[0] == pytest.approx(1.0)
    x2 = nv.step(x1, g(x1))
    a1 = (1 + np.sqrt(5)) / 2
    a2 = (1 + np.sqrt(1 + 4 * a1 * a1)) / 2
    assert x2[0] == pytest.approx(1.5 + (a1 - 1) / a2 * 0.5)
    back = nv.step(x2, np.array([9.0]))  # residual 7.4 > 0.5: restart, the plain step
    assert back[0] == 9.0 and nv.restarts == 1


def test_area_rho_change_is_a_data_update_equal_to_a_rebuilt_problem():
    from extods.area.payload import build_problem, parse_payload

    case = prepare_case(load_config(ROOT / "configs" / "ieee123_5area_robust.toml"))
    cfg = parse_payload(case.payloads[1])
    problem = build_problem(cfg)
    tau = case.tau0[case.index[1]]
    lam = np.linspace(-0.01, 0.01, len(tau))
    rho = np.where(np.arange(len(tau)) % 2 == 0, 5.0, 80.0)
    assert problem.solve(tau, lam, np.full(len(tau), cfg.payload.rho)).ok and problem.rho_updates == 0
    updated = problem.solve(tau, lam, rho)
    assert updated.ok and problem.rho_updates == 1
    # the reference: the same QP (now with this rho) handed to a new Clarabel solver, factorised from scratch
    import clarabel

    from extods.model.area import clarabel_data, clarabel_settings

    qp = problem.admm_qp(tau, lam)
    p_mat, a_mat, b_vec, cones = clarabel_data(qp)
    x = np.asarray(clarabel.DefaultSolver(p_mat, qp.q, a_mat, b_vec, cones, clarabel_settings()).solve().x)
    # (within the solver's accuracy: weakly determined tie flows move by up to ~1e-4 between solves)
    assert np.max(np.abs(updated.gamma - x[problem.shared_index])) < 1e-4
    assert updated.objective == pytest.approx(problem.base_qp.objective(x), rel=1e-5)
    negative = np.where(np.arange(len(tau)) % 2 == 0, 1.0, -1.0)
    assert problem.solve(tau, lam, negative).status == "BadInput"  # a non-positive rho is refused



def _random_consensus(n_areas: int, method_kw: dict, seed: int = 0) -> ConsensusState:
    """A consensus problem of ``n_areas`` areas in a chain: neighbours share 3 to 8 entries of mixed kinds."""
    rng = np.random.default_rng(seed)
    index: dict[int, list[int]] = {a: [] for a in range(1, n_areas + 1)}
    n = 0
    for a in range(1, n_areas):
        m = int(rng.integers(3, 9))
        index[a] += range(n, n + m)
        index[a + 1] += range(n, n + m)
        n += m
    kinds = rng.integers(0, 3, n)
    q = Quantities(kinds, 10_000.0)
    tau0 = np.where(kinds == 0, 1.0, 0.1) + 0.01 * rng.standard_normal(n)
    method = ADMMMethod(quantities=q, **method_kw)
    return ConsensusState.start({a: np.array(i) for a, i in index.items()}, 50.0, tau0, method)


def _reference_step(state: ConsensusState) -> tuple[np.ndarray, dict[int, np.ndarray], float, float, dict]:
    """One step of the per-area arithmetic (the module's reference functions), without acceleration."""
    from extods.admm.consensus import dual_update, global_update, residuals, weighted_global_update

    m, idx, prev = state.method, state.index, state.tau
    rhos = {a: state.area_rho(a) for a in idx}
    hats = {a: m.alpha * state.gammas[a] + (1.0 - m.alpha) * prev[i] for a, i in idx.items()} \
        if m.alpha != 1.0 else state.gammas
    if state.fixed_rho:
        tau = global_update(hats, state.lams, idx, len(prev), state.rho0)
        lams = {a: dual_update(state.lams[a], hats[a], tau[i], state.rho0) for a, i in idx.items()}
    else:
        tau = weighted_global_update(hats, state.lams, idx, len(prev), rhos)
        lams = {a: dual_update(state.lams[a], hats[a], tau[i], rhos[a]) for a, i in idx.items()}
    res = residuals(state.gammas, idx, tau, prev)
    byq = quantity_residuals(gammas=state.gammas, lams=lams, rhos=rhos, index=idx, tau=tau, tau_prev=prev,
                             quantities=m.quantities, tol=m.tolerances)
    return tau, lams, res.primal, res.dual, byq


@pytest.mark.parametrize("method_kw", [
    {},  # one rho: the paper's arithmetic, bit for bit
    {"rho": None, "alpha": 1.6, "stopping": "physical"},
    {"balancing": BalancingSettings(scope="area", interval=1, after_iteration=0, near_tolerance=0)},
])
def test_stacked_consensus_step_equals_the_per_area_arithmetic(method_kw):
    """The vectorised step gives what the per-area reference functions give, at 40 areas and for 6 steps."""
    kw = dict(method_kw)
    if "rho" in kw:
        kw["rho"] = None
    state = _random_consensus(40, kw)
    if method_kw.get("rho", 0) is None:  # a per-entry rho, as the method would set it
        state.rho_entry = 20.0 + 60.0 * np.random.default_rng(1).random(len(state.tau))
        state.fixed_rho = False
    rng = np.random.default_rng(2)
    for _ in range(6):
        for a, i in state.index.items():
            state.accept(a, state.tau[i] + 1e-3 * rng.standard_normal(len(i)))
        tau, lams, primal, dual, byq = _reference_step(state)
        res = state.step()
        if not method_kw:
            np.testing.assert_array_equal(state.tau, tau)
            for a in state.index:
                np.testing.assert_array_equal(state.lams[a], lams[a])
        else:
            np.testing.assert_allclose(state.tau, tau, rtol=1e-13, atol=1e-15)
            for a in state.index:
                np.testing.assert_allclose(state.lams[a], lams[a], rtol=1e-12, atol=1e-12)
        assert (res.primal, res.dual) == pytest.approx((primal, dual), rel=1e-12)
        assert state.by_quantity.keys() == byq.keys()
        for name, q in byq.items():
            assert state.by_quantity[name].primal == pytest.approx(q.primal, rel=1e-12)
            assert state.by_quantity[name].eps_dual == pytest.approx(q.eps_dual, rel=1e-12)
        state.lams = lams  # the same starting point for the next comparison
        state.tau = tau


def _lines_per_step(n_areas: int) -> float:
    """Python lines executed in extods.admm per consensus step (robust method), over 5 steps."""
    import sys

    state = _random_consensus(n_areas, {"rho": None, "stopping": "physical", "balancing": BalancingSettings(),
                                        "anderson": AndersonSettings()})
    state.rho_entry = np.full(len(state.tau), 50.0)
    count = 0

    def tracer(frame, event, arg):
        nonlocal count
        if "extods/admm" not in frame.f_code.co_filename.replace("\\", "/"):
            return None
        if event == "line":
            count += 1
        return tracer

    rng = np.random.default_rng(0)
    state.step()  # the stacking layout is built once, on the first step
    for _ in range(5):
        for a, i in state.index.items():
            state.accept(a, state.tau[i] + 1e-3 * rng.standard_normal(len(i)))
        sys.settrace(tracer)
        try:
            state.step()
        finally:
            sys.settrace(None)
    return count / 5


def test_consensus_step_work_per_area_is_a_few_lines():
    """Work count, not time: the coordinator's consensus step is a fixed set of vector operations; each area
    adds only the gathering of its arrays (a handful of interpreted lines), not per-area arithmetic."""
    small, large = _lines_per_step(5), _lines_per_step(50)
    per_area = (large - small) / 45
    assert per_area <= 6, (small, large, per_area)


@pytest.mark.parametrize("method", ["plain", "adaptive", "accelerated", "adaptive-accelerated"])
def test_an_admm_preset_is_its_two_settings(method):
    """``[admm] method`` names a preset of balancing and acceleration; setting the two on their own builds the
    same coordinator method, named by the preset in effect; ``--admm`` puts a preset back in charge."""
    from extods.admm.stopping import Quantities
    from extods.case.config import ADMM_PRESETS, ADMMSection, CaseConfig, with_admm_method
    from extods.case.prepared import admm_method

    q = Quantities.from_names(["w", "P", "Q"], 10_000.0)
    balancing, accelerated = ADMM_PRESETS[method]
    by_preset = admm_method(ADMMSection(method=method), q)
    by_settings = admm_method(ADMMSection(method="plain", balancing=balancing, accelerated=accelerated), q)
    assert (by_preset.balancing is not None, by_preset.anderson is not None) == (balancing, accelerated)
    assert by_settings.name == by_preset.name == method
    assert (by_settings.balancing, by_settings.anderson, by_settings.nesterov) == (
        by_preset.balancing, by_preset.anderson, by_preset.nesterov)
    cfg = CaseConfig(name="x", feeder="x.json", admm=ADMMSection(method="plain", balancing=not balancing))
    assert with_admm_method(cfg, method).admm.method_name == method
