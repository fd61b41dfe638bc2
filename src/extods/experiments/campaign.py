"""A campaign: one threshold sweep per (RTT scale, Tlo scale) of an impairment, for the Thr* regression.

Each sweep gives one point ``(RTT_max, Tlo_max, Thr*)``; ``extods fit`` fits
``Thr* ~ alpha RTT_max + beta Tlo_max`` to them. The grid file (TOML, read by pydantic; paths relative
to it) names the impairment, the scale levels and the thresholds of every sweep: a fixed list, or
``relative = true`` with ``offsets_s`` added to the expected delay ``D = E[RTT] + E[Tlo]`` of the
slowest area under the scaled impairment, so a fine grid sits around each sweep's optimum.

Folder layout::

    DIR/sweeps/rtt-1.00_tlo-1.00/   a whole sweep (runs/, sweep.csv, sweep_summary.json, report.md)
    DIR/campaign.csv                one row per sweep
    DIR/campaign_summary.json       the grid as used and the rows
    DIR/report.md

All runs of all sweeps go to one pool, so ``--jobs`` keeps every worker busy to the end.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from extods.case.config import ConfigError, load_config
from extods.errors.validation import load_toml_model
from extods.experiments.common import write_csv
from extods.experiments.executor import ExecutorSpec, execute_tasks
from extods.experiments.report import figures_section, fmt, md_table, write_text
from extods.experiments.runs import ExperimentError, RunResult, RunTask
from extods.experiments.sweep import SweepSpec, aggregate_sweep, parse_thresholds, plan_sweep, write_sweep
from extods.impairment import load_impairment
from extods.results.writer import write_json

__all__ = ["CAMPAIGN_COLUMNS", "CampaignGrid", "expected_d_max_s", "load_grid", "run_campaign", "sweep_folder"]

CAMPAIGN_COLUMNS = ("rtt_scale", "tlo_scale", "rtt_max_s", "t_lo_max_s", "thr_star_s", "sweep_dir",
                    "expected_d_max_s", "thr_min_s", "thr_max_s", "thr_star_edge", "converged_thresholds",
                    "thr_star_iterations_mean", "thr_star_total_time_s_mean")

class CampaignGrid(BaseModel):
    """The grid file of ``extods campaign`` (docs/experiments.md lists every key)."""

    model_config = ConfigDict(extra="forbid")

    description: str = ""
    impairment: str = Field(description="impairment TOML the scales apply to (relative to the grid file)")
    rtt_scales: list[float] = Field(min_length=1, description="factors on every link delay")
    tlo_scales: list[float] = Field(min_length=1, description="factors on every modelled compute time")
    thresholds: list[float] | None = Field(None, description="static thresholds (s) of every sweep")
    relative: bool = Field(False, description="thresholds = expected D of the slowest area + offsets_s")
    offsets_s: list[float] | None = Field(None, description="with relative = true: offsets (s) added to D")
    reps: int = Field(2, ge=1, description="repetitions per threshold (seeds seed .. seed + reps - 1)")
    seed: int | None = Field(None, description="base seed (default: the case config's)")
    baseline: bool = Field(False, description="also run the wait-all baseline in every sweep")
    max_iter: int | None = Field(None, ge=1, description="iteration cap for the sweeps' runs (default: the config's)")
    tcc_s: float | None = Field(None, gt=0, description="model Tcc as this constant (default: measured)")

    # set by load_grid
    source_path: Path | None = Field(None, exclude=True)

    @field_validator("rtt_scales", "tlo_scales")
    @classmethod
    def _scales(cls, values: list[float]) -> list[float]:
        for v in values:
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"every scale must be a finite number > 0, got {v!r}")
        if len(set(values)) != len(values):
            raise ValueError("a scale is listed twice")
        return values

    @model_validator(mode="after")
    def _check(self) -> CampaignGrid:
        if self.relative:
            if self.thresholds is not None:
                raise ValueError("give either thresholds or relative = true with offsets_s, not both")
            if not self.offsets_s:
                raise ValueError("relative = true needs offsets_s, a list of seconds added to the expected D")
        elif not self.thresholds:
            raise ValueError("give thresholds (a list of seconds) or relative = true with offsets_s")
        elif self.offsets_s is not None:
            raise ValueError("offsets_s goes with relative = true")
        return self

    def impairment_path(self) -> Path:
        p = Path(self.impairment)
        if p.is_absolute() or self.source_path is None:
            return p
        return self.source_path.resolve().parent / p


def load_grid(path: str | Path) -> CampaignGrid:
    """Read and check a grid file; ExperimentError with one line naming the file and field otherwise."""

    path = Path(path)
    grid = load_toml_model(path, CampaignGrid, ExperimentError)
    grid.source_path = path
    if not grid.impairment_path().is_file():
        raise ExperimentError(f"{path}: impairment: no file {grid.impairment_path()}")
    return grid


def sweep_folder(rtt_scale: float, tlo_scale: float) -> str:
    """``rtt-1.00_tlo-1.00``."""
    return f"rtt-{rtt_scale:.2f}_tlo-{tlo_scale:.2f}"


def expected_d_max_s(impairment: Any, areas: Sequence[int]) -> float:
    """The largest expected ``D = E[RTT] + E[Tlo]`` over the areas (schedules and loss left out)."""
    best = -math.inf
    for a in areas:
        t_lo = impairment.expected_t_lo_s(a)
        if t_lo is None:
            raise ExperimentError(f"relative thresholds need a modelled compute time; area {a} has none in "
                                  f"{impairment.source}")
        best = max(best, impairment.expected_rtt_s(a) + t_lo)
    return best


def _areas(config_path: Path) -> list[int]:
    try:
        cfg = load_config(config_path)
    except ConfigError as exc:
        raise ExperimentError(str(exc)) from None
    if cfg.partition.assignment:
        return sorted(set(cfg.partition.assignment.values()))
    return list(range(1, cfg.partition.areas + 1))


@dataclass(frozen=True)
class _Sweep:
    rtt_scale: float
    tlo_scale: float
    folder: str
    spec: SweepSpec
    expected_d_s: float


def plan_campaign(config_path: Path, grid: CampaignGrid) -> list[_Sweep]:
    """One sweep spec per (rtt_scale, tlo_scale), with its thresholds."""

    imp_path = grid.impairment_path()
    try:
        base = load_impairment(imp_path)
    except (OSError, ValueError) as exc:
        raise ExperimentError(str(exc).splitlines()[0]) from None
    areas = _areas(config_path)
    where = f"{grid.source_path}: thresholds"
    sweeps = []
    for rs in grid.rtt_scales:
        for ts in grid.tlo_scales:
            d_s = expected_d_max_s(base.scaled(rs, ts), areas) if grid.relative else math.nan
            if grid.relative:
                assert grid.offsets_s is not None
                raw = sorted({round(d_s + o, 3) for o in grid.offsets_s if d_s + o >= 0.001})
                thresholds = parse_thresholds(raw, where=f"{grid.source_path}: offsets_s")
            else:
                assert grid.thresholds is not None
                thresholds = parse_thresholds(grid.thresholds, where=where)
            spec = SweepSpec(
                config_path=config_path, thresholds_s=thresholds, reps=grid.reps, impairment_path=imp_path,
                baseline=grid.baseline, base_seed=grid.seed, rtt_scale=rs, tlo_scale=ts, max_iter=grid.max_iter,
                tcc_s=grid.tcc_s,
                extra={"campaign": {"rtt_scale": rs, "tlo_scale": ts,
                                    "expected_d_max_s": None if math.isnan(d_s) else d_s}},
            )
            sweeps.append(_Sweep(rs, ts, sweep_folder(rs, ts), spec, d_s))
    folders = [s.folder for s in sweeps]
    if len(set(folders)) != len(folders):
        raise ExperimentError(f"{grid.source_path}: two scale levels round to the same folder (2 decimals)")
    return sweeps


def _row(sw: _Sweep, summary: dict[str, Any]) -> dict[str, Any]:
    thr = summary["thr_star_s"]
    lo, hi = sw.spec.thresholds_s[0], sw.spec.thresholds_s[-1]
    edge = ""
    if thr is not None and len(sw.spec.thresholds_s) > 1:
        edge = "lowest" if thr == lo else "highest" if thr == hi else ""
    return {
        "rtt_scale": sw.rtt_scale,
        "tlo_scale": sw.tlo_scale,
        "rtt_max_s": summary["rtt_max_s"],
        "t_lo_max_s": summary["t_lo_max_s"],
        "thr_star_s": thr,
        "sweep_dir": f"sweeps/{sw.folder}",
        "expected_d_max_s": None if math.isnan(sw.expected_d_s) else round(sw.expected_d_s, 6),
        "thr_min_s": lo,
        "thr_max_s": hi,
        "thr_star_edge": edge,
        "converged_thresholds": sum(1 for x in summary["thresholds"] if x["converged_all"]),
        "thr_star_iterations_mean": summary["thr_star_iterations_mean"],
        "thr_star_total_time_s_mean": summary["thr_star_total_time_s_mean"],
    }


def _report(out_dir: Path, grid: CampaignGrid, config_path: Path, rows: list[dict[str, Any]]) -> str:
    lines = [f"# Campaign {out_dir.name}", ""]
    lines.append(f"- case config: `{config_path}`; grid: `{grid.source_path}`")
    lines.append(f"- impairment `{grid.impairment_path()}` scaled RTT x{grid.rtt_scales}, Tlo x{grid.tlo_scales}")
    thr_txt = (f"expected D of the slowest area + {grid.offsets_s} s" if grid.relative else f"{grid.thresholds} s")
    lines.append(f"- thresholds: {thr_txt}; {grid.reps} repetition(s)"
                 + (f"; at most {grid.max_iter} iterations per run" if grid.max_iter else ""))
    with_thr = [r for r in rows if r["thr_star_s"] is not None]
    lines.append(f"- {len(rows)} sweeps, {len(with_thr)} with a Thr*"
                 + (f"; {sum(1 for r in rows if r['thr_star_edge'])} with Thr* at the edge of their thresholds"
                    if any(r["thr_star_edge"] for r in rows) else ""))
    lines.append("- `extods fit` on this folder fits Thr* = alpha RTT_max + beta Tlo_max; the column "
                 "`paper` is the paper's 1.27 RTT_max + 0.92 Tlo_max for comparison")
    lines += ["", "## Sweeps", ""]
    headers = ["RTT x", "Tlo x", "RTT_max (ms)", "Tlo_max (ms)", "E[D] (ms)", "thresholds (s)", "Thr* (s)",
               "paper (s)", "iterations at Thr*"]
    table = []
    for r in rows:
        paper = (1.27 * r["rtt_max_s"] + 0.92 * r["t_lo_max_s"]
                 if r["rtt_max_s"] is not None and r["t_lo_max_s"] is not None else None)
        thr = fmt(r["thr_star_s"], 3) + (f" ({r['thr_star_edge']})" if r["thr_star_edge"] else "")
        table.append([f"{r['rtt_scale']:g}", f"{r['tlo_scale']:g}", fmt(r["rtt_max_s"], 1, scale=1000),
                      fmt(r["t_lo_max_s"], 1, scale=1000), fmt(r["expected_d_max_s"], 1, scale=1000),
                      f"{r['thr_min_s']:.3f}-{r['thr_max_s']:.3f}", thr, fmt(paper, 3),
                      fmt(r["thr_star_iterations_mean"], 1)])
    lines.append(md_table(headers, table))
    lines += ["", figures_section(out_dir)]
    return "\n".join(lines).rstrip() + "\n"


def run_campaign(config_path: str | Path, grid: CampaignGrid, out_dir: str | Path, *, jobs: int = 1,
                 quiet: bool = False, executor: ExecutorSpec | None = None) -> list[dict[str, Any]]:
    """Run (resuming) every sweep of the grid; write each sweep's files and the campaign's; the rows."""

    out = Path(out_dir)
    config = Path(config_path).resolve()
    sweeps = plan_campaign(config, grid)
    seed0 = grid.seed if grid.seed is not None else _config_seed(config)
    plans = [(sw, plan_sweep(sw.spec, out / "sweeps" / sw.folder, base_seed=seed0)) for sw in sweeps]
    # one pool for every run of every sweep; labels relative to the campaign folder
    by_dir: dict[str, RunResult] = {}
    flat = [replace(t, label=f"sweeps/{sw.folder}/{t.label}") for sw, ts in plans for t in ts]
    for r in execute_tasks(flat, root=out.resolve(), jobs=jobs, label="campaign", quiet=quiet, executor=executor):
        by_dir[r.task.run_dir] = r
    rows = []
    for sw, tasks in plans:
        results = [_relabel(by_dir[t.run_dir], t) for t in tasks if t.run_dir in by_dir]
        summary = aggregate_sweep(sw.spec, results, base_seed=seed0)
        write_sweep(out / "sweeps" / sw.folder, results, summary)
        rows.append(_row(sw, summary))
    write_csv(out / "campaign.csv", CAMPAIGN_COLUMNS, rows)
    write_json(out / "campaign_summary.json", {
        "kind": "campaign",
        "config": str(config),
        "grid": str(Path(grid.source_path).resolve()) if grid.source_path else None,
        "grid_settings": grid.model_dump(mode="json"),
        "impairment": str(grid.impairment_path().resolve()),
        "base_seed": seed0,
        "sweeps": rows,
    })
    write_text(out / "report.md", _report(out, grid, config, rows))
    return rows


def _relabel(result: RunResult, task: RunTask) -> RunResult:
    """The result with the sweep-relative task (its label as the sweep's own files show it)."""
    return RunResult(task, result.summary, reused=result.reused, error=result.error, wall_s=result.wall_s)


def _config_seed(config: Path) -> int:
    try:
        return load_config(config).seed
    except ConfigError as exc:
        raise ExperimentError(str(exc)) from None
