"""Many runs, each in its own folder: planning, resuming, running them in worker processes, progress.

A :class:`RunTask` says everything one run needs (case config, policy, impairment and its scales,
seed, folder). :func:`extods.experiments.executor.execute_tasks` skips every task whose folder already holds a complete
``summary.json`` (re-reading it), clears and redoes half-written folders, and runs the rest: in this
process for ``jobs=1``, otherwise in a ``ProcessPoolExecutor`` whose workers each prepare a case once
and keep it for all their runs (preparing is the expensive part of a short run). Live runs start
``extods run`` in a subprocess per run and read its ``summary.json``.

Every run folder also holds ``task.json``, the task that made it: resuming with a different setup
(another impairment, seed, policy or changed config file) is refused instead of mixing results.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from extods.case.config import load_config, with_admm_method, with_algorithm
from extods.case.prepared import prepare_case
from extods.errors import ExtodsError
from extods.impairment import load_impairment
from extods.policy import make_policy, parse_policy_spec
from extods.results.writer import write_json
from extods.sim.runner import Simulation

__all__ = [
    "SUMMARY_KEYS",
    "ExperimentError",
    "PolicyChoice",
    "RunResult",
    "RunTask",
    "file_digest",
    "parse_policies",
    "read_complete_summary",
]

SUMMARY_KEYS = ("status", "converged", "iterations", "total_time_s", "areas")
TASK_FILE = "task.json"


class ExperimentError(ExtodsError, ValueError):
    """An experiment that cannot run as asked; the message is one line (the CLI prints it, exit 2)."""


# -- policies -------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PolicyChoice:
    """A validated policy: the spec as given, its registered name and typed parameters."""

    spec: str
    name: str
    params: tuple[tuple[str, Any], ...] = ()

    def make(self):  # -> ThresholdPolicy (a fresh one per run: policies keep state)
        return make_policy(self.name, **dict(self.params))

    def cli_spec(self) -> str:
        """The spec with every parameter spelled out, for the ``--policy`` of a subprocess."""
        if not self.params:
            return self.name
        return self.name + ":" + ",".join(f"{k}={v}" for k, v in self.params)

    @property
    def slug(self) -> str:
        """A folder name: the spec with everything but letters, digits, ``.`` and ``-`` as ``-``."""
        out = "".join(c if c.isalnum() or c in ".-" else "-" for c in self.spec.strip())
        while "--" in out:
            out = out.replace("--", "-")
        return out.strip("-") or self.name

    @classmethod
    def parse(cls, spec: str, *, base_dirs: Sequence[Path] = ()) -> PolicyChoice:
        """Parse and check one spec (ExperimentError, one line, otherwise).

        A relative ``fit_file`` is looked up in the working folder, then in each of ``base_dirs``
        (the case config's folder), and stored as an absolute path.
        """

        try:
            name, params = parse_policy_spec(spec)
            if params.get("fit_file"):
                params["fit_file"] = str(_find_file(str(params["fit_file"]), base_dirs))
            make_policy(name, **params)  # refuses bad values now rather than in a worker
        except (ValueError, TypeError) as exc:
            raise ExperimentError(f"policy {spec.strip()!r}: {exc}") from None
        return cls(spec.strip(), name, tuple(params.items()))


def _find_file(path: str, base_dirs: Sequence[Path]) -> Path:
    p = Path(path)
    if p.is_absolute() or p.exists():
        return p.resolve()
    for base in base_dirs:
        if (base / p).exists():
            return (base / p).resolve()
    return p.resolve()


def parse_policies(text: str, *, base_dirs: Sequence[Path] = ()) -> list[PolicyChoice]:
    """``"wait-all,static:0.20,dynamic:thr0=0.2,batch=5"`` -> policies.

    Commas separate policies and also a spec's parameters: a piece that is ``KEY=VALUE`` belongs to
    the policy before it. Folder names (slugs) must differ.
    """
    pieces = [p.strip() for p in text.split(",")]
    specs: list[str] = []
    for piece in pieces:
        if not piece:
            raise ExperimentError(f"--policies {text!r}: empty policy")
        if "=" in piece and ":" not in piece.split("=", 1)[0] and specs:
            specs[-1] += "," + piece
        else:
            specs.append(piece)
    out = [PolicyChoice.parse(s, base_dirs=base_dirs) for s in specs]
    slugs = [p.slug for p in out]
    for s in slugs:
        if slugs.count(s) > 1:
            raise ExperimentError(f"--policies {text!r}: policy {s!r} is listed twice")
    return out


# -- tasks ----------------------------------------------------------------------------------------


def file_digest(path: str | Path | None) -> str | None:
    """sha256 of a file's bytes (None for no file): a changed config or impairment is a changed setup."""
    if path is None:
        return None
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError as exc:
        raise ExperimentError(f"{path}: cannot read ({exc.strerror})") from None


@dataclass(frozen=True)
class RunTask:
    """One run: the case config, the policy, the impairment (scaled), the seed and the run's folder."""

    run_dir: str  # absolute
    label: str  # the folder relative to the experiment folder, e.g. "runs/thr-0.200/rep-1"
    policy: PolicyChoice
    seed: int
    rep: int  # 1-based repetition number
    config_path: str  # absolute
    impairment_path: str | None = None  # absolute
    rtt_scale: float = 1.0
    tlo_scale: float = 1.0
    max_iter: int | None = None  # None: the config's
    tcc_s: float | None = None  # None: measured Tcc (sim)
    compute: str = "auto"  # sim: Tlo measured, modelled, or modelled when the impairment gives a model
    mode: str = "sim"
    threshold_s: float | None = None  # for a static threshold of a sweep
    admm: str | None = None  # --admm METHOD over the config's [admm] method (None: the config's)
    algorithm: str | None = None  # --algorithm NAME over the config's [dopf] algorithm (None: the config's)
    digests: tuple[str | None, str | None] = field(default=(None, None), compare=False)

    def identity(self) -> dict[str, Any]:
        """What must match for an existing run folder to count as this run (stored in task.json)."""
        return {
            "mode": self.mode,
            "policy": {"name": self.policy.name, **{k: v for k, v in self.policy.params}},
            "seed": self.seed,
            "config": self.config_path,
            "config_sha256": self.digests[0],
            "impairment": self.impairment_path,
            "impairment_sha256": self.digests[1],
            "rtt_scale": self.rtt_scale,
            "tlo_scale": self.tlo_scale,
            "max_iter": self.max_iter,
            "tcc_s": self.tcc_s,
            "compute": self.compute,
            **({"admm": self.admm} if self.admm is not None else {}),
            **({"algorithm": self.algorithm} if self.algorithm is not None else {}),
        }


@dataclass
class RunResult:
    """A task and what came of it: its summary (as on disk), or the error that stopped it."""

    task: RunTask
    summary: dict[str, Any] | None
    reused: bool = False
    error: str | None = None
    wall_s: float = 0.0


def read_complete_summary(run_dir: str | Path) -> dict[str, Any] | None:
    """The folder's summary.json if it is complete (valid JSON with the result keys), else None."""
    path = Path(run_dir) / "summary.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(data, dict) or any(k not in data for k in SUMMARY_KEYS):
        return None
    return data


def _stored_identity(run_dir: Path) -> dict[str, Any] | None:
    try:
        data = json.loads((run_dir / TASK_FILE).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return data.get("identity") if isinstance(data, dict) else None


def _mismatch(stored: dict[str, Any], wanted: dict[str, Any]) -> str | None:
    for key, value in wanted.items():
        if key in stored and stored[key] != value and not _same_number(stored[key], value):
            return f"{key} {stored[key]!r} (this run: {value!r})"
    return None


def _same_number(a: Any, b: Any) -> bool:
    try:
        return math.isclose(float(a), float(b), rel_tol=1e-12, abs_tol=1e-15)
    except (TypeError, ValueError):
        return False


def check_existing(task: RunTask, root: Path) -> dict[str, Any] | None:
    """The complete summary of a finished run of ``task``; None when it must run.

    ExperimentError when the folder holds a finished run of a different setup.
    """
    run_dir = Path(task.run_dir)
    summary = read_complete_summary(run_dir)
    if summary is None:
        return None
    stored = _stored_identity(run_dir)
    if stored is not None:
        diff = _mismatch(stored, task.identity())
        if diff is not None:
            raise ExperimentError(f"{root / task.label}: finished with another setup: {diff}; "
                                  "use another --out or delete that folder")
    return summary


# -- running one task -----------------------------------------------------------------------------

_CASES: dict[tuple[str, int | None, str | None], Any] = {}
_IMPAIRMENTS: dict[tuple[str, float, float], Any] = {}


def _case_for(task: RunTask):  # -> PreparedCase
    key = (task.config_path, task.max_iter, task.admm, task.algorithm)
    case = _CASES.get(key)
    if case is None:
        cfg = load_config(task.config_path)
        if task.admm is not None:
            cfg = with_admm_method(cfg, task.admm)
        if task.algorithm is not None:
            cfg = with_algorithm(cfg, task.algorithm)
        if task.max_iter is not None:
            cfg.admm.max_iter = task.max_iter
            cfg.aladin.max_iter = task.max_iter
        case = prepare_case(cfg)
        _CASES[key] = case
    return case


def _impairment_for(task: RunTask):  # -> Impairment | None
    if task.impairment_path is None:
        return None
    key = (task.impairment_path, task.rtt_scale, task.tlo_scale)
    imp = _IMPAIRMENTS.get(key)
    if imp is None:
        imp = load_impairment(task.impairment_path)
        if task.rtt_scale != 1.0 or task.tlo_scale != 1.0:
            imp = imp.scaled(task.rtt_scale, task.tlo_scale)
        _IMPAIRMENTS[key] = imp
    imp.reset()  # link loss states and counters persist between runs otherwise
    return imp


def _prepare_folder(task: RunTask) -> Path:
    run_dir = Path(task.run_dir)
    if run_dir.exists():
        shutil.rmtree(run_dir)  # a half-written run: start it again from nothing
    run_dir.mkdir(parents=True)

    write_json(run_dir / TASK_FILE, {"label": task.label, "rep": task.rep, "threshold_s": task.threshold_s,
                                     "policy_spec": task.policy.spec, "identity": task.identity()})
    return run_dir


def _run_sim(task: RunTask, run_dir: Path) -> None:
    case = _case_for(task)
    Simulation(case, task.policy.make(), _impairment_for(task), seed=task.seed, compute=task.compute,
               tcc_s=task.tcc_s).run(run_dir)


def _run_live(task: RunTask, run_dir: Path) -> None:
    cmd = [sys.executable, "-m", "extods.cli.main", "run", "--config", task.config_path,
           "--policy", task.policy.cli_spec(), "--seed", str(task.seed), "--out", str(run_dir), "--quiet",
           "--exit-with-parent", str(os.getpid())]  # a killed experiment leaves no run (and no agent) behind
    if task.admm is not None:
        cmd += ["--admm", task.admm]
    if task.algorithm is not None:
        cmd += ["--algorithm", task.algorithm]
    if task.impairment_path is not None:
        cmd += ["--impairment", task.impairment_path]
    with open(run_dir / "extods-run.log", "w", encoding="utf-8") as log:
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=False)
    if proc.returncode not in (0, 1) or read_complete_summary(run_dir) is None:
        tail = (run_dir / "extods-run.log").read_text(encoding="utf-8", errors="replace").strip().splitlines()
        last = tail[-1] if tail else "no output"
        raise RuntimeError(f"extods run exited with status {proc.returncode}: {last}")


def run_task(task: RunTask) -> RunResult:
    """Run one task into its (cleared) folder; never raises for a failed run (the error is returned)."""
    start = time.perf_counter()
    try:
        run_dir = _prepare_folder(task)
        if task.mode == "live":
            _run_live(task, run_dir)
        else:
            _run_sim(task, run_dir)
        summary = read_complete_summary(run_dir)
        if summary is None:
            raise RuntimeError("the run wrote no complete summary.json")
        return RunResult(task, summary, wall_s=time.perf_counter() - start)
    except Exception as exc:  # one broken run must not end a sweep of hundreds
        msg = f"{type(exc).__name__}: {exc}".splitlines()[0]
        with contextlib.suppress(OSError):
            Path(task.run_dir, "error.txt").write_text(msg + "\n", encoding="utf-8")
        return RunResult(task, None, error=msg, wall_s=time.perf_counter() - start)


def worker_init() -> None:
    """Each worker process: one BLAS thread (the machine's cores are the pool's), quiet solvers."""
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except Exception:
        pass


# -- many tasks -----------------------------------------------------------------------------------
