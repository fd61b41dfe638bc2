"""Where the runs of a sweep, campaign or comparison execute: the local pool or a Dask cluster (``execute_tasks``).

``--executor local`` (the default) runs them in this process or a process pool of workers that each keep
the prepared cases of ``extods.experiments.runs``.
``--executor dask://HOST:PORT`` sends every run that is not finished yet to the Dask scheduler at
HOST:PORT (package ``distributed``, the ``extods[cluster]`` extra). Planning, resuming (finished
folders are re-read on the client, never sent), aggregation and the summary files stay on the
client, so the results are the same files as with the local pool.

Two ways the run folders come back:

- ``dask://HOST:PORT`` (default, shared filesystem): a worker writes the run folder where the task
  says, the absolute path under the client's ``--out``; the workers must see the results folder
  and the case files (config, feeder, impairment) at the same absolute paths as the client.
- ``dask://HOST:PORT?return=files``: a worker runs into a temporary folder of its own and returns
  the folder's files (bytes) with the result; the client writes them into the run folder
  (``summary.json`` last, so an interrupted write is redone on resume). The workers need the case
  files at the client's paths, but no shared results folder.

A worker process runs one extods run at a time (a lock): its threads share the prepared-case and
impairment caches of ``extods.experiments.runs``; give workers one thread each and scale with
processes (``dask worker --nworkers N --nthreads 1``).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import shutil
import tempfile
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal, TextIO
from urllib.parse import parse_qs, urlsplit

from extods.experiments import runs
from extods.experiments.progress import RunsBar
from extods.experiments.runs import (
    ExperimentError,
    RunResult,
    RunTask,
    check_existing,
    worker_init,
)

__all__ = ["CLUSTER_EXTRA_HINT", "ExecutorSpec", "execute_tasks", "parse_executor", "run_on_dask"]

CLUSTER_EXTRA_HINT = "pip install 'extods[cluster]'"
SUMMARY = "summary.json"


@dataclass(frozen=True)
class ExecutorSpec:
    """A parsed ``--executor``: ``local``, or a Dask scheduler address and how folders come back."""

    kind: Literal["local", "dask"] = "local"
    address: str | None = None  # tcp://HOST:PORT for distributed.Client
    return_files: bool = False
    text: str = "local"


LOCAL = ExecutorSpec()


def _require_distributed(text: str) -> None:
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise ExperimentError(f"--executor {text}: the 'distributed' package is not installed "
                              f"({CLUSTER_EXTRA_HINT})") from None


def parse_executor(text: str | None) -> ExecutorSpec:
    """``local`` or ``dask://HOST:PORT[?return=files|shared]``; ExperimentError (one line) otherwise."""
    if text is None or text.strip() == "local":
        return LOCAL
    text = text.strip()
    usage = "expected local or dask://HOST:PORT (optionally ?return=files)"
    if not text.startswith("dask://"):
        raise ExperimentError(f"--executor {text!r}: {usage}")
    parts = urlsplit(text)
    try:
        port = parts.port
    except ValueError:
        port = None
    if not parts.hostname or port is None or parts.path not in ("", "/"):
        raise ExperimentError(f"--executor {text!r}: {usage}")
    query = parse_qs(parts.query, keep_blank_values=True)
    unknown = sorted(set(query) - {"return"})
    if unknown:
        raise ExperimentError(f"--executor {text!r}: unknown option {unknown[0]!r} ({usage})")
    mode = query.get("return", ["shared"])
    if len(mode) != 1 or mode[0] not in ("files", "shared"):
        raise ExperimentError(f"--executor {text!r}: return must be files or shared (value {mode!r})")
    _require_distributed(text)
    host = f"[{parts.hostname}]" if ":" in parts.hostname else parts.hostname
    return ExecutorSpec("dask", f"tcp://{host}:{port}", mode[0] == "files", text)


# -- on a worker ----------------------------------------------------------------------------------

_RUN_LOCK = threading.Lock()
_INITIALISED = False


def _safe_relative(path: str) -> bool:
    p = Path(path)
    return not p.is_absolute() and ".." not in p.parts and p.parts != ()


def dask_run(task: RunTask, return_files: bool) -> tuple[RunResult, dict[str, bytes] | None]:
    """One run on a Dask worker: into the task's folder, or into a temporary one whose files return."""
    global _INITIALISED
    with _RUN_LOCK:
        if not _INITIALISED:
            runs.worker_init()
            _INITIALISED = True
        if not return_files:
            return runs.run_task(task), None
        with tempfile.TemporaryDirectory(prefix="extods-run-") as tmp:
            local = replace(task, run_dir=str(Path(tmp) / "run"))
            result = runs.run_task(local)
            root = Path(local.run_dir)
            files = {p.relative_to(root).as_posix(): p.read_bytes()
                     for p in sorted(root.rglob("*")) if p.is_file()} if root.is_dir() else {}
        result.task = task
        return result, files


