"""Figures and `extods plot` on small real runs: the default case, max_iter 60, the paper's LTE regime.

The sweep, comparison and campaign folders are assembled here from real simulated runs in the
documented formats (docs/figures.md), so these tests do not depend on the experiment commands.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
from pathlib import Path
from typing import Any

import matplotlib.image as mpimg
import numpy as np
import pytest

from extods.case.config import load_config
from extods.case.prepared import prepare_case
from extods.cli.main import main
from extods.impairment import load_impairment
from extods.plots import PlotError, detect_kind, plot_any, plot_campaign, plot_comparison, plot_run, plot_sweep
from extods.plots.common import read_rows, schedule_windows
from extods.plots.report import MARKER, replace_section
from extods.policy import make_policy
from extods.sim.runner import Simulation

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "configs" / "ieee123_5area.toml"
LTE = ROOT / "configs" / "impairments" / "paper-lte.toml"
COVER = ROOT / "configs" / "impairments" / "cover-cycle.toml"
MAX_ITER = 60
THRESHOLDS = (0.10, 0.15, 0.20, 0.30)


# -- real runs and the folders made of them -----------------------------------------------------------
@pytest.fixture(scope="module")
def case():
    cfg = load_config(DEFAULT)
    cfg.admm.max_iter = MAX_ITER
    return prepare_case(cfg)


def simulate(case, policy: str, out: Path, *, impairment=None, seed: int = 1, **params: Any) -> dict[str, Any]:
    # Tcc fixed: a measured one carries the host's load into T_k (0.105 s against a 0.1 s window once)
    return Simulation(case, make_policy(policy, **params), impairment or load_impairment(LTE), seed=seed,
                      tcc_s=0.001).run(out)


def _mean_t_k(run_dir: Path) -> float:
    rows = read_rows(run_dir / "iterations.csv")
    return float(np.mean([float(r["t_k_s"]) for r in rows]))


def _stats(values: list[float]) -> tuple[float, float]:
    return float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def make_sweep(root: Path, case, thresholds=THRESHOLDS, reps: int = 2, impairment=None) -> Path:
    """A sweep folder: sweep.csv, sweep_summary.json and runs/ from real simulated runs."""
    root.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    points: list[tuple[float | None, str]] = [(t, "static") for t in thresholds] + [(None, "wait-all")]
    for thr, policy in points:
        for rep in range(1, reps + 1):
            rel = Path("runs") / (f"thr-{thr:.3f}" if thr is not None else "wait-all") / f"rep-{rep}"
            params = {"threshold_s": thr} if thr is not None else {}
            s = simulate(case, policy, root / rel, impairment=impairment, seed=rep, **params)
            row = {"threshold_s": "" if thr is None else thr, "policy": policy, "rep": rep, "seed": rep,
                   "converged": int(s["converged"]), "iterations": s["iterations"], "total_time_s": s["total_time_s"],
                   "mean_t_k_s": _mean_t_k(root / rel)}
            for a in s["areas"]:
                row[f"lu_percent_area{a['area']}"] = a["lu_percent"]
            row.update({"rtt_max_s": s["rtt_max_s"], "t_lo_max_s": s["t_lo_max_s"],
                        "max_primal_residual": s["max_primal_residual"],
                        "objective_gap_rel": s["objective_gap_rel"] if s["objective_gap_rel"] is not None else "",
                        "run_dir": rel.as_posix()})
            rows.append(row)
    with open(root / "sweep.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    n_areas = sum(1 for k in rows[0] if k.startswith("lu_percent_area"))
    entries = []
    for thr in thresholds:
        rs = [r for r in rows if r["threshold_s"] == thr]
        it, it_s = _stats([r["iterations"] for r in rs])
        tt, tt_s = _stats([r["total_time_s"] for r in rs])
        entries.append({"threshold_s": thr, "converged_all": all(r["converged"] for r in rs), "iterations_mean": it,
                        "iterations_std": it_s, "total_time_s_mean": tt, "total_time_s_std": tt_s,
                        "lu_percent_mean": [float(np.mean([r[f"lu_percent_area{a}"] for r in rs]))
                                            for a in range(1, n_areas + 1)], "reps": len(rs)})
    base_rows = [r for r in rows if r["threshold_s"] == ""]
    bt, bt_s = _stats([r["total_time_s"] for r in base_rows])
    baseline = {"policy": "wait-all", "iterations_mean": _stats([r["iterations"] for r in base_rows])[0],
                "total_time_s_mean": bt, "total_time_s_std": bt_s,
                "converged_all": all(r["converged"] for r in base_rows)}
    ok = [e for e in entries if e["converged_all"]]
    star = min(ok, key=lambda e: e["total_time_s_mean"]) if ok else None
    summary = {"thresholds": entries, "thr_star_s": star["threshold_s"] if star else None, "baseline": baseline,
               "reduction_percent": 100 * (bt - star["total_time_s_mean"]) / bt if star else None,
               "rtt_max_s": float(np.mean([r["rtt_max_s"] for r in rows])),
               "t_lo_max_s": float(np.mean([r["t_lo_max_s"] for r in rows]))}
    (root / "sweep_summary.json").write_text(json.dumps(summary, indent=2))
    return root


def make_comparison(root: Path, case, policies: dict[str, dict[str, Any]], reps: int = 2) -> Path:
    """A comparison folder: compare_summary.json and runs/<policy>/rep-N/ under the cover cycle."""
    cover = load_impairment(COVER)
    entries = []
    for label, spec in policies.items():
        ss = [simulate(case, spec["name"], root / "runs" / label / f"rep-{rep}", impairment=cover, seed=rep,
                       **spec.get("params", {})) for rep in range(1, reps + 1)]
        it, it_s = _stats([s["iterations"] for s in ss])
        tt, tt_s = _stats([s["total_time_s"] for s in ss])
        entries.append({"policy": label, "converged_all": all(s["converged"] for s in ss), "iterations_mean": it,
                        "iterations_std": it_s, "total_time_s_mean": tt, "total_time_s_std": tt_s,
                        "lu_percent_mean": [float(np.mean([s["areas"][a]["lu_percent"] for s in ss]))
                                            for a in range(len(ss[0]["areas"]))],
                        "max_residual_mean": float(np.mean([max(s["max_primal_residual"], s["max_dual_residual"])
                                                            for s in ss]))})
    first, last = entries[0]["total_time_s_mean"], entries[-1]["total_time_s_mean"]
    (root / "compare_summary.json").write_text(json.dumps(
        {"policies": entries, "reduction_percent": 100 * (first - last) / first}, indent=2))
    return root


def make_campaign(root: Path, case, scales=((0.6, 1.0), (1.0, 1.0), (1.5, 1.2)),
                  thresholds=(0.15, 0.2, 0.25, 0.3, 0.4)) -> Path:
    """A campaign folder: one small sweep per (rtt_scale, tlo_scale), campaign.csv and a least-squares fit.json."""
    lte = load_impairment(LTE)
    rows = []
    for rtt_scale, tlo_scale in scales:
        imp = lte.scaled(rtt_scale, tlo_scale)
        results = []
        for thr in thresholds:
            s = simulate(case, "static", root / f"sweep-{rtt_scale}-{tlo_scale}" / f"thr-{thr}", impairment=imp,
                         threshold_s=thr)
            results.append((thr, s))
        ok = [(thr, s) for thr, s in results if s["converged"]]
        best = min(ok, key=lambda p: p[1]["total_time_s"]) if ok else None
        rows.append({"rtt_scale": rtt_scale, "tlo_scale": tlo_scale,
                     "rtt_max_s": float(np.mean([s["rtt_max_s"] for _, s in results])),
                     "t_lo_max_s": float(np.mean([s["t_lo_max_s"] for _, s in results])),
                     "thr_star_s": best[0] if best else "", "sweep_dir": f"sweep-{rtt_scale}-{tlo_scale}"})
    with open(root / "campaign.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    pts = [r for r in rows if r["thr_star_s"] != ""]
    x = np.array([[r["rtt_max_s"], r["t_lo_max_s"]] for r in pts])
    y = np.array([r["thr_star_s"] for r in pts], dtype=float)
    train = slice(0, len(pts) - 1)  # the last point is held out
    coef, *_ = np.linalg.lstsq(x[train], y[train], rcond=None)
    pred = x @ coef
    points = [{"rtt_max_s": r["rtt_max_s"], "t_lo_max_s": r["t_lo_max_s"], "thr_star_s": r["thr_star_s"],
               "predicted_s": float(p), "split": "val" if i == len(pts) - 1 else "train"}
              for i, (r, p) in enumerate(zip(pts, pred, strict=True))]
    err = pred - y
    sst = float(np.sum((y[train] - y[train].mean()) ** 2))
    (root / "fit.json").write_text(json.dumps({
        "alpha": float(coef[0]), "beta": float(coef[1]),
        "alpha_ci95": [float(coef[0]) * 0.9, float(coef[0]) * 1.1],  # the plot only shows them: not computed here
        "beta_ci95": [float(coef[1]) * 0.9, float(coef[1]) * 1.1],
        "r2_train": 1 - float(np.sum(err[train] ** 2)) / sst if sst > 0 else None, "r2_val": None,
        "rmse_train_s": float(np.sqrt(np.mean(err[train] ** 2))), "rmse_val_s": float(abs(err[-1])),
        "n_train": len(pts) - 1, "n_val": 1, "points": points}, indent=2))
    return root


@pytest.fixture(scope="module")
def sweep_dir(case, tmp_path_factory):
    return make_sweep(tmp_path_factory.mktemp("sweep"), case)


@pytest.fixture(scope="module")
def comparison_dir(case, tmp_path_factory):
    return make_comparison(tmp_path_factory.mktemp("compare"), case, {
        "static-0.2": {"name": "static", "params": {"threshold_s": 0.2}},
        "dynamic": {"name": "dynamic"},
    })


@pytest.fixture(scope="module")
def campaign_dir(case, tmp_path_factory):
    return make_campaign(tmp_path_factory.mktemp("campaign"), case)


@pytest.fixture(scope="module")
def dynamic_run(case, tmp_path_factory):
    out = tmp_path_factory.mktemp("dyn")
    simulate(case, "dynamic", out, impairment=load_impairment(COVER))
    return out


def assert_real_png(path: Path) -> None:
    """A PNG worth looking at: > 5 kB, PNG signature, decodable, not a blank canvas."""
    assert path.suffix == ".png" and path.is_file(), path
    assert path.stat().st_size > 5_000, (path, path.stat().st_size)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300
    assert float(np.var(img[..., :3])) > 1e-3, f"{path}: almost uniform"


def pngs(paths: list[Path]) -> dict[str, Path]:
    return {p.stem: p for p in paths if p.suffix == ".png"}


# -- runs ---------------------------------------------------------------------------------------------
def test_every_run_figure_from_a_converging_run(sweep_dir):
    run = sweep_dir / "runs" / "thr-0.200" / "rep-1"
    written = plot_run(run)
    figs = pngs(written)
    assert set(figs) == {"run_convergence", "run_iteration_time", "run_delays", "run_lu"}
    for p in figs.values():
        assert p.parent == run / "figures"
        assert_real_png(p)
    report = (run / "report.md").read_text()
    assert report.startswith(MARKER)
    assert "![Residuals and objective against iteration](figures/run_convergence.png)" in report
    assert "| area | buses |" in report and "| status | " in report


def test_non_converging_and_wait_all_runs_plot(sweep_dir):
    for rel in ("thr-0.100/rep-1", "wait-all/rep-1"):
        figs = pngs(plot_run(sweep_dir / "runs" / rel, report=False))
        assert len(figs) == 4
        for p in figs.values():
            assert_real_png(p)


def test_dynamic_run_under_the_cover_cycle_with_pdf(dynamic_run, tmp_path):
    out = tmp_path / "figs"
    written = plot_run(dynamic_run, pdf=True, out_dir=out)
    assert {p.suffix for p in written} == {".png", ".pdf"}
    for p in written:
        assert p.parent == out
        if p.suffix == ".pdf":
            assert p.read_bytes()[:5] == b"%PDF-" and p.stat().st_size > 5_000
        else:
            assert_real_png(p)
    report = (dynamic_run / "report.md").read_text()
    link = Path(os.path.relpath(out / "run_delays.png", dynamic_run)).as_posix()  # relative to the run folder
    assert f"]({link})" in report and link.startswith("../") and "[PDF](" in report


def test_schedule_windows_follow_the_impairment_description(dynamic_run):
    summary = json.loads((dynamic_run / "summary.json").read_text())
    (w,) = schedule_windows(summary["impairment"], 40.0)
    assert w.intervals == ((0.0, 8.0), (16.0, 24.0), (32.0, 40.0))
    assert "covered" in w.label
    (shifted,) = schedule_windows(summary["impairment"], 20.0, offset_s=2.0)
    assert shifted.intervals == ((0.0, 6.0), (14.0, 20.0))
    once = {"schedules": [{"name": "outage", "start_s": 3.0, "period_s": None, "duration_s": 2.0, "areas": [5]}]}
    (o,) = schedule_windows(once, 10.0)
    assert o.intervals == ((3.0, 5.0),) and "areas 5" in o.label
    assert schedule_windows({"schedules": []}, 10.0) == [] and schedule_windows(None, 10.0) == []


def test_crashed_run_with_a_truncated_csv_still_plots(sweep_dir, tmp_path):
    src = sweep_dir / "runs" / "thr-0.200" / "rep-1"
    run = tmp_path / "crashed"
    run.mkdir()
    its = (src / "iterations.csv").read_bytes()
    cut = its.index(b"\n", len(its) // 2) + 25  # mid-row, no final newline
    (run / "iterations.csv").write_bytes(its[:cut])
    ars = (src / "area_iterations.csv").read_bytes()
    (run / "area_iterations.csv").write_bytes(ars[: ars.index(b"\n", len(ars) // 2) + 7])
    # no summary.json: the run died before writing it
    assert detect_kind(run) == "run"
    rows = read_rows(run / "iterations.csv")
    # complete rows only (the objective may be empty at k = 0 when an area's first update came late)
    assert 0 < len(rows) < 40 and all(len(r) == 8 and r["primal_residual"] and r["dual_residual"] for r in rows)
    figs = pngs(plot_run(run))
    assert {"run_convergence", "run_iteration_time", "run_delays", "run_lu"} == set(figs)
    for p in figs.values():
        assert_real_png(p)
    assert "incomplete" in (run / "report.md").read_text()


# -- sweep, comparison, campaign ------------------------------------------------------------------------
def test_every_sweep_figure(sweep_dir):
    figs = pngs(plot_sweep(sweep_dir, report=False))
    assert set(figs) == {"sweep_iterations", "sweep_time_per_iteration", "sweep_total_time", "sweep_lu",
                         "sweep_convergence"}
    for p in figs.values():
        assert_real_png(p)


def test_sweep_convergence_compares_a_converging_and_a_failing_threshold(sweep_dir):
    from extods.plots.sweep import convergence_choices, load_sweep

    sweep = load_sweep(sweep_dir)
    labels = [label for label, _ in convergence_choices(sweep)]
    star = json.loads((sweep_dir / "sweep_summary.json").read_text())["thr_star_s"]
    assert labels[0] == f"Thr = {star:g} s (converging)"
    assert any("not converging" in label for label in labels) and labels[-1] == "wait-all baseline"
    g = {x.threshold_s: x for x in sweep.groups}
    assert not g[0.10].converged_all and g[0.10].iterations[0] == MAX_ITER
    assert math.isfinite(g[0.10].mean_t_k_s[0]) and g[0.10].mean_t_k_s[0] == pytest.approx(0.10, abs=2e-3)


def test_every_comparison_figure(comparison_dir):
    figs = pngs(plot_comparison(comparison_dir, report=False))
    assert set(figs) == {"compare_iterations_time", "compare_lu", "compare_residual", "compare_threshold_time"}
    for p in figs.values():
        assert_real_png(p)


def test_every_campaign_figure(campaign_dir):
    figs = pngs(plot_campaign(campaign_dir, report=False))
    assert set(figs) == {"campaign_fit", "campaign_thr_star"}
    for p in figs.values():
        assert_real_png(p)


def test_campaign_without_fit_draws_the_thr_star_figure(campaign_dir, tmp_path):
    d = tmp_path / "nofit"
    d.mkdir()
    shutil.copy(campaign_dir / "campaign.csv", d)
    assert set(pngs(plot_any(d))) == {"campaign_thr_star"}


# -- the command --------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["run", "sweep", "comparison", "campaign"])
def test_extods_plot_on_each_folder_kind(kind, sweep_dir, comparison_dir, campaign_dir, tmp_path, capsys):
    folder = {"run": sweep_dir / "runs" / "thr-0.300" / "rep-2", "sweep": sweep_dir, "comparison": comparison_dir,
              "campaign": campaign_dir}[kind]
    assert detect_kind(folder) == kind
    shutil.rmtree(folder / "figures", ignore_errors=True)
    assert main(["plot", str(folder), "--pdf"]) == 0
    out = capsys.readouterr().out
    made = sorted((folder / "figures").glob("*.png"))
    assert made and len(list((folder / "figures").glob("*.pdf"))) == len(made)
    for p in made:
        assert_real_png(p)
        assert str(p) in out
    report = (folder / "report.md").read_text()
    for p in made:
        assert f"(figures/{p.name})" in report
    other = tmp_path / "elsewhere"
    assert main(["plot", str(folder), "--out", str(other)]) == 0
    assert sorted(p.name for p in other.glob("*.png")) == [p.name for p in made]


def test_extods_plot_on_a_folder_with_nothing_plottable(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("hello")
    assert main(["plot", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "nothing to plot" in err and str(tmp_path) in err
    assert main(["plot", str(tmp_path / "missing")]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_broken_inputs_give_one_line_errors(tmp_path, capsys):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "summary.json").write_text("{not json")
    assert main(["plot", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "summary.json" in err and "not valid JSON" in err
    empty = tmp_path / "empty-run"
    empty.mkdir()
    (empty / "iterations.csv").write_text("k,threshold_s,d_k_s,t_cc_s,t_k_s,primal_residual,dual_residual,objective\n")
    assert main(["plot", str(empty)]) == 2
    assert "no run results" in capsys.readouterr().err
    with pytest.raises(PlotError):
        plot_any(empty)


def test_an_experiment_report_keeps_everything_but_its_figures_section(sweep_dir):
    report = sweep_dir / "report.md"
    report.write_text("# Sweep\n\nThe experiment's own table.\n\n## Figures\n\nold stuff\n\n## Notes\n\nkeep me\n")
    plot_sweep(sweep_dir)
    text = report.read_text()
    assert text.startswith("# Sweep\n\nThe experiment's own table.") and "## Notes\n\nkeep me" in text
    assert "old stuff" not in text and text.count("## Figures") == 1 and "(figures/sweep_lu.png)" in text
    plot_sweep(sweep_dir)  # idempotent
    assert report.read_text() == text
    assert replace_section("# A\n\ntext\n", "## Figures\n\nx\n") == "# A\n\ntext\n\n## Figures\n\nx\n"


def test_fit_points_may_name_their_split_set(campaign_dir, tmp_path):
    from extods.plots.campaign import load_campaign, point_set

    d = tmp_path / "fit-set"
    d.mkdir()
    fit = json.loads((campaign_dir / "fit.json").read_text())
    for p in fit["points"]:
        p["set"] = p.pop("split")  # as `extods fit` writes it
    (d / "fit.json").write_text(json.dumps(fit))
    camp = load_campaign(d)
    assert [point_set(p) for p in camp.fit_points()] == ["train"] * (len(fit["points"]) - 1) + ["val"]
    figs = pngs(plot_any(d))
    assert set(figs) == {"campaign_fit"}
    assert_real_png(figs["campaign_fit"])


def test_the_figures_section_stops_at_another_tools_marked_block():
    text = ("# Campaign\n\n## Figures\n\nold\n\n<!-- extods-fit -->\n## Thr* regression\n\nfit\n"
            "<!-- /extods-fit -->\n")
    out = replace_section(text, "## Figures\n\nnew\n")
    assert out == ("# Campaign\n\n## Figures\n\nnew\n\n<!-- extods-fit -->\n## Thr* regression\n\nfit\n"
                   "<!-- /extods-fit -->\n")
    assert replace_section(out, "## Figures\n\nnew\n") == out


def test_the_day_figures_put_periods_at_their_hour_of_the_day():
    """A day started at 10:00 is drawn from hour 10 (not from 0), and one running past midnight goes on above 24."""
    from extods.plots.operation import _hours

    rows = [{"period": str(p), "t_start": t} for p, t in
            enumerate(["2024-06-21T10:00:00", "2024-06-21T10:15:00", "2024-06-22T00:30:00"])]
    np.testing.assert_allclose(_hours(rows, 900.0), [10.0, 10.25, 24.5])
    no_times = [{"period": "0"}, {"period": "4"}]  # an older or hand-made periods.csv: hours after the first period
    np.testing.assert_allclose(_hours(no_times, 900.0), [0.0, 1.0])


def test_the_day_report_and_figure_use_the_cases_voltage_band():
    """IEEE 9500's case checks against 0.917-1.05 pu: the report says so, not the default band."""
    from extods.plots.operation import _band, operation_tables

    summary = {"case": "ieee9500", "v_band_pu": [0.917, 1.05],
               "strategies": {"dopf": {"node_periods_outside": 0, "objective": 1.0}}}
    assert _band(summary) == (0.917, 1.05)
    assert "outside [0.917, 1.05]" in operation_tables(summary, [])
    assert _band({}) == (0.95, 1.05)  # a summary written before the key existed


