"""Experiments: the statistics against hand-computed values, and small real sweeps, comparisons, campaigns, fits."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from extods.cli.main import main
from extods.experiments import runs as runs_mod
from extods.experiments.campaign import load_grid
from extods.experiments.runs import ExperimentError, parse_policies
from extods.experiments.stats import (
    ThresholdOutcome,
    fit_through_origin,
    mean_std,
    percentile,
    r2_score,
    reduction_percent,
    rmse,
    select_thr_star,
    split_indices,
)
from extods.policy import make_policy

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "configs" / "ieee123_5area.toml"
LTE = ROOT / "configs" / "impairments" / "paper-lte.toml"
COVER = ROOT / "configs" / "impairments" / "cover-cycle.toml"
GRID = ROOT / "configs" / "campaign-grid.toml"

SWEEP_ROW_KEYS = ["threshold_s", "policy", "rep", "seed", "converged", "iterations", "total_time_s", "mean_t_k_s",
                  *[f"lu_percent_area{a}" for a in range(1, 6)], "rtt_max_s", "t_lo_max_s", "max_primal_residual",
                  "objective_gap_rel", "run_dir"]
THRESHOLD_KEYS = {"threshold_s", "converged_all", "iterations_mean", "iterations_std", "total_time_s_mean",
                  "total_time_s_std", "lu_percent_mean", "reps"}


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# -- statistics ------------------------------------------------------------------------------------


def test_mean_and_sample_std():
    mean, std = mean_std([1.0, 2.0, 3.0, 4.0])
    assert mean == 2.5
    assert std == pytest.approx(math.sqrt(5.0 / 3.0))  # sum of squares 5, n - 1 = 3
    assert mean_std([1.0, 2.0, 3.0, 4.0], ddof=0)[1] == pytest.approx(math.sqrt(1.25))
    assert mean_std([7.0]) == (7.0, 0.0)
    assert mean_std([]) == (None, None)
    assert mean_std([None, float("nan"), 2.0, 4.0]) == (3.0, pytest.approx(math.sqrt(2.0)))


def test_percentile_interpolates_linearly():
    assert percentile([1, 2, 3, 4], 90) == pytest.approx(3.7)  # position 0.9 * 3 = 2.7
    assert percentile([4, 1, 3, 2], 50) == pytest.approx(2.5)
    assert percentile([5.0], 90) == 5.0
    assert percentile([], 90) is None
    with pytest.raises(ValueError):
        percentile([1.0], 101)


def test_thr_star_lowest_mean_time_among_fully_converged():
    outcomes = [
        ThresholdOutcome(0.10, False, 100.0),
        ThresholdOutcome(0.15, False, 5.0),  # fastest of all, but one repetition failed: not a candidate
        ThresholdOutcome(0.20, True, 33.08),
        ThresholdOutcome(0.25, True, 34.0),
        ThresholdOutcome(0.50, True, 35.86),
    ]
    assert select_thr_star(outcomes) == 0.20


def test_thr_star_tie_goes_to_the_smaller_threshold():
    outcomes = [ThresholdOutcome(0.30, True, 8.0), ThresholdOutcome(0.25, True, 8.0), ThresholdOutcome(0.2, True, 9.0)]
    assert select_thr_star(outcomes) == 0.25
    assert select_thr_star([ThresholdOutcome(0.3, True, 8.0), ThresholdOutcome(0.25, True, 8.0 + 1e-6)]) == 0.3


def test_thr_star_none_when_nothing_converges():
    assert select_thr_star([ThresholdOutcome(0.1, False, 100.0), ThresholdOutcome(0.15, False, 150.0)]) is None
    assert select_thr_star([]) is None
    assert select_thr_star([ThresholdOutcome(0.2, True, None)]) is None


def test_reduction_percent():
    assert reduction_percent(35.86, 33.08) == pytest.approx(7.752370329)  # the paper's 7.75 %
    assert reduction_percent(44.0, 32.375) == pytest.approx(26.42045454)
    assert reduction_percent(None, 1.0) is None
    assert reduction_percent(0.0, 1.0) is None


def test_least_squares_through_origin_and_confidence_intervals_by_hand():
    # X^T X = [[6, 3], [3, 3]], X^T y = [12.3, 9.1], det 9, (X^T X)^-1 = [[3, -3], [-3, 6]] / 9
    X = [[1, 0], [0, 1], [1, 1], [2, 1]]
    y = [1.0, 2.0, 2.9, 4.2]
    fit = fit_through_origin(X, y)
    assert fit.coef == pytest.approx((16 / 15, 59 / 30))  # (9.6 / 9, 17.7 / 9)
    # residuals -1/15, 1/30, -2/15, 1/10 -> SSE 1/30; s^2 = SSE / (4 - 2) = 1/60
    assert fit.sse == pytest.approx(1 / 30)
    assert fit.dof == 2 and fit.s2 == pytest.approx(1 / 60)
    assert fit.se == pytest.approx((math.sqrt(1 / 60 * 3 / 9), math.sqrt(1 / 60 * 6 / 9)))
    t = 4.302652729911275  # t(0.975, 2 dof)
    (a_lo, a_hi), (b_lo, b_hi) = fit.ci95
    assert (a_hi - a_lo) / 2 == pytest.approx(t * math.sqrt(1 / 180))
    assert (b_hi - b_lo) / 2 == pytest.approx(t * math.sqrt(1 / 90))
    assert (a_lo + a_hi) / 2 == pytest.approx(16 / 15)
    assert fit.predict([[2, 1]]) == pytest.approx([32 / 15 + 59 / 30])


def test_fit_refuses_too_few_or_collinear_points():
    with pytest.raises(ValueError, match="more points"):
        fit_through_origin([[1, 2], [2, 1]], [1, 2])
    with pytest.raises(ValueError, match="collinear"):
        fit_through_origin([[1, 2], [2, 4], [3, 6]], [1, 2, 3])


def test_r2_about_the_mean_and_rmse():
    assert r2_score([1, 2, 3], [1, 2, 4]) == pytest.approx(0.5)  # SSE 1, SST 2
    assert r2_score([1, 2, 3], [2, 2, 2]) == pytest.approx(0.0)  # the mean itself
    assert r2_score([1, 2, 3], [3, 2, 1]) == pytest.approx(-3.0)
    assert r2_score([2, 2], [2, 2]) is None and r2_score([1], [1]) is None
    assert rmse([1, 2, 3], [1, 2, 4]) == pytest.approx(math.sqrt(1 / 3))
    assert rmse([], []) is None


def test_split_is_seeded_and_rounds_like_the_paper():
    train, val = split_indices(57, 0.75, seed=3)
    assert (len(train), len(val)) == (43, 14)
    assert sorted(train + val) == list(range(57))
    assert split_indices(57, 0.75, seed=3) == (train, val)
    assert split_indices(57, 0.75, seed=4) != (train, val)
    assert split_indices(5, 1.0, seed=0) == ([0, 1, 2, 3, 4], [])


# -- policies and progress -------------------------------------------------------------------------


def test_policies_list_keeps_parameters_with_their_policy():
    got = parse_policies("wait-all,static:0.20,dynamic:thr0=0.2,batch=5")
    assert [p.spec for p in got] == ["wait-all", "static:0.20", "dynamic:thr0=0.2,batch=5"]
    assert [p.slug for p in got] == ["wait-all", "static-0.20", "dynamic-thr0-0.2-batch-5"]
    assert dict(got[2].params) == {"thr0_s": 0.2, "batch": 5}
    with pytest.raises(ExperimentError, match="unknown threshold policy 'nope'"):
        parse_policies("wait-all,nope")
    with pytest.raises(ExperimentError, match="listed twice"):
        parse_policies("static:0.2,static:0.2")


# -- a real sweep ----------------------------------------------------------------------------------


def test_sweep_writes_its_files_and_resumes(tmp_path, monkeypatch, capsys):
    out = tmp_path / "sweep"
    args = ["sweep", "--config", str(DEFAULT), "--impairment", str(LTE), "--thresholds", "0.10,0.30", "--reps", "1",
            "--max-iter", "60", "--out", str(out), "--quiet", "--no-plots"]
    assert main([*args, "--jobs", "2"]) == 0  # worker processes
    printed = capsys.readouterr().out
    assert "Thr* = 0.300 s" in printed

    rows = read_csv(out / "sweep.csv")
    assert list(rows[0]) == SWEEP_ROW_KEYS
    assert [(r["threshold_s"], r["policy"], r["rep"], r["seed"]) for r in rows] == [
        ("0.100", "static:0.100", "1", "1"), ("0.300", "static:0.300", "1", "1"), ("", "wait-all", "1", "1")]
    assert [r["run_dir"] for r in rows] == ["runs/thr-0.100/rep-1", "runs/thr-0.300/rep-1", "runs/wait-all/rep-1"]
    assert rows[0]["converged"] == "False" and rows[0]["iterations"] == "60"  # Thr 0.10 s never converges
    assert rows[1]["converged"] == "True" and int(rows[1]["iterations"]) < 60
    for r in rows:
        run = json.loads((out / r["run_dir"] / "summary.json").read_text())
        assert float(r["total_time_s"]) == pytest.approx(run["total_time_s"])
        assert float(r["mean_t_k_s"]) == pytest.approx(run["total_time_s"] / run["iterations"])
        assert float(r["lu_percent_area5"]) == pytest.approx(run["areas"][4]["lu_percent"])
        assert float(r["rtt_max_s"]) == pytest.approx(run["rtt_max_s"])
    assert float(rows[0]["lu_percent_area5"]) == 0.0

    s = json.loads((out / "sweep_summary.json").read_text())
    assert {"thresholds", "thr_star_s", "baseline", "reduction_percent", "rtt_max_s", "t_lo_max_s", "config",
            "impairment"} <= set(s)
    assert [x["threshold_s"] for x in s["thresholds"]] == [0.1, 0.3]
    for x in s["thresholds"]:
        assert set(x) >= THRESHOLD_KEYS and len(x["lu_percent_mean"]) == 5 and x["reps"] == 1
    assert [x["converged_all"] for x in s["thresholds"]] == [False, True]
    assert s["thr_star_s"] == 0.3
    base = s["baseline"]
    assert base["policy"] == "wait-all" and {"iterations_mean", "total_time_s_mean", "total_time_s_std",
                                              "converged_all"} <= set(base)
    t_star = float(rows[1]["total_time_s"])
    t_base = float(rows[2]["total_time_s"])
    assert s["reduction_percent"] == pytest.approx(100 * (t_base - t_star) / t_base)
    assert s["rtt_max_s"] == pytest.approx(np.mean([float(r["rtt_max_s"]) for r in rows]))
    assert s["impairment"] == str(LTE.resolve())
    report = (out / "report.md").read_text()
    assert "Thr* = 0.300 s" in report and "## Figures" in report

    # resuming: nothing is redone
    executed: list[str] = []
    real_run_task = runs_mod.run_task

    def counting(task):
        executed.append(task.label)
        return real_run_task(task)

    monkeypatch.setattr(runs_mod, "run_task", counting)
    stamps = {r["run_dir"]: (out / r["run_dir"] / "summary.json").stat().st_mtime_ns for r in rows}
    assert main([*args, "--jobs", "1"]) == 0
    assert executed == []
    assert {d: (out / d / "summary.json").stat().st_mtime_ns for d in stamps} == stamps
    assert json.loads((out / "sweep_summary.json").read_text())["thr_star_s"] == 0.3

    # a half-written run (no summary.json, a stray file) is cleared and redone; the others are kept
    (out / "runs/thr-0.300/rep-1/summary.json").unlink()
    (out / "runs/thr-0.300/rep-1/stray.txt").write_text("left over")
    assert main([*args, "--jobs", "1"]) == 0
    assert executed == ["runs/thr-0.300/rep-1"]
    assert not (out / "runs/thr-0.300/rep-1/stray.txt").exists()
    assert (out / "runs/thr-0.300/rep-1/summary.json").is_file()
    assert (out / "runs/thr-0.100/rep-1/summary.json").stat().st_mtime_ns == stamps["runs/thr-0.100/rep-1"]

    # the same folder with another setup is refused, not mixed
    capsys.readouterr()
    assert main([*args, "--seed", "7"]) == 2
    err = capsys.readouterr().err
    assert "finished with another setup: seed 1 (this run: 7)" in err and len(err.strip().splitlines()) == 1


def test_sweep_bad_input_is_one_line(tmp_path, capsys):
    base = ["sweep", "--config", str(DEFAULT), "--out", str(tmp_path / "x"), "--quiet", "--no-plots"]
    assert main([*base, "--thresholds", "0.2,abc"]) == 2
    assert "--thresholds: 'abc' is not a number" in capsys.readouterr().err
    assert main([*base, "--thresholds", "0.2,0.2000"]) == 2
    assert "listed twice" in capsys.readouterr().err
    assert main([*base, "--impairment", str(tmp_path / "missing.toml")]) == 2
    err = capsys.readouterr().err
    assert "missing.toml" in err and len(err.strip().splitlines()) == 1
    assert main([*base, "--mode", "live", "--max-iter", "10"]) == 2
    assert "for simulation" in capsys.readouterr().err


# -- compare ---------------------------------------------------------------------------------------


def test_compare_contract_and_reduction(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", "--config", str(DEFAULT), "--policies", "static:0.20,dynamic:thr0=0.2,batch=5",
                 "--impairment", str(COVER), "--reps", "2", "--max-iter", "150", "--out", str(out), "--quiet",
                 "--no-plots"]) == 0
    s = json.loads((out / "compare_summary.json").read_text())
    assert [p["policy"] for p in s["policies"]] == ["static:0.20", "dynamic:thr0=0.2,batch=5"]
    for p in s["policies"]:
        assert {"policy", "converged_all", "iterations_mean", "iterations_std", "total_time_s_mean",
                "total_time_s_std", "lu_percent_mean", "max_residual_mean"} <= set(p)
        assert len(p["lu_percent_mean"]) == 5
    # the means are those of the run folders, and the reduction is last against first
    t = {}
    for p in s["policies"]:
        runs = [json.loads((out / "runs" / p["slug"] / f"rep-{r}" / "summary.json").read_text()) for r in (1, 2)]
        assert [run["seed"] for run in runs] == [1, 2]
        t[p["slug"]] = np.mean([run["total_time_s"] for run in runs])
        assert p["total_time_s_mean"] == pytest.approx(t[p["slug"]])
        assert p["iterations_mean"] == pytest.approx(np.mean([run["iterations"] for run in runs]))
        assert p["max_residual_mean"] == pytest.approx(
            np.mean([max(run["max_primal_residual"], run["max_dual_residual"]) for run in runs]))
    first, last = t["static-0.20"], t["dynamic-thr0-0.2-batch-5"]
    assert s["reduction_percent"] == pytest.approx(100 * (first - last) / first)
    assert len(read_csv(out / "compare.csv")) == 4
    assert "% lower" in capsys.readouterr().out


# -- campaign and fit ------------------------------------------------------------------------------


def test_shipped_campaign_grid_has_at_least_40_sweeps():
    grid = load_grid(GRID)
    assert len(grid.rtt_scales) * len(grid.tlo_scales) >= 40
    assert grid.impairment_path().resolve() == LTE.resolve()
    assert grid.relative and grid.offsets_s is not None
    steps = np.diff(sorted(grid.offsets_s))
    assert np.all(steps <= 0.02 + 1e-12)


def test_campaign_grid_errors_name_file_and_field(tmp_path):
    bad = tmp_path / "grid.toml"
    bad.write_text(f'impairment = "{LTE}"\nrtt_scales = [1.0]\ntlo_scales = [1.0, -2]\nthresholds = [0.2]\n')
    with pytest.raises(ExperimentError, match=r"grid\.toml: tlo_scales: .*every scale must be a finite number > 0"):
        load_grid(bad)
    bad.write_text(f'impairment = "{LTE}"\nrtt_scales = [1.0]\ntlo_scales = [1.0]\nthresholds = [0.2]\n'
                   "relative = true\noffsets_s = [0.0]\n")
    with pytest.raises(ExperimentError, match="not both"):
        load_grid(bad)
    bad.write_text(f'impairment = "{LTE}"\nrtt_scales = [1.0]\ntlo_scales = [1.0]\nthresholds = [0.2]\nrepz = 2\n')
    with pytest.raises(ExperimentError, match=r"grid\.toml: repz: Extra inputs are not permitted"):
        load_grid(bad)


def test_small_campaign_gives_one_point_per_sweep(tmp_path, capsys):
    grid = tmp_path / "grid.toml"
    grid.write_text(f'impairment = "{LTE}"\nrtt_scales = [1.0]\ntlo_scales = [0.6, 1.5]\nrelative = true\n'
                    "offsets_s = [0.0, 0.06]\nreps = 1\nmax_iter = 60\n")
    out = tmp_path / "camp"
    assert main(["campaign", "--config", str(DEFAULT), "--grid", str(grid), "--out", str(out), "--quiet",
                 "--no-plots"]) == 0
    rows = read_csv(out / "campaign.csv")
    assert list(rows[0])[:6] == ["rtt_scale", "tlo_scale", "rtt_max_s", "t_lo_max_s", "thr_star_s", "sweep_dir"]
    assert [(r["rtt_scale"], r["tlo_scale"], r["sweep_dir"]) for r in rows] == [
        ("1.0", "0.6", "sweeps/rtt-1.00_tlo-0.60"), ("1.0", "1.5", "sweeps/rtt-1.00_tlo-1.50")]
    for r in rows:
        sweep = json.loads((out / r["sweep_dir"] / "sweep_summary.json").read_text())
        assert float(r["rtt_max_s"]) == pytest.approx(sweep["rtt_max_s"])
        assert float(r["t_lo_max_s"]) == pytest.approx(sweep["t_lo_max_s"])
        # thresholds sit at the expected D of the slowest area (area 5: 64 ms RTT + scaled 120 ms Tlo)
        d = float(r["expected_d_max_s"])
        assert d == pytest.approx(0.0644 + 0.120 * float(r["tlo_scale"]), abs=2e-3)
        assert [x["threshold_s"] for x in sweep["thresholds"]] == [round(d, 3), round(d + 0.06, 3)]
        assert sweep["baseline"] is None and sweep["reps"] == 1
    # the scaled compute time shows in the measured Tlo_max
    assert float(rows[1]["t_lo_max_s"]) / float(rows[0]["t_lo_max_s"]) == pytest.approx(1.5 / 0.6, rel=0.05)
    # two points cannot be fitted: one clear line
    capsys.readouterr()
    assert main(["fit", str(out)]) == 2
    assert "at least 3 training points" in capsys.readouterr().err


def _synthetic_campaign(folder: Path, alpha: float, beta: float, noise_s: float, n: int = 40) -> None:
    rng = np.random.default_rng(11)
    folder.mkdir(parents=True)
    with open(folder / "campaign.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["rtt_scale", "tlo_scale", "rtt_max_s", "t_lo_max_s", "thr_star_s", "sweep_dir"])
        for i in range(n):
            rtt, tlo = rng.uniform(0.03, 0.15), rng.uniform(0.05, 0.35)
            thr = alpha * rtt + beta * tlo + rng.normal(0.0, noise_s)
            w.writerow([1.0, 1.0, rtt, tlo, thr, f"sweeps/s{i}"])
        w.writerow([1.0, 1.0, 0.1, 0.1, "", "sweeps/none"])  # a sweep without Thr*: left out


def test_fit_recovers_known_coefficients(tmp_path, capsys):
    camp = tmp_path / "camp"
    _synthetic_campaign(camp, 1.27, 0.92, noise_s=0.003)
    assert main(["fit", str(camp), "--train", "0.75", "--seed", "5"]) == 0
    printed = capsys.readouterr().out
    assert "Thr_hat = " in printed and "pred s" in printed
    fit = json.loads((camp / "fit.json").read_text())
    for key in ("alpha", "beta", "alpha_ci95", "beta_ci95", "r2_train", "r2_val", "rmse_train_s", "rmse_val_s",
                "n_train", "n_val", "points"):
        assert key in fit
    assert (fit["n_train"], fit["n_val"]) == (30, 10) and len(fit["points"]) == 40
    assert fit["alpha_ci95"][0] < 1.27 < fit["alpha_ci95"][1]
    assert fit["beta_ci95"][0] < 0.92 < fit["beta_ci95"][1]
    assert fit["alpha"] == pytest.approx(1.27, abs=0.05) and fit["beta"] == pytest.approx(0.92, abs=0.03)
    assert fit["r2_train"] > 0.98 and fit["r2_val"] > 0.95
    assert fit["rmse_train_s"] == pytest.approx(0.003, rel=0.4)
    assert sum(p["set"] == "val" for p in fit["points"]) == 10
    # the statistics are those of the training points under the fitted line
    train = [p for p in fit["points"] if p["set"] == "train"]
    y = np.array([p["thr_star_s"] for p in train])
    yhat = fit["alpha"] * np.array([p["rtt_max_s"] for p in train]) + fit["beta"] * np.array(
        [p["t_lo_max_s"] for p in train])
    assert fit["r2_train"] == pytest.approx(1 - np.sum((y - yhat) ** 2) / np.sum((y - y.mean()) ** 2))
    assert "Thr* regression" in (camp / "report.md").read_text()
    # the dynamic policy takes the coefficients from the file
    policy = make_policy("dynamic", fit_file=str(camp / "fit.json"))
    assert (policy.alpha, policy.beta) == (fit["alpha"], fit["beta"])


def test_fit_without_noise_is_exact_and_out_goes_where_told(tmp_path):
    camp = tmp_path / "camp"
    _synthetic_campaign(camp, 1.5, 1.0, noise_s=0.0, n=12)
    target = tmp_path / "elsewhere" / "my-fit.json"
    assert main(["fit", str(camp), "--out", str(target)]) == 0
    fit = json.loads(target.read_text())
    assert fit["alpha"] == pytest.approx(1.5, abs=1e-9) and fit["beta"] == pytest.approx(1.0, abs=1e-9)
    assert fit["rmse_val_s"] == pytest.approx(0.0, abs=1e-9) and fit["r2_val"] == pytest.approx(1.0)
    assert not (camp / "fit.json").exists()
