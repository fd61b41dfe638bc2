"""The OPF's objectives (issue 20 items 1 and 2): each objective's area QPs against the centralized OPF on a
3-area case, the soft band where the hard band has no feasible point, and the objective's terms on the wire."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from extods.area.payload import build_problem, parse_payload
from extods.case.config import ConfigError, load_config, with_objective
from extods.case.prepared import prepare_case
from extods.model.objective import Objective, ObjectiveWeights, term_values
from extods.policy import make_policy
from extods.sim.runner import Simulation

ROOT = Path(__file__).resolve().parents[1]
IEEE13 = ROOT / "feeders" / "ieee13.json"
#: IEEE 13 at 0.3 x its load with 3.1 MW of PV: the units push the feeder to its v_max at noon
PV_UNITS = (("pv1", "675", ["a", "b", "c"], 900.0), ("pv2", "634", ["a", "b", "c"], 400.0),
            ("pv3", "611", ["c"], 300.0), ("pv4", "680", ["a", "b", "c"], 1500.0))
#: a band objective is linear near its optimum: its gap follows the consensus error to first order, so
#: the physical rule's tolerances are tighter than the defaults (docs/model.md, "Objectives")
TIGHT = "[admm]\neps_rel = 1e-7\neps_abs_kw = 0.001\n"


def _config(tmp_path: Path, *, v_max: float = 1.06, pv: bool = True, extra: str = "") -> Path:
    units = "".join(f'[[pv]]\nname = "{n}"\nbus = "{b}"\nphases = {json.dumps(ph)}\nkva = {k}\nkw_available = {k}\n'
                    for n, b, ph, k in PV_UNITS) if pv else ""
    path = tmp_path / f"ieee13_{v_max:g}.toml"
    path.write_text(f'name = "ieee13"\nfeeder = "{IEEE13}"\nload_scale = {0.3 if pv else 1.0}\n[opf]\n'
                    f'v_max_pu = {v_max}\n[partition]\nareas = 3\n{extra}{units}', encoding="utf-8")
    return path


def _curtailed_kw(case, setpoints) -> float:
    return sum(pv.kw_available for pv in case.feeder.pvs) - sum(row[3] for row in setpoints)


@pytest.mark.parametrize("objective", ["voltage", "band", "weighted"])
def test_each_objectives_area_qps_reach_the_centralized_optimum_on_3_areas(objective, tmp_path):
    """The agents' QPs come from the payloads (the agent's own rebuild must match the QP on the wire, else the
    configuration is refused) and ADMM over them reaches the centralized OPF of the same objective."""
    cfg = with_objective(load_config(_config(tmp_path, extra="" if objective == "voltage" else TIGHT)), objective)
    case = prepare_case(cfg)
    for payload in case.payloads.values():
        config = parse_payload(payload)
        assert config.objective == case.objective
        problem = build_problem(config)
        extra = [v for v in config.payload.qp.variables if v.split("/")[0] not in ("w", "P", "Q", "p_pv", "q_pv")]
        assert len(extra) == (0 if objective == "voltage" else 3 * problem.model.n_pv)
    summary = Simulation(case, make_policy("wait-all")).run()
    assert summary["status"] == "converged"
    assert abs(summary["objective_gap_rel"]) <= 1e-4
    central = case.centralized
    assert central.ok
    if objective == "band":  # curtailment first: a small fraction of what the paper's objective throws away
        paper = prepare_case(with_objective(cfg, "voltage")).centralized
        assert _curtailed_kw(case, central.setpoints) < 0.1 * _curtailed_kw(case, paper.setpoints)
        assert max(central.voltages_pu.values()) <= 1.06 + 1e-6


def test_the_terms_add_up_to_the_qp_objective_at_its_optimum(tmp_path):
    """What the coordinator recomputes at the setpoints (term_values) is the QP's value at its optimum."""
    from extods.model.centralized import cvxpy_problem, solve_clarabel
    from extods.model.lindist import build_model
    from extods.model.qp import opf_qp

    cfg = load_config(_config(tmp_path))
    feeder = cfg.load_case_feeder()
    model = build_model(feeder)
    objective = Objective("weighted", "soft", ObjectiveWeights(voltage=2.0, reactive=0.05, losses=0.5))
    qp = opf_qp(model, cfg.opf.limits, objective)
    problem, x = cvxpy_problem(qp)
    status, xv, _ = solve_clarabel(problem, x)
    assert status == "optimal"
    terms = term_values(model, xv[: model.n_vars], objective, 0.95, 1.06)
    assert terms.total == pytest.approx(qp.objective(xv), rel=1e-5)  # the solver's gap
    assert terms.pv.sum() > 0 and terms.losses.sum() > 0 and terms.voltage.sum() > 0


