"""Bad input is refused at start-up in one line with exit status 2, and no error path leaves a result behind.

Each case runs the real command (the cli's main in this process, or the coordinator as its own process where
it binds a socket) on a small case, and checks the three things a user sees: the exit status, one line on
stderr naming what is wrong, and no half-written result (no header-only CSV, no summary of nothing).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from extods.cli.coordinator import main as coordinator_main
from extods.cli.main import main
from test_live import dump_toml

ROOT = Path(__file__).resolve().parents[1]
SMARTDS = ROOT / "configs" / "smartds_4area.toml"
RESULT_FILES = ("iterations.csv", "area_iterations.csv", "periods.csv", "summary.json", "operation_summary.json")


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def smartds_config(tmp_path: Path, name: str = "case.toml", **sections: dict) -> Path:
    """The SMART-DS case as a config in tmp_path (feeder path absolute), with sections merged in."""
    data = tomllib.loads(SMARTDS.read_text(encoding="utf-8"))
    data["feeder"] = str((SMARTDS.parent / data["feeder"]).resolve())
    for key, value in sections.items():
        data.setdefault(key, {}).update(value)
    path = tmp_path / name
    path.write_text(dump_toml(data), encoding="utf-8")
    return path


def assert_nothing_written(folder: Path) -> None:
    left = [name for name in RESULT_FILES if (folder / name).exists()]
    assert not left, f"{left} left in {folder}"


# -- feeder files ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def nan_feeder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    data = json.loads((ROOT / "feeders" / "smartds.json").read_text(encoding="utf-8"))
    data["loads"][3]["kw"][0] = float("nan")  # json writes it as NaN, which Python's json reads back
    path = tmp_path_factory.mktemp("feeders") / "nan.json"
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


def test_a_feeder_with_a_nan_load_is_refused_in_one_line(nan_feeder, tmp_path, capsys):
    out = tmp_path / "pf.csv"
    assert main(["powerflow", "--feeder", str(nan_feeder), "--out", str(out)]) == 2
    line = one_line(capsys.readouterr().err)
    assert str(nan_feeder) in line and "loads.3.kw.0" in line and "nan" in line
    assert not out.exists()
    assert main(["sim", "--feeder", str(nan_feeder), "--out", str(tmp_path / "sim")]) == 2
    assert "loads.3.kw.0" in one_line(capsys.readouterr().err)
    assert not (tmp_path / "sim").exists()


def test_a_binary_feeder_file_is_refused_in_one_line(tmp_path, capsys):
    binary = tmp_path / "feeder.json"
    binary.write_bytes(bytes(range(256)) * 8)
    assert main(["powerflow", "--feeder", str(binary), "--out", str(tmp_path / "pf.csv")]) == 2
    line = one_line(capsys.readouterr().err)
    assert str(binary) in line and "not UTF-8" in line
    assert not (tmp_path / "pf.csv").exists()


# -- --out that cannot be written ---------------------------------------------------------------------
@pytest.mark.parametrize("command", [["sim", "--config", str(SMARTDS)], ["centralized", "--config", str(SMARTDS)],
                                     ["operate", "--config", str(SMARTDS), "--periods", "1", "--no-plots"]])
def test_out_on_a_file_or_under_proc_is_refused_before_any_work(command, tmp_path, capsys):
    a_file = tmp_path / "a-file"
    a_file.write_text("keep me\n")
    for out, reason in ((a_file, "not a folder"), (Path("/proc/extods-test/run"), "cannot write"),
                        (a_file / "sub", "cannot write")):
        assert main([*command, "--out", str(out)]) == 2
        line = one_line(capsys.readouterr().err)
        assert f"--out {out}" in line and reason in line, line
    assert a_file.read_text() == "keep me\n"


def test_powerflow_out_under_proc_or_on_a_folder_is_refused(tmp_path, capsys):
    for out, reason in ((Path("/proc/extods-test.csv"), "cannot write"), (tmp_path, "is a folder")):
        assert main(["powerflow", "--config", str(SMARTDS), "--out", str(out)]) == 2
        line = one_line(capsys.readouterr().err)
        assert f"--out {out}" in line and reason in line, line


# -- profiles, checked at start-up ----------------------------------------------------------------------
@pytest.mark.parametrize(("rows", "message"), [
    ("0,1.0\n1,1.0\n2,-0.5\n", "row 4, column 'pvs': a PV multiplier must be >= 0 (value -0.5)"),
    ("0,1.0\n1,1.0\n3,1.0\n", "no row for period 2"),
])
def test_bad_profile_rows_are_refused_before_period_0(rows, message, tmp_path, capsys):
    profile = tmp_path / "day.csv"
    profile.write_text("period,pvs\n" + rows, encoding="utf-8")
    config = smartds_config(tmp_path, operation={"profiles": {"precedence": ["csv"], "csv": str(profile)}})
    out = tmp_path / "day"
    assert main(["operate", "--config", str(config), "--periods", "3", "--out", str(out), "--no-plots"]) == 2
    captured = capsys.readouterr()
    line = one_line(captured.err)
    assert str(profile) in line and message in line, line
    assert "period   0" not in captured.out  # refused before the first period, not at the third
    assert_nothing_written(out)


# -- flags that cannot apply -----------------------------------------------------------------------------
def test_a_deadline_above_the_period_is_refused(tmp_path, capsys):
    out = tmp_path / "day"
    assert main(["operate", "--config", str(SMARTDS), "--periods", "1", "--period", "60s", "--deadline-s", "90",
                 "--out", str(out)]) == 2
    line = one_line(capsys.readouterr().err)
    assert "--deadline-s 90" in line and "above the period (60 s)" in line
    assert not out.exists()
    config = smartds_config(tmp_path, operation={"deadline_s": 1200.0})
    assert main(["operate", "--config", str(config), "--periods", "1", "--out", str(out)]) == 2
    assert "[operation] deadline_s 1200: above the period (900 s)" in one_line(capsys.readouterr().err)
    assert not out.exists()


def test_coordinator_refuses_continuous_operation_flags_without_serve(tmp_path, capsys):
    out = tmp_path / "run"
    assert coordinator_main(["--config", str(SMARTDS), "--key-dir", str(tmp_path), "--periods", "3",
                             "--replay", "--out", str(out)]) == 2
    line = one_line(capsys.readouterr().err)
    assert "--periods, --replay" in line and "--serve" in line
    assert coordinator_main(["--config", str(SMARTDS), "--key-dir", str(tmp_path), "--serve", "--deadline-s",
                             "1000", "--out", str(out)]) == 2
    assert "above the period (900 s)" in one_line(capsys.readouterr().err)
    assert not out.exists()


# -- a day or a run that ends before its first result -------------------------------------------------
@pytest.fixture(scope="module")
def lonely_case(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The SMART-DS case with a short registration timeout, and its keys: a coordinator no agent joins."""
    tmp = tmp_path_factory.mktemp("lonely")
    config = smartds_config(tmp, network={"register_timeout_s": 0.5, "port": 0})
    assert main(["keys", "--config", str(config), "--out", str(tmp / "keys")]) == 0
    return config, tmp / "keys"


