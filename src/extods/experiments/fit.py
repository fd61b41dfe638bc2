"""The optimal-threshold regression: ``Thr* ~ alpha RTT_max + beta Tlo_max`` without intercept.

Points come from campaign folders (campaign.csv: one point per sweep) or sweep folders
(sweep_summary.json: one point). A random split (seeded) holds out part of them; the fit uses the
training points only and is judged on both sets. fit.json is what the dynamic policy reads
(``dynamic:fit_file=fit.json`` takes its ``alpha`` and ``beta``).

R^2 is ``1 - SSE/SST`` with SST about the mean of the observed Thr* of the set it is computed on
(not about zero, which would flatter a model without intercept); RMSE is ``sqrt(SSE / n)``.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from extods.experiments.common import num
from extods.experiments.report import fmt, md_table, replace_block, write_text
from extods.experiments.runs import ExperimentError
from extods.experiments.stats import fit_through_origin, r2_score, rmse, split_indices
from extods.results.writer import write_json

__all__ = ["FitPoint", "fit_points", "load_points", "run_fit"]


@dataclass(frozen=True, slots=True)
class FitPoint:
    """One sweep's result: the slowest area's mean RTT and Tlo, and the sweep's Thr*."""

    source: str
    rtt_max_s: float
    t_lo_max_s: float
    thr_star_s: float
    rtt_scale: float | None = None
    tlo_scale: float | None = None


def _from_campaign_csv(path: Path) -> tuple[list[FitPoint], int]:
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise ExperimentError(f"{path}: cannot read ({exc.strerror})") from None
    if rows and not {"rtt_max_s", "t_lo_max_s", "thr_star_s"} <= set(rows[0]):
        raise ExperimentError(f"{path}: needs the columns rtt_max_s, t_lo_max_s and thr_star_s")
    points, skipped = [], 0
    for i, row in enumerate(rows):
        rtt, tlo, thr = num(row.get("rtt_max_s")), num(row.get("t_lo_max_s")), num(row.get("thr_star_s"))
        if rtt is None or tlo is None or thr is None:
            skipped += 1
            continue
        source = f"{path.parent.name}/{row.get('sweep_dir') or f'row {i + 2}'}"
        points.append(FitPoint(source, rtt, tlo, thr, num(row.get("rtt_scale")), num(row.get("tlo_scale"))))
    return points, skipped


def _from_sweep_summary(path: Path) -> tuple[list[FitPoint], int]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ExperimentError(f"{path}: cannot read ({exc.strerror})") from None
    except ValueError as exc:
        raise ExperimentError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ExperimentError(f"{path}: expected a JSON object (a sweep_summary.json)")
    rtt, tlo, thr = num(data.get("rtt_max_s")), num(data.get("t_lo_max_s")), num(data.get("thr_star_s"))
    if rtt is None or tlo is None or thr is None:
        return [], 1
    return [FitPoint(path.parent.name, rtt, tlo, thr, num(data.get("rtt_scale")), num(data.get("tlo_scale")))], 0


def load_points(paths: Sequence[str | Path]) -> tuple[list[FitPoint], int]:
    """Points from folders or files, and how many sweeps had no Thr* (or no delays) and were left out.

    A folder gives its campaign.csv if it has one, else its sweep_summary.json, else every
    sweep_summary.json below it. A file is read as campaign.csv (``.csv``) or sweep_summary.json.
    """
    points: list[FitPoint] = []
    skipped = 0
    for given in paths:
        p = Path(given)
        if p.is_file():
            files = [p]
        elif p.is_dir():
            if (p / "campaign.csv").is_file():
                files = [p / "campaign.csv"]
            elif (p / "sweep_summary.json").is_file():
                files = [p / "sweep_summary.json"]
            else:
                files = sorted(p.rglob("sweep_summary.json"))
                if not files:
                    raise ExperimentError(f"{p}: no campaign.csv and no sweep_summary.json in it")
        else:
            raise ExperimentError(f"{p}: no such file or folder")
        for f in files:
            got, n = _from_campaign_csv(f) if f.suffix == ".csv" else _from_sweep_summary(f)
            points += got
            skipped += n
    return points, skipped


def fit_points(points: Sequence[FitPoint], *, train: float = 0.75, seed: int = 0) -> dict[str, Any]:
    """The fit as fit.json holds it (alpha, beta, their 95 % CIs, R^2 and RMSE on both sets, points)."""
    n = len(points)
    try:
        train_idx, val_idx = split_indices(n, train, seed)
    except ValueError as exc:
        raise ExperimentError(f"--train: {exc}") from None
    if len(train_idx) < 3:
        raise ExperimentError(f"the fit needs at least 3 training points; {n} point(s) with a Thr*, "
                              f"{len(train_idx)} for training (--train {train:g})")
    X = np.array([[p.rtt_max_s, p.t_lo_max_s] for p in points])
    y = np.array([p.thr_star_s for p in points])
    try:
        fit = fit_through_origin(X[train_idx], y[train_idx])
    except ValueError as exc:
        raise ExperimentError(str(exc)) from None
    pred = fit.predict(X)
    tr, va = np.array(train_idx, dtype=int), np.array(val_idx, dtype=int)
    val = set(val_idx)
    out_points = [
        {**asdict(p), "predicted_s": float(pred[i]), "residual_s": float(y[i] - pred[i]),
         "set": "val" if i in val else "train"}
        for i, p in enumerate(points)
    ]
    (a_lo, a_hi), (b_lo, b_hi) = fit.ci95
    return {
        "model": "thr_star_s = alpha * rtt_max_s + beta * t_lo_max_s (least squares, no intercept)",
        "alpha": fit.coef[0],
        "beta": fit.coef[1],
        "alpha_ci95": [a_lo, a_hi],
        "beta_ci95": [b_lo, b_hi],
        "alpha_ci95_halfwidth": (a_hi - a_lo) / 2,
        "beta_ci95_halfwidth": (b_hi - b_lo) / 2,
        "alpha_se": fit.se[0],
        "beta_se": fit.se[1],
        "dof": fit.dof,
        "r2_train": r2_score(y[tr], pred[tr]),
        "r2_val": r2_score(y[va], pred[va]) if va.size else None,
        "rmse_train_s": rmse(y[tr], pred[tr]),
        "rmse_val_s": rmse(y[va], pred[va]) if va.size else None,
        "r2_definition": "1 - SSE/SST, SST about the mean of the observed thr_star_s of the same set",
        "n_train": len(train_idx),
        "n_val": len(val_idx),
        "train_fraction": train,
        "seed": seed,
        "points": out_points,
    }