def test_the_soft_band_dispatches_where_the_hard_band_is_infeasible_and_reports_what_it_could_not_remove(tmp_path):
    """IEEE 13 at v_max 1.05: its regulator bus rg60 sits at 1.056 pu out of every unit's reach. Hard: no
    feasible point; soft: the period converges to the centralized OPF and periods.csv's band_violation_pu is
    rg60's 0.0062 pu over the band."""
    from dataclasses import replace

    from extods.operation.loop import DaySettings, OperationDay
    from extods.results.operation import read_periods_csv
    from extods.runtime.sim_day import run_sim_day

    (tmp_path / "day.csv").write_text("time,loads,pvs\n2024-06-21T12:00:00,1.0,1.0\n", encoding="utf-8")
    extra = ('[operation]\nperiod = "15min"\nstart = 2024-06-21T12:00:00\nperiods = 1\n'
             '[operation.profiles]\nprecedence = ["csv"]\ncsv = "day.csv"\n')
    config = _config(tmp_path, v_max=1.05, pv=False, extra=extra)
    assert prepare_case(load_config(config)).centralized.status == "infeasible"
    case = prepare_case(with_objective(load_config(config), band="soft"))  # what --band soft does
    settings = replace(DaySettings.from_section(case.config.operation), baselines=False)
    out = tmp_path / "soft"
    run_sim_day(case, make_policy("wait-all"), OperationDay(case, settings, ac=False), out_dir=out, plots=False)
    [row] = read_periods_csv(out / "periods.csv")
    assert row["status"] == "converged"
    assert float(row["objective"]) == pytest.approx(float(row["centralized_objective"]), rel=1e-4)
    assert float(row["band_violation_pu"]) == pytest.approx(1.0562 - 1.05, abs=5e-4)


def test_a_periods_pv_availability_reaches_the_curtailment_rows(tmp_path):
    """Curtailment c = p_avail - p is a row whose right-hand side is the availability: a period with less sun
    changes exactly those entries of b_eq (and p's upper bounds), the matrix stays the configuration's."""
    from extods.operation.area_data import PeriodDataBuilder

    case = prepare_case(with_objective(load_config(_config(tmp_path)), "band"))
    builder = PeriodDataBuilder(case.feeder, case.specs, case.payloads, case.limits, case.objective)
    dim = case.feeder.model_copy(update={"pvs": [pv.model_copy(update={"kw_available": 0.4 * pv.kw_available})
                                                 for pv in case.feeder.pvs]})
    data = builder.period_data(0, 0.0, 900.0, dim, losses=case.losses)
    for a, d in data.items():
        qp = parse_payload(case.payloads[a]).payload.qp
        rows = [i for i, name in enumerate(qp.variables) if name.startswith("curtail/")]
        if not rows:
            continue
        curtail_rows = np.arange(qp.a_eq.shape[0] - 2 * len(rows), qp.a_eq.shape[0] - len(rows))  # then the q rows
        changed = {int(i): v for i, v in zip(d.b_index, d.b_value, strict=True)}
        for r in curtail_rows:
            assert changed[int(r)] == pytest.approx(0.4 * qp.b_eq[r])


def test_a_soft_band_keeps_a_feasible_band_exactly(tmp_path):
    """Where the hard band has a feasible point the exact penalty changes nothing: the same dispatch."""
    hard = prepare_case(with_objective(load_config(_config(tmp_path)), "band")).centralized
    soft = prepare_case(with_objective(load_config(_config(tmp_path)), "band", "soft")).centralized
    assert soft.objective == pytest.approx(hard.objective, rel=1e-5)
    p_hard = np.array([r[3] for r in hard.setpoints])
    p_soft = np.array([r[3] for r in soft.setpoints])
    assert np.max(np.abs(p_hard - p_soft)) < 0.5  # kW


def test_a_band_margin_keeps_the_qps_voltages_inside_the_band_by_it(tmp_path):
    cfg = load_config(_config(tmp_path))
    cfg.opf = cfg.opf.model_copy(update={"objective": "band", "band_margin_pu": 0.002})
    case = prepare_case(cfg)
    assert case.objective.margin_pu == 0.002 and parse_payload(case.payloads[1]).objective == case.objective
    central = case.centralized
    assert central.ok and max(central.voltages_pu.values()) <= 1.058 + 1e-6
    plain = prepare_case(with_objective(load_config(_config(tmp_path)), "band")).centralized
    assert max(plain.voltages_pu.values()) > 1.059  # without it the band's edge is where curtailment stops


def test_objective_flags_and_keys_are_checked(tmp_path):
    from extods.cli.main import main

    bad = tmp_path / "bad.toml"
    bad.write_text(f'name = "x"\nfeeder = "{IEEE13}"\n[opf]\nobjective = "cheap"\n', encoding="utf-8")
    with pytest.raises(ConfigError, match="objective"):
        load_config(bad)
    neg = tmp_path / "neg.toml"
    neg.write_text(f'name = "x"\nfeeder = "{IEEE13}"\n[opf.weights]\ncurtailment = -1\n', encoding="utf-8")
    with pytest.raises(ConfigError, match="curtailment"):
        load_config(neg)
    with pytest.raises(SystemExit) as exc:
        main(["centralized", "--feeder", str(IEEE13), "--objective", "cheap", "--out", str(tmp_path / "c")])
    assert exc.value.code == 2
    with pytest.raises(ValueError, match="objective field"):
        Objective.from_wire({"band": "soft"})
    out = tmp_path / "soft"  # IEEE 13 at the default v_max 1.05: infeasible hard, dispatched soft
    assert main(["centralized", "--feeder", str(IEEE13), "--band", "soft", "--objective", "band",
                 "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "optimal" and summary["v_max_pu"] > 1.055
    assert summary["opf_objective"]["name"] == "band" and summary["opf_objective"]["band"] == "soft"
