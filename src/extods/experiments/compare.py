"""A comparison of threshold policies under one impairment, with paired seeds.

Folder layout (DIR = the comparison's folder)::

    DIR/runs/<policy-slug>/rep-N/   one run per policy and repetition (slug: static:0.20 -> static-0.20)
    DIR/compare.csv                 one row per run (the columns of sweep.csv)
    DIR/compare_summary.json        per policy statistics, in the order given; reduction_percent
    DIR/report.md

``reduction_percent`` compares the last policy with the first: ``100 * (T_first - T_last) / T_first``
(mean total times), so ``--policies static:0.20,dynamic`` gives how much faster dynamic is.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from extods.experiments.common import areas_of, base_seed, group_stats, run_columns, run_row, write_csv
from extods.experiments.executor import ExecutorSpec, execute_tasks
from extods.experiments.report import figures_section, fmt, md_table, pm, write_text
from extods.experiments.runs import ExperimentError, PolicyChoice, RunResult, RunTask, file_digest
from extods.experiments.stats import reduction_percent
from extods.results.writer import write_json

__all__ = ["CompareSpec", "aggregate_compare", "plan_compare", "run_compare"]


@dataclass(frozen=True)
class CompareSpec:
    config_path: Path
    policies: tuple[PolicyChoice, ...]
    reps: int = 5
    impairment_path: Path | None = None
    base_seed: int | None = None
    mode: str = "sim"
    max_iter: int | None = None
    tcc_s: float | None = None
    compute: str = "auto"
    admm: tuple[str, ...] = ()  # ADMM methods to cross with the policies (empty: the config's)
    algorithms: tuple[str, ...] = ()  # coordination schemes to cross with them (empty: the config's)


def plan_compare(spec: CompareSpec, out_dir: Path, *, base_seed: int) -> list[RunTask]:
    """Every policy times every repetition; repetition r (0-based) runs with seed base_seed + r."""
    if spec.reps < 1:
        raise ExperimentError(f"--reps must be >= 1, got {spec.reps}")
    if not spec.policies:
        raise ExperimentError("--policies: no policy given")
    if spec.mode not in ("sim", "live"):
        raise ExperimentError(f"--mode must be sim or live, got {spec.mode!r}")
    if spec.mode == "live" and (spec.max_iter is not None or spec.tcc_s is not None):
        raise ExperimentError("--mode live runs the case as configured: --max-iter and --tcc-s are for simulation")
    out_dir = Path(out_dir).resolve()
    config = Path(spec.config_path).resolve()
    imp = Path(spec.impairment_path).resolve() if spec.impairment_path is not None else None
    digests = (file_digest(config), file_digest(imp))
    tasks = []
    for alg, admm, policy in [(g, m, p) for g in (spec.algorithms or (None,)) for m in (spec.admm or (None,))
                              for p in spec.policies]:
        for r in range(spec.reps):
            parts = [policy.slug, *(x for x in (alg, admm) if x is not None), f"rep-{r + 1}"]
            label = "runs/" + "/".join(parts)
            thr = dict(policy.params).get("threshold_s") if policy.name == "static" else None
            tasks.append(RunTask(
                run_dir=str(out_dir / label), label=label, policy=policy, seed=base_seed + r, rep=r + 1,
                config_path=str(config), impairment_path=None if imp is None else str(imp),
                max_iter=spec.max_iter, tcc_s=spec.tcc_s, compute=spec.compute, mode=spec.mode,
                threshold_s=None if thr is None else float(thr), digests=digests, admm=admm, algorithm=alg,
            ))
    return tasks


def aggregate_compare(spec: CompareSpec, results: Sequence[RunResult], *, base_seed: int) -> dict[str, Any]:
    """compare_summary.json from the runs' results."""
    areas = areas_of(results)
    policies = []
    for alg, admm, p in [(g, m, p) for g in (spec.algorithms or (None,)) for m in (spec.admm or (None,))
                         for p in spec.policies]:
        group = [r for r in results if r.task.policy.slug == p.slug and r.task.admm == admm
                 and r.task.algorithm == alg]
        done = [r.summary.get("algorithm") for r in group if r.summary is not None]
        policies.append({"policy": p.spec, "slug": p.slug, "name": p.name, "admm": admm,
                         "algorithm": alg if alg is not None else (done[0] if done else None),
                         "params": {k: v for k, v in p.params}, **group_stats(group, spec.reps, areas)})
    first, last = policies[0], policies[-1]
    return {
        "kind": "comparison",
        "mode": spec.mode,
        "config": str(Path(spec.config_path).resolve()),
        "impairment": None if spec.impairment_path is None else str(Path(spec.impairment_path).resolve()),
        "reps": spec.reps,
        "base_seed": base_seed,
        "seeds": [base_seed + r for r in range(spec.reps)],
        "max_iter": spec.max_iter,
        "areas": areas,
        "policies": policies,
        "reduction_percent": reduction_percent(first["total_time_s_mean"], last["total_time_s_mean"])
        if len(policies) > 1 else None,
        "reduction_of": [last["policy"], first["policy"]] if len(policies) > 1 else None,
        "failed_runs": [r.task.label for r in results if r.summary is None],
    }


