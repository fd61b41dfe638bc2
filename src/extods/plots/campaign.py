"""Figures of an RTT/Tlo campaign: campaign.csv (one row per impairment level) and fit.json.

- ``campaign_fit``: predicted Thr_hat = alpha RTT_max + beta Tlo_max against the measured Thr*,
  the y = x line, training and validation points with different markers (needs fit.json);
- ``campaign_thr_star``: Thr* against RTT_max and against Tlo_max, points of equal Tlo (resp. RTT)
  scale joined (needs campaign.csv).
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from extods.plots.common import (
    PlotError,
    Written,
    finite,
    load_json,
    new_figure,
    note,
    num,
    read_rows,
    save,
    series,
    styled,
)


@dataclass
class CampaignData:
    path: Path
    # rtt_scale, tlo_scale, rtt_max_s, t_lo_max_s, thr_star_s (NaN: none converged), edge (1: Thr* at a range end)
    rows: list[dict[str, float]]
    fit: dict[str, Any] | None

    def fit_points(self) -> list[dict[str, Any]]:
        pts = (self.fit or {}).get("points") or []
        return [p for p in pts if isinstance(p, dict) and finite(p.get("thr_star_s")) and finite(p.get("predicted_s"))]


def point_set(point: dict[str, Any]) -> str:
    """``train`` or ``val``: fit.json's ``split`` (or ``set``, as ``extods fit`` names it)."""
    value = str(point.get("split") or point.get("set") or "train").strip().lower()
    return "val" if value in ("val", "validation", "test") else "train"


def load_campaign(campaign_dir: str | Path) -> CampaignData:
    path = Path(campaign_dir)
    raw = read_rows(path / "campaign.csv")
    keys = ("rtt_scale", "tlo_scale", "rtt_max_s", "t_lo_max_s", "thr_star_s")
    rows = [{**{k: num(r.get(k)) for k in keys}, "edge": 1.0 if (r.get("thr_star_edge") or "").strip() else 0.0}
            for r in raw]
    fit_path = path / "fit.json"
    fit = load_json(fit_path) if fit_path.is_file() else None
    if fit is not None and not isinstance(fit.get("points", []), list):
        raise PlotError(f"{fit_path}: field points must be a list (value {fit.get('points')!r})")
    if not rows and fit is None:
        raise PlotError(f"{path}: no campaign results to plot (campaign.csv has no rows, no fit.json)")
    return CampaignData(path, rows, fit)


def fig_fit(camp: CampaignData, out_dir: Path, *, pdf: bool) -> Written | None:
    pts = camp.fit_points()
    if not pts:
        return None
    fit = camp.fit or {}
    with styled():
        fig, ax = new_figure(6.2, 5.8)
        actual = np.array([float(p["thr_star_s"]) for p in pts])
        pred = np.array([float(p["predicted_s"]) for p in pts])
        split = np.array([point_set(p) for p in pts])
        lo = float(min(actual.min(), pred.min()))
        hi = float(max(actual.max(), pred.max()))
        pad = 0.08 * (hi - lo or hi or 1.0)
        lims = (max(0.0, lo - pad), hi + pad)
        ax.plot(lims, lims, color="0.3", linestyle="--", linewidth=1.2, label="y = x (perfect estimate)")
        for name, marker, face, idx in (("train", "o", "black", 0), ("val", "^", "white", 2)):
            m = split == name
            if m.any():
                n = int(m.sum())
                ax.plot(actual[m], pred[m], linestyle="none", marker=marker, markersize=8, color=series(idx)["color"],
                        markerfacecolor=face if name == "train" else "white", markeredgewidth=1.4,
                        label=f"{'training' if name == 'train' else 'validation'} ({n} point{'' if n == 1 else 's'})")
        ax.set_xlim(*lims)
        ax.set_ylim(*lims)
        ax.set_aspect("equal")
        ax.set_xlabel("measured optimal threshold Thr* (s)")
        ax.set_ylabel("estimate Thr_hat = α RTT_max + β Tlo_max (s)")
        ax.set_title("Estimated against measured optimal threshold")
        lines = []
        for key, sym in (("alpha", "α"), ("beta", "β")):
            v, ci = fit.get(key), fit.get(f"{key}_ci95")
            if finite(v):
                txt = f"{sym} = {v:.3f}"
                if isinstance(ci, list) and len(ci) == 2 and all(finite(c) for c in ci):
                    txt += f" (95 % CI {ci[0]:.3f} to {ci[1]:.3f})"
                lines.append(txt)
        r2 = [f"{name} {fit[k]:.3f}" for k, name in (("r2_train", "train"), ("r2_val", "val")) if finite(fit.get(k))]
        if r2:
            lines.append("R²: " + ", ".join(r2))
        rmse = [f"{name} {1000 * fit[k]:.1f} ms" for k, name in (("rmse_train_s", "train"), ("rmse_val_s", "val"))
                if finite(fit.get(k))]
        if rmse:
            lines.append("RMSE: " + ", ".join(rmse))
        if lines:
            note(ax, "\n".join(lines), loc="lower right")
        ax.legend(loc="upper left")
        return save(fig, out_dir, "campaign_fit", "Estimated against measured optimal threshold Thr*", pdf=pdf)


