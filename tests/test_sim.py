"""The virtual-time simulator on the default case: real solves, modelled network."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from extods.case.config import load_config
from extods.case.prepared import prepare_case
from extods.cli.main import main
from extods.feeder.model import save_feeder
from extods.impairment import Impairment, load_impairment
from extods.policy import make_policy
from extods.sim.runner import Simulation

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "configs" / "ieee123_5area.toml"
LTE = ROOT / "configs" / "impairments" / "paper-lte.toml"


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def case():
    return prepare_case(load_config(DEFAULT))


@pytest.fixture(scope="module")
def short_case():
    cfg = load_config(DEFAULT)
    cfg.admm.max_iter = 120
    return prepare_case(cfg)


def test_wait_all_ideal_converges_to_the_centralized_optimum(case, tmp_path):
    summary = Simulation(case, make_policy("wait-all")).run(tmp_path)
    assert summary["converged"] and summary["status"] == "converged"
    assert abs(summary["objective_gap_rel"]) < 1e-3  # within 0.1 %
    assert summary["max_primal_residual"] < 1e-4 and summary["max_dual_residual"] < 1e-4
    assert [a["lu_percent"] for a in summary["areas"]] == [100.0] * 5
    assert sum(a["buses"] for a in summary["areas"]) == 130
    # the result files, with their columns
    its = read_csv(tmp_path / "iterations.csv")
    assert len(its) == summary["iterations"]
    assert list(its[0]) == ["k", "threshold_s", "d_k_s", "t_cc_s", "t_k_s", "primal_residual", "dual_residual",
                            "objective"]
    ars = read_csv(tmp_path / "area_iterations.csv")
    assert len(ars) == 5 * summary["iterations"]
    assert {"k", "area", "dd_s", "du_s", "rtt_s", "t_lo_s", "d_s", "on_time"} <= set(ars[0])
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    for key in ("mode", "policy", "converged", "iterations", "total_time_s", "objective", "centralized_objective",
                "objective_gap_rel", "max_primal_residual", "max_dual_residual", "t_cc_mean_s", "areas"):
        assert key in on_disk
    for key in ("area", "buses", "pvs", "lu_percent", "rtt_mean_s", "t_lo_mean_s", "d_mean_s", "late", "lost"):
        assert key in on_disk["areas"][0]
    rows = (tmp_path / "setpoints.csv").read_text().splitlines()
    assert rows[0] == "pv,bus,phase,p_kw,q_kvar" and len(rows) == 1 + sum(len(p.phases) for p in case.feeder.pvs)


def test_wait_all_iterates_do_not_depend_on_timing(case, tmp_path):
    ideal = Simulation(case, make_policy("wait-all")).run()
    slow = Simulation(case, make_policy("wait-all"), load_impairment(LTE), seed=1).run(tmp_path)
    # the LTE model loses a few datagrams; a re-broadcast recovers each, so no window runs to the 30 s ceiling
    # (with this seed one burst of five lost datagrams costs 0.25 + 0.5 + 1 + 2 + 4 s of doubling back-off)
    assert max(float(r["d_k_s"]) for r in read_csv(tmp_path / "iterations.csv")) < 15.0
    assert slow["iterations"] == ideal["iterations"]
    assert slow["objective"] == pytest.approx(ideal["objective"], rel=1e-9)
    # in virtual time every iteration waits for area 5's modelled ~0.12 s solve plus its RTT
    assert slow["total_time_s"] > 0.15 * slow["iterations"]


def test_static_threshold_below_the_slowest_area_never_converges(short_case):
    s = Simulation(short_case, make_policy("static", threshold_s=0.10), load_impairment(LTE), seed=1).run()
    assert not s["converged"] and s["iterations"] == 120
    slowest = max(s["areas"], key=lambda a: a["d_mean_s"])
    assert slowest["lu_percent"] == 0.0
    # every iteration is accounted for: late (measured, though never used) or lost (overtaken while busy)
    assert slowest["late"] + slowest["lost"] == 120 and slowest["late"] > 60


def test_static_threshold_above_the_slowest_area_converges(short_case):
    s = Simulation(short_case, make_policy("static", threshold_s=0.30), load_impairment(LTE), seed=1).run()
    assert s["converged"] and abs(s["objective_gap_rel"]) < 2e-3
    assert s["total_time_s"] <= 0.30 * s["iterations"] + 0.1


def test_modelled_compute_makes_runs_deterministic(short_case):
    runs = [Simulation(short_case, make_policy("static", threshold_s=0.2), load_impairment(LTE), seed=7,
                       tcc_s=6e-4).run() for _ in range(2)]
    assert runs[0]["iterations"] == runs[1]["iterations"]
    assert runs[0]["total_time_s"] == runs[1]["total_time_s"]
    other = Simulation(short_case, make_policy("static", threshold_s=0.2), load_impairment(LTE), seed=8,
                       tcc_s=6e-4).run()
    assert other["total_time_s"] != runs[0]["total_time_s"]


def test_random_loss_with_static_threshold_still_converges(short_case):
    lossy = Impairment.from_dict({"defaults": {"downlink": {"dist": "constant", "value_s": 0.01},
                                               "uplink": {"dist": "constant", "value_s": 0.01},
                                               "loss": {"kind": "random", "p": 0.1}}})
    s = Simulation(short_case, make_policy("static", threshold_s=0.1), lossy, seed=2).run()
    assert s["converged"]
    assert sum(a["lost"] for a in s["areas"]) > 0
    assert s["datagrams_lost_in_network"] > 0


def test_injected_clock_offset_is_recovered_and_delays_split(short_case, tmp_path):
    imp = Impairment.from_dict({"defaults": {"downlink": {"dist": "uniform", "low_s": 0.010, "high_s": 0.014},
                                             "uplink": {"dist": "uniform", "low_s": 0.030, "high_s": 0.034}},
                                "areas": {"3": {"clock_offset_s": 2.5}}})
    s = Simulation(short_case, make_policy("wait-all"), imp, seed=3).run(tmp_path)
    area3 = next(a for a in s["areas"] if a["area"] == 3)
    # min-delay filtering: the residual error is half the path asymmetry spread, ~2 ms at most here
    assert area3["clock_offset_s"] == pytest.approx(2.5 - 0.010, abs=0.003)
    rows = [r for r in read_csv(tmp_path / "area_iterations.csv") if r["area"] == "3"]
    rtt = np.array([float(r["rtt_s"]) for r in rows])
    assert np.all((rtt > 0.039) & (rtt < 0.049))


def test_sim_command_with_feeder_only_and_policy_errors(tmp_path, capsys):
    feeder = tmp_path / "with_pv.json"  # a feeder file that carries its own PV units
    save_feeder(load_config(DEFAULT).load_case_feeder(), feeder)
    code = main(["sim", "--feeder", str(feeder), "--areas", "2", "--policy", "wait-all",
                 "--out", str(tmp_path / "s13"), "--quiet"])
    assert code == 0
    summary = json.loads((tmp_path / "s13" / "summary.json").read_text())
    assert len(summary["areas"]) == 2 and summary["converged"]
    capsys.readouterr()
    assert main(["sim", "--config", str(DEFAULT), "--policy", "nosuch", "--out", str(tmp_path / "x")]) == 2
    assert "nosuch" in capsys.readouterr().err