def _report(out_dir: Path, s: dict[str, Any]) -> str:
    lines = [f"# Policy comparison {out_dir.name}", ""]
    lines.append(f"- case config: `{s['config']}`")
    lines.append(f"- impairment: `{s['impairment']}`")
    lines.append(f"- mode {s['mode']}, {s['reps']} repetition(s) per policy, seeds {', '.join(map(str, s['seeds']))}")
    if s["reduction_percent"] is not None:
        last, first = s["reduction_of"]
        lines.append(f"- **{last} vs {first}: total time {fmt(s['reduction_percent'], 2)} % lower**")
    if s["failed_runs"]:
        lines.append(f"- runs that failed (rerun the command to retry): {', '.join(s['failed_runs'])}")
    lines += ["", "## Per policy (mean ± sample std over repetitions)", ""]
    headers = ["policy", "converged", "iterations", "T (s)", "mean T(k) (s)",
               *[f"LU{a} (%)" for a in s["areas"]], "max residual"]
    rows = [[f"`{p['policy']}`" + (f" [{p['admm']}]" if p.get("admm") else "")
             + (f" [{p['algorithm']}]" if p.get("algorithm") else ""), f"{p['converged_reps']}/{s['reps']}",
             pm(p["iterations_mean"], p["iterations_std"], 1),
             pm(p["total_time_s_mean"], p["total_time_s_std"], 2), fmt(p["mean_t_k_s_mean"], 3),
             *[fmt(v, 1) for v in p["lu_percent_mean"]], fmt(p["max_residual_mean"], 6)] for p in s["policies"]]
    lines.append(md_table(headers, rows))
    lines += ["", figures_section(out_dir)]
    return "\n".join(lines).rstrip() + "\n"


def run_compare(spec: CompareSpec, out_dir: str | Path, *, jobs: int = 1, quiet: bool = False,
                executor: ExecutorSpec | None = None) -> dict[str, Any]:
    """Plan, run (resuming), aggregate and write a comparison; returns compare_summary.json's content."""

    out = Path(out_dir)
    seed0 = base_seed(spec.config_path, spec.base_seed)
    tasks = plan_compare(spec, out, base_seed=seed0)
    results = execute_tasks(tasks, root=out.resolve(), jobs=jobs, label="compare", quiet=quiet, executor=executor)
    summary = aggregate_compare(spec, results, base_seed=seed0)
    out.mkdir(parents=True, exist_ok=True)
    areas = summary["areas"]
    write_csv(out / "compare.csv", run_columns(areas, first=("threshold_s", "policy")),
              [run_row(r, out.resolve(), areas) for r in results])
    write_json(out / "compare_summary.json", summary)
    write_text(out / "report.md", _report(out, summary))
    return summary