def _grouped(ax: Any, rows: list[dict[str, float]], x_key: str, group_key: str, group_name: str) -> None:
    groups: dict[float, list[dict[str, float]]] = defaultdict(list)
    for r in rows:
        groups[r[group_key] if math.isfinite(r[group_key]) else math.nan].append(r)
    if len(groups) > 8:  # too many levels to tell apart: one series
        groups = {math.nan: rows}
    for i, (level, rs) in enumerate(sorted(groups.items(), key=lambda kv: (math.isnan(kv[0]), kv[0]))):
        rs = sorted(rs, key=lambda r: r[x_key])
        x = np.array([r[x_key] for r in rs])
        y = np.array([r["thr_star_s"] for r in rs])
        label = f"{group_name} × {level:g}" if math.isfinite(level) else "all points"
        st = series(i)
        ax.plot(x, y, markersize=7, label=label, **st)
        ax.margins(x=0.06, y=0.08)
        edge = np.array([r.get("edge", 0.0) > 0 for r in rs])
        if edge.any():  # Thr* at the end of the swept range: the true optimum may lie beyond it
            ax.plot(x[edge], y[edge], linestyle="none", marker=st["marker"], markersize=11, color=st["color"],
                    markerfacecolor="white", markeredgewidth=1.5, zorder=3)


def fig_thr_star(camp: CampaignData, out_dir: Path, *, pdf: bool) -> Written | None:
    rows = [r for r in camp.rows if math.isfinite(r["thr_star_s"])]
    if not rows:
        return None
    missing = len(camp.rows) - len(rows)
    with styled():
        fig, (ax_r, ax_t) = new_figure(10.0, 4.6, 1, 2, sharey=True)
        _grouped(ax_r, rows, "rtt_max_s", "tlo_scale", "Tlo scale")
        ax_r.set_xlabel("RTT_max, mean RTT of the slowest area (s)")
        ax_r.set_ylabel("optimal static threshold Thr* (s)")
        ax_r.set_title("Thr* against RTT_max")
        ax_r.legend(loc="upper left")
        _grouped(ax_t, rows, "t_lo_max_s", "rtt_scale", "RTT scale")
        ax_t.set_xlabel("Tlo_max, mean local solve time of the slowest area (s)")
        ax_t.set_title("Thr* against Tlo_max")
        ax_t.legend(loc="upper left")
        remarks = []
        if missing:
            remarks.append(f"{missing} level(s) without a converging threshold not shown")
        if any(r.get("edge", 0.0) > 0 for r in rows):
            remarks.append("large hollow marker: Thr* at the edge of the swept thresholds")
        if remarks:
            note(ax_t, "\n".join(remarks), loc="lower right")
        fig.suptitle("Optimal static threshold across impairment levels")
        return save(fig, out_dir, "campaign_thr_star", "Optimal threshold Thr* against RTT_max and Tlo_max", pdf=pdf)


def draw_campaign(camp: CampaignData, out_dir: Path, *, pdf: bool = False) -> list[Written]:
    out = []
    for fn in (fig_fit, fig_thr_star):
        w = fn(camp, out_dir, pdf=pdf)
        if w is not None:
            out.append(w)
    return out


def campaign_tables(camp: CampaignData) -> str:
    parts = []
    if camp.rows:
        lines = ["| RTT scale | Tlo scale | RTT_max (s) | Tlo_max (s) | Thr* (s) |", "| --- | --- | --- | --- | --- |"]
        for r in camp.rows:
            cells = [f"{r[k]:g}" if math.isfinite(r[k]) else "-" for k in ("rtt_scale", "tlo_scale")]
            cells += [f"{r[k]:.4f}" if math.isfinite(r[k]) else "-" for k in ("rtt_max_s", "t_lo_max_s")]
            cells.append(f"{r['thr_star_s']:g}" if math.isfinite(r["thr_star_s"]) else "none converged")
            lines.append("| " + " | ".join(cells) + " |")
        parts.append("\n".join(lines))
    fit = camp.fit
    if fit:
        lines = ["| fit | value |", "| --- | --- |"]
        for key in ("alpha", "beta", "r2_train", "r2_val"):
            if finite(fit.get(key)):
                ci = fit.get(f"{key}_ci95")
                extra = f" (95 % CI {ci[0]:.3f} to {ci[1]:.3f})" if isinstance(ci, list) and len(ci) == 2 and all(
                    finite(c) for c in ci) else ""
                lines.append(f"| {key} | {fit[key]:.4f}{extra} |")
        for key in ("rmse_train_s", "rmse_val_s"):
            if finite(fit.get(key)):
                lines.append(f"| {key.replace('_s', '')} (ms) | {1000 * fit[key]:.2f} |")
        for key in ("n_train", "n_val"):
            if finite(fit.get(key)):
                lines.append(f"| {key} | {int(fit[key])} |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts)