def _coordinator(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "extods.cli.coordinator", "--quiet", "--host", "127.0.0.1", *args],
                          capture_output=True, text=True, timeout=300, check=False)


def test_a_serve_day_with_no_finished_period_ends_with_one_line(lonely_case, tmp_path):
    config, keys = lonely_case
    out = tmp_path / "day"
    res = _coordinator("--config", str(config), "--key-dir", str(keys), "--serve", "--replay", "--out", str(out))
    assert res.returncode == 1, res.stderr
    line = one_line(res.stderr)
    assert "before its first period finished" in line and "registration_timeout" in line and "area(s) 1" in line
    summary = json.loads((out / "operation_summary.json").read_text())
    assert summary["status"] == "registration_timeout" and summary["periods_run"] == 0
    assert not any((out / name).exists() for name in ("periods.csv", "iterations.csv", "area_iterations.csv"))
    assert not (out / "figures").exists() and not (out / "report.md").exists()


def test_a_run_nobody_joined_leaves_no_header_only_csv(lonely_case, tmp_path):
    config, keys = lonely_case
    out = tmp_path / "run"
    res = _coordinator("--config", str(config), "--key-dir", str(keys), "--out", str(out))
    assert res.returncode == 1, res.stderr
    assert json.loads((out / "summary.json").read_text())["status"] == "registration_timeout"
    assert not (out / "iterations.csv").exists() and not (out / "area_iterations.csv").exists()


def test_an_operate_day_with_no_finished_period_ends_with_one_line(tmp_path, capsys):
    """``extods operate`` closes its day with the same function as --serve: no period, one line, exit 1."""
    from extods.cli.operate_cmds import end_of_day

    summary = {"status": "aborted", "periods_run": 0, "message": "period 0: OSError: disk full\nmore"}
    assert end_of_day(summary, tmp_path, "extods operate") == 1
    captured = capsys.readouterr()
    line = one_line(captured.err)
    assert line.startswith("extods operate: error: the day ended before its first period finished (aborted: "
                           "period 0: OSError: disk full)") and captured.out == ""


def test_an_os_error_met_late_is_one_line_and_exit_2(tmp_path, capsys):
    """What only the operating system can tell late (here: a file where extods plot puts its figures folder) is
    one line naming the path, exit status 2, not a traceback."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "iterations.csv").write_text("k,threshold_s,d_k_s,t_cc_s,t_k_s,primal_residual,dual_residual,objective\n"
                                        "0,0.2,0.01,0.001,0.011,1e-2,1e-2,0.5\n1,0.2,0.01,0.001,0.011,1e-3,1e-3,0.5\n")
    (run / "figures").write_text("")
    assert main(["plot", str(run)]) == 2
    assert str(run / "figures") in one_line(capsys.readouterr().err)
    assert not (run / "report.md").exists()


@pytest.mark.parametrize(("flags", "message"), [
    (["--mode", "live", "--compare-cold"], "--compare-cold: --mode sim only"),
    (["--mode", "live", "--tcc-s", "0.01"], "--tcc-s: --mode sim only"),
    (["--cold", "--compare-cold"], "--compare-cold with --cold"),
])
def test_operate_flags_that_cannot_apply_together_are_refused(flags, message, tmp_path, capsys):
    out = tmp_path / "day"
    assert main(["operate", "--config", str(SMARTDS), "--periods", "1", *flags, "--out", str(out)]) == 2
    assert message in one_line(capsys.readouterr().err)
    assert not out.exists()
