"""Progress from ``rich``: drawn on a terminal (a real pseudo-terminal here), never into a log or a pipe."""

from __future__ import annotations

import io
import os
import pty
import select
import subprocess
import sys
from pathlib import Path

from extods.experiments.progress import RunsBar

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "configs" / "ieee123_5area.toml"
LTE = ROOT / "configs" / "impairments" / "paper-lte.toml"


def sweep_cmd(out: Path) -> list[str]:
    return [sys.executable, "-m", "extods.cli.main", "sweep", "--config", str(DEFAULT), "--impairment", str(LTE),
            "--thresholds", "0.30", "--reps", "1", "--max-iter", "20", "--tcc-s", "0.001", "--out", str(out),
            "--no-plots"]


def sim_cmd(out: Path) -> list[str]:
    return [sys.executable, "-m", "extods.cli.main", "sim", "--config", str(DEFAULT), "--impairment", str(LTE),
            "--threshold", "0.3", "--tcc-s", "0.001", "--out", str(out)]


def run_on_pty(cmd: list[str]) -> tuple[int, str]:
    """Run ``cmd`` with stdout and stderr on one pseudo-terminal; its exit status and all it wrote."""
    leader, follower = pty.openpty()
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=follower, stderr=follower, cwd=ROOT,
                            env={**os.environ, "COLUMNS": "160", "TERM": "xterm"})
    os.close(follower)
    chunks = []
    while True:
        ready, _, _ = select.select([leader], [], [], 1.0)
        if ready:
            try:
                data = os.read(leader, 65536)
            except OSError:  # the child closed the terminal
                break
            if not data:
                break
            chunks.append(data)
        elif proc.poll() is not None:
            break
    os.close(leader)
    return proc.wait(timeout=600), b"".join(chunks).decode(errors="replace")


def test_runs_bar_off_a_terminal_prints_one_line_at_the_start_and_one_at_the_end():
    stream = io.StringIO()
    bar = RunsBar("sweep", 4, done=1, stream=stream)
    bar.advance(True)
    bar.advance(False)
    bar.advance(True)
    bar.close()
    bar.close()  # a second close adds nothing
    lines = stream.getvalue().splitlines()
    assert lines[0] == "sweep: 1/4 runs, 1 reused"
    assert len(lines) == 2 and lines[1].startswith("sweep: 4/4 runs, 1 reused, 1 failed, done in ")
    quiet = io.StringIO()
    bar = RunsBar("sweep", 4, stream=quiet, quiet=True)
    bar.advance()
    bar.close()
    assert quiet.getvalue() == ""


def test_a_sweep_draws_a_bar_on_a_terminal_and_plain_lines_into_a_pipe(tmp_path):
    status, text = run_on_pty(sweep_cmd(tmp_path / "tty"))
    assert status == 0, text
    assert "\x1b[" in text  # rich drew (escape sequences: the bar is redrawn in place)
    assert "2/2" in text and "ETA" in text and "Thr*" in text, text
    piped = subprocess.run(sweep_cmd(tmp_path / "pipe"), capture_output=True, text=True, cwd=ROOT, timeout=600,
                           check=False)
    assert piped.returncode == 0, piped.stderr
    assert "\x1b[" not in piped.stderr + piped.stdout
    lines = piped.stderr.splitlines()
    assert lines[0] == "sweep: 0/2 runs" and lines[-1].startswith("sweep: 2/2 runs, done in "), piped.stderr


def test_a_run_draws_a_live_line_on_a_terminal_and_nothing_into_a_pipe(tmp_path):
    status, text = run_on_pty(sim_cmd(tmp_path / "tty"))
    assert status in (0, 1), text
    assert "sim k=" in text and "LU[" in text and "\x1b[" in text, text
    piped = subprocess.run(sim_cmd(tmp_path / "pipe"), capture_output=True, text=True, cwd=ROOT, timeout=600,
                           check=False)
    assert piped.returncode in (0, 1), piped.stderr
    assert "k=" not in piped.stderr + piped.stdout and "\x1b[" not in piped.stderr + piped.stdout
    quiet = run_on_pty([*sim_cmd(tmp_path / "quiet"), "--quiet"])
    assert "sim k=" not in quiet[1], quiet[1]
