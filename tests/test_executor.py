"""Sweeps on a Dask cluster (extods[cluster]): the same files as the local pool, resumable, clear errors."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from extods.cli.main import main
from extods.experiments.executor import parse_executor, write_run_folder
from extods.experiments.runs import ExperimentError

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "configs" / "ieee123_5area.toml"
LTE = ROOT / "configs" / "impairments" / "paper-lte.toml"
# fields that hold wall-clock time (the only ones allowed to differ between two executions of a run)
WALL_CLOCK_FIELDS = {"wall_time_s"}


def sweep_args(out: Path) -> list[str]:
    # modelled compute (the impairment's model) and a constant Tcc: every virtual time is reproducible
    return ["sweep", "--config", str(DEFAULT), "--impairment", str(LTE), "--thresholds", "0.10,0.30",
            "--reps", "1", "--max-iter", "30", "--tcc-s", "0.001", "--out", str(out), "--quiet", "--no-plots"]


def strip_wall_clock(value):
    if isinstance(value, dict):
        return {k: strip_wall_clock(v) for k, v in value.items() if k not in WALL_CLOCK_FIELDS}
    if isinstance(value, list):
        return [strip_wall_clock(v) for v in value]
    return value


def folder_contents(folder: Path) -> dict[str, object]:
    """Every file of a result folder, JSON without wall-clock fields, text with the folder's own path neutral."""
    out: dict[str, object] = {}
    for path in sorted(folder.rglob("*")):
        if not path.is_file():
            continue
        rel = path.relative_to(folder).as_posix()
        text = path.read_text(encoding="utf-8")
        if path.suffix == ".json":
            out[rel] = strip_wall_clock(json.loads(text))
        else:
            out[rel] = text.replace(str(folder), "DIR").replace(folder.name, "DIR")
    return out


def test_parse_executor() -> None:
    assert parse_executor("local").kind == "local" and parse_executor(None).kind == "local"
    pytest.importorskip("distributed")
    spec = parse_executor("dask://127.0.0.1:8786")
    assert (spec.kind, spec.address, spec.return_files) == ("dask", "tcp://127.0.0.1:8786", False)
    assert parse_executor("dask://[::1]:8786?return=files").address == "tcp://[::1]:8786"
    assert parse_executor("dask://h:1?return=files").return_files
    for bad in ("dask://host", "ray://h:1", "dask://h:1?return=all", "dask://h:1?x=1", "dask://h:port"):
        with pytest.raises(ExperimentError, match="--executor"):
            parse_executor(bad)


def test_write_run_folder_refuses_paths_outside(tmp_path) -> None:
    write_run_folder(tmp_path / "run", {"summary.json": b"{}", "sub/a.csv": b"x"})
    assert (tmp_path / "run" / "sub" / "a.csv").read_bytes() == b"x"
    with pytest.raises(ExperimentError, match="outside its run folder"):
        write_run_folder(tmp_path / "run", {"../evil": b""})


def test_dask_without_distributed_is_one_line(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    assert main([*sweep_args(tmp_path / "x"), "--executor", "dask://127.0.0.1:8786"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "extods[cluster]" in err and "distributed" in err
    assert not (tmp_path / "x" / "runs").exists()


@pytest.mark.slow
def test_sweep_on_a_local_dask_cluster_matches_the_local_pool(tmp_path, monkeypatch, capsys) -> None:
    distributed = pytest.importorskip("distributed")
    local = tmp_path / "local"
    assert main([*sweep_args(local), "--jobs", "2"]) == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        address = cluster.scheduler_address.replace("tcp://", "dask://")
        shared, returned = tmp_path / "shared", tmp_path / "returned"
        assert main([*sweep_args(shared), "--executor", address]) == 0
        assert main([*sweep_args(returned), "--executor", address + "?return=files"]) == 0
        expected = folder_contents(local)
        assert len([k for k in expected if k.endswith("summary.json")]) == 4  # 3 runs + the sweep's
        assert folder_contents(shared) == expected
        assert folder_contents(returned) == expected

        # resuming on the cluster: nothing is sent again, the files stay as they are
        stamps = {p: p.stat().st_mtime_ns for p in shared.rglob("summary.json") if "runs" in p.parts}
        capsys.readouterr()
        args = [a for a in sweep_args(shared) if a != "--quiet"]
        assert main([*args, "--executor", address]) == 0
        assert "3 reused" in capsys.readouterr().err
        assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
        # a half-written run is redone there, and comes out the same
        (returned / "runs/thr-0.300/rep-1/summary.json").unlink()
        assert main([*sweep_args(returned), "--executor", address + "?return=files"]) == 0
        assert folder_contents(returned) == expected