def _table(result: dict[str, Any]) -> str:
    rows = []
    for p in sorted(result["points"], key=lambda q: (q["set"] != "val", q["rtt_max_s"], q["t_lo_max_s"])):
        rows.append([p["set"], p["source"], fmt(p["rtt_max_s"], 1, scale=1000), fmt(p["t_lo_max_s"], 1, scale=1000),
                     fmt(p["predicted_s"], 3), fmt(p["thr_star_s"], 3), fmt(p["residual_s"], 1, scale=1000)])
    return md_table(["set", "sweep", "RTT_max (ms)", "Tlo_max (ms)", "predicted Thr* (s)", "actual Thr* (s)",
                     "error (ms)"], rows)


def summary_lines(result: dict[str, Any]) -> list[str]:
    """The fit's headline: coefficients with their CI half widths, R^2 and RMSE on both sets."""
    r2v = "-" if result["r2_val"] is None else f"{result['r2_val']:.3f}"
    rmv = "-" if result["rmse_val_s"] is None else f"{1000 * result['rmse_val_s']:.1f} ms"
    return [
        f"Thr_hat = {result['alpha']:.3f} RTT_max + {result['beta']:.3f} Tlo_max",
        f"alpha {result['alpha']:.3f} ± {result['alpha_ci95_halfwidth']:.3f}, "
        f"beta {result['beta']:.3f} ± {result['beta_ci95_halfwidth']:.3f} (95 % CI, t with {result['dof']} dof)",
        f"train: n {result['n_train']}, R^2 {result['r2_train']:.3f}, RMSE {1000 * result['rmse_train_s']:.1f} ms; "
        f"held out: n {result['n_val']}, R^2 {r2v}, RMSE {rmv}",
    ]


def report_block(result: dict[str, Any], skipped: int) -> str:
    lines = ["## Thr* regression (extods fit)", ""]
    lines += [f"- {line}" for line in summary_lines(result)]
    lines.append(f"- split: {result['n_train']} train / {result['n_val']} held out (seed {result['seed']}); "
                 f"R^2 = 1 - SSE/SST with SST about the set's mean Thr*"
                 + (f"; {skipped} sweep(s) without a Thr* left out" if skipped else ""))
    lines.append("- the paper: alpha 1.27 ± 0.12, beta 0.92 ± 0.09, R^2 0.99 / 0.96, RMSE 9.7 / 6.2 ms")
    lines += ["", _table(result)]
    return "\n".join(lines)


def run_fit(paths: Sequence[str | Path], *, train: float = 0.75, seed: int = 0,
            out: str | Path | None = None) -> tuple[dict[str, Any], Path, int]:
    """Load, fit, write fit.json (default: first folder/fit.json) and the report block; returns all three."""

    if not paths:
        raise ExperimentError("give at least one campaign or sweep folder")
    points, skipped = load_points(paths)
    result = fit_points(points, train=train, seed=seed)
    result["sources"] = [str(Path(p).resolve()) for p in paths]
    result["skipped_without_thr_star"] = skipped
    first = Path(paths[0])
    out_path = Path(out) if out is not None else (first if first.is_dir() else first.parent) / "fit.json"
    write_json(out_path, result)
    report = out_path.parent / "report.md"
    existing = report.read_text(encoding="utf-8") if report.is_file() else f"# Thr* fit {out_path.parent.name}\n"
    write_text(report, replace_block(existing, "extods-fit", report_block(result, skipped)))
    return result, out_path, skipped


def points_table(result: dict[str, Any]) -> str:
    """The predicted vs actual table, as printed by the command."""
    lines = [f"{'set':5s} {'RTT_max ms':>10s} {'Tlo_max ms':>10s} {'pred s':>7s} {'Thr* s':>7s} {'err ms':>7s}  sweep"]
    for p in sorted(result["points"], key=lambda q: (q["set"] != "val", q["rtt_max_s"], q["t_lo_max_s"])):
        lines.append(f"{p['set']:5s} {1000 * p['rtt_max_s']:10.1f} {1000 * p['t_lo_max_s']:10.1f} "
                     f"{p['predicted_s']:7.3f} {p['thr_star_s']:7.3f} {1000 * p['residual_s']:7.1f}  {p['source']}")
    return "\n".join(lines)