# -- on the client --------------------------------------------------------------------------------


def write_run_folder(run_dir: str | Path, files: dict[str, bytes]) -> None:
    """Replace ``run_dir`` by these files; summary.json last (a folder without it is redone on resume)."""
    run_dir = Path(run_dir)
    for name in files:
        if not _safe_relative(name):
            raise ExperimentError(f"{run_dir}: a worker returned a file outside its run folder: {name!r}")
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    for name in sorted(files, key=lambda n: (n == SUMMARY, n)):
        path = run_dir / name
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part")
        tmp.write_bytes(files[name])
        tmp.replace(path)


def run_on_dask(spec: ExecutorSpec, pending: Sequence[tuple[int, RunTask]],
                finish: Callable[[int, RunResult], None]) -> None:
    """Submit every pending task to the scheduler and hand each result to ``finish`` as it arrives."""
    from distributed import Client, as_completed

    try:
        client = Client(spec.address, timeout=30, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ExperimentError(f"--executor {spec.text}: cannot reach the Dask scheduler at {spec.address} "
                              f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else 'no answer'})"
                              ) from None
    futures: dict[Any, int] = {}
    try:
        for i, task in pending:
            fut = client.submit(dask_run, task, spec.return_files, pure=False, key=f"extods-run-{task.label}-{i}")
            futures[fut] = i
        tasks = dict(pending)
        for fut in as_completed(list(futures), loop=client.loop):
            i = futures[fut]
            try:
                result, files = fut.result()
            except Exception as exc:  # the worker died or the task could not be shipped: a failed run
                msg = f"{type(exc).__name__}: {exc}".splitlines()[0]
                result, files = RunResult(tasks[i], None, error=f"on the Dask cluster: {msg}"), None
            if files is not None:
                write_run_folder(tasks[i].run_dir, files)
            finish(i, result)
    except BaseException:
        for fut in futures:
            fut.cancel()
        raise
    finally:
        client.close()


def execute_tasks(tasks: Sequence[RunTask], *, root: Path, jobs: int = 1, label: str = "runs",
                  quiet: bool = False, stream: TextIO | None = None,
                  on_result: Callable[[RunResult], None] | None = None,
                  executor: ExecutorSpec | None = None) -> list[RunResult]:
    """Run every task not finished yet; the results in the order of ``tasks``.

    ``jobs`` > 1 runs sim tasks in that many worker processes (spawned: nothing of this process's
    state is inherited) and live tasks in that many threads (each waits on its own ``extods run``).
    ``executor`` (an ``ExecutorSpec``, None = local) can send the runs
    to a Dask cluster instead; ``jobs`` then does not apply (the cluster's workers decide).
    """
    if jobs < 1:
        raise ExperimentError(f"--jobs must be >= 1, got {jobs}")
    labels = [t.label for t in tasks]
    if len(set(labels)) != len(labels):
        raise ExperimentError("two runs of the experiment share a folder")
    results: dict[int, RunResult] = {}
    pending: list[int] = []
    for i, task in enumerate(tasks):
        summary = check_existing(task, root)
        if summary is not None:
            results[i] = RunResult(task, summary, reused=True)
        else:
            pending.append(i)
    progress = RunsBar(label, len(tasks), done=len(tasks) - len(pending), stream=stream, quiet=quiet)

    def finish(i: int, result: RunResult) -> None:
        results[i] = result
        progress.advance(result.error is None)
        if on_result is not None:
            on_result(result)

    try:
        if executor is not None and executor.kind == "dask":
            run_on_dask(executor, [(i, tasks[i]) for i in pending], finish)
        elif jobs == 1 or len(pending) <= 1:
            for i in pending:
                finish(i, runs.run_task(tasks[i]))
        else:
            live = all(tasks[i].mode == "live" for i in pending)
            pool: cf.Executor
            if live:
                pool = cf.ThreadPoolExecutor(max_workers=jobs)
            else:
                pool = cf.ProcessPoolExecutor(max_workers=min(jobs, len(pending)),
                                              mp_context=multiprocessing.get_context("spawn"),
                                              initializer=worker_init)
            with pool:
                futures = {pool.submit(runs.run_task, tasks[i]): i for i in pending}
                try:
                    for fut in cf.as_completed(futures):
                        finish(futures[fut], fut.result())
                except BaseException:
                    for fut in futures:
                        fut.cancel()
                    raise
    finally:
        progress.close()
    return [results[i] for i in range(len(tasks)) if i in results]