def test_the_day_delay_figure_tells_areas_apart_by_marker(tmp_path, monkeypatch):
    """Greyscale: every area's D(A,k) gets its own marker shape in operation_delays, not only its own colour."""
    import extods.plots.operation as op

    (tmp_path / "iterations.csv").write_text("k,threshold_s\n0,0.2\n1,0.2\n2,0.2\n3,0.2\n")
    (tmp_path / "area_iterations.csv").write_text(
        "k,area,d_s\n" + "".join(f"{k},{a},{0.01 * a + 0.001 * k}\n" for k in range(4) for a in (1, 2, 3)))
    rows = [{"period": "0", "k_first": "0", "iterations": "2"}, {"period": "1", "k_first": "2", "iterations": "2"}]
    drawn: list[Any] = []
    monkeypatch.setattr(op, "save", lambda fig, *args, **kwargs: drawn.append(fig))
    op.draw_delays(tmp_path, rows, tmp_path, pdf=False)
    (fig,) = drawn
    scatters = [c for c in fig.axes[0].collections if str(c.get_label()).startswith("D(A,k), area")]
    assert len(scatters) == 3
    shapes = {tuple(map(tuple, np.round(c.get_paths()[0].vertices, 3))) for c in scatters}
    assert len(shapes) == 3, "two areas share a marker: they differ by colour alone"
