"""Starting and stopping local agent processes (``extods run``, the live bench and the live tests).

Each agent is an ordinary ``extods-agent`` process (``python -m extods.cli.agent``) in a session and
process group of its own, with its output in a log file. Stopping sends SIGTERM to the group, waits,
then SIGKILL. Reaping uses ``wait4``; its ``ru_maxrss`` is kept as ``peak_rss_kib`` but on Linux it
also counts the parent's pages at fork time, so an agent's own figure (VmHWM, which it prints when it
exits) is the one to quote.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO


def agent_command(
    area: int,
    coordinator: str,
    key_file: str | os.PathLike[str],
    *,
    impairment: str | os.PathLike[str] | None = None,
    setpoints_out: str | os.PathLike[str] | None = None,
    stay: bool = False,
    seed: int | None = None,
    hello_interval_s: float | None = None,
    silence_s: float | None = None,
    no_answer_log_s: float | None = None,
    impairment_origin_wall_s: float | None = None,
    exit_with_parent: bool = True,
    profile: str | os.PathLike[str] | None = None,
    max_datagram_bytes: int | None = None,
    python: str = sys.executable,
) -> list[str]:
    """The command line of one local ``extods-agent`` (``coordinator`` is ``HOST:PORT``).

    With ``exit_with_parent`` (the default) the agent exits when this process ends, however it ends
    (``--exit-with-parent PID``: Linux's parent-death signal, and a check of its parent once a second).
    """
    cmd = [python, "-m", "extods.cli.agent", "--area", str(area), "--coordinator", coordinator,
           "--key-file", str(key_file)]
    if impairment is not None:
        cmd += ["--impairment", str(impairment)]
    if setpoints_out is not None:
        cmd += ["--setpoints-out", str(setpoints_out)]
    if profile is not None:
        cmd += ["--profile", str(profile)]
    if stay:
        cmd.append("--stay")
    if seed is not None:
        cmd += ["--seed", str(seed)]
    if hello_interval_s is not None:
        cmd += ["--hello-interval", f"{hello_interval_s:g}"]
    if silence_s is not None:
        cmd += ["--silence", f"{silence_s:g}"]
    if no_answer_log_s is not None:
        cmd += ["--no-answer-log", f"{no_answer_log_s:g}"]
    if impairment_origin_wall_s is not None:
        cmd += ["--impairment-origin", f"{impairment_origin_wall_s:.6f}"]
    if max_datagram_bytes is not None:
        cmd += ["--max-datagram-bytes", str(max_datagram_bytes)]
    if exit_with_parent:
        cmd += ["--exit-with-parent", str(os.getpid())]
    return cmd


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def set_parent_death_signal(sig: int = signal.SIGTERM) -> bool:
    """Ask the kernel to send ``sig`` to this process when its parent dies (Linux ``prctl``); False elsewhere.

    The signal comes when the thread that started this process ends (for ``extods run``: its main
    thread, i.e. the process), also on SIGKILL. Check ``os.getppid()`` after calling this: a parent that
    died just before is not signalled.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def parent_alive(parent_pid: int) -> bool:
    """True while ``parent_pid`` is still this process's parent (an orphan is adopted by another process)."""
    return os.getppid() == parent_pid


@dataclass
class ChildProcess:
    """One child process in its own process group."""

    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path | None
    started_wall: float
    _log_file: IO[bytes] | None = None
    returncode: int | None = None
    peak_rss_kib: int | None = None
    ended_wall: float | None = None

    @property
    def pid(self) -> int:
        return self.popen.pid

    def _reaped(self, status: int, rusage: object) -> int:
        rc = os.waitstatus_to_exitcode(status)
        self.returncode = rc
        self.popen.returncode = rc  # we reaped it ourselves (wait4), so tell Popen
        self.peak_rss_kib = int(getattr(rusage, "ru_maxrss", 0)) or None  # KiB on Linux
        self.ended_wall = time.time()
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        return rc

    def poll(self) -> int | None:
        """The exit code once the process has ended (reaping it), else None."""
        if self.returncode is not None:
            return self.returncode
        try:
            pid, status, rusage = os.wait4(self.pid, os.WNOHANG)
        except ChildProcessError:  # reaped elsewhere
            self.returncode = self.popen.returncode if self.popen.returncode is not None else -1
            return self.returncode
        if pid == 0:
            return None
        return self._reaped(status, rusage)

    def wait(self, timeout_s: float) -> int | None:
        """Wait at most ``timeout_s`` for the end; the exit code or None."""
        deadline = time.monotonic() + timeout_s
        while True:
            rc = self.poll()
            if rc is not None or time.monotonic() >= deadline:
                return rc
            time.sleep(0.02)

    def signal_group(self, sig: int) -> None:
        if self.returncode is not None:
            return  # reaped: its process group id may already belong to someone else
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.pid, sig)

    def stop(self, grace_s: float = 3.0) -> int | None:
        """SIGTERM the process group, wait ``grace_s``, then SIGKILL it; returns the exit code."""
        if self.poll() is not None:
            return self.returncode
        self.signal_group(signal.SIGTERM)
        if self.wait(grace_s) is None:
            self.signal_group(signal.SIGKILL)
            self.wait(5.0)
        return self.returncode

    def kill(self) -> int | None:
        """SIGKILL the process group at once (a crash, as far as its peers can tell)."""
        self.signal_group(signal.SIGKILL)
        return self.wait(5.0)

    def log_text(self) -> str:
        if self.log_path is None or not self.log_path.exists():
            return ""
        return self.log_path.read_text(encoding="utf-8", errors="replace")


def spawn(cmd: Sequence[str], *, name: str, log_path: str | os.PathLike[str] | None = None,
          env: Mapping[str, str] | None = None, cwd: str | os.PathLike[str] | None = None) -> ChildProcess:
    """Start ``cmd`` in a new session (its own process group), output to ``log_path`` (or discarded)."""
    full_env = dict(os.environ if env is None else env)
    full_env.setdefault("PYTHONUNBUFFERED", "1")
    log_file: IO[bytes] | None = None
    path = Path(log_path) if log_path is not None else None
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        log_file = open(path, "wb")  # noqa: SIM115 (closed when the child is reaped)
    started = time.time()
    popen = subprocess.Popen(
        list(cmd),
        stdin=subprocess.DEVNULL,
        stdout=log_file if log_file is not None else subprocess.DEVNULL,
        stderr=subprocess.STDOUT,
        env=full_env,
        cwd=cwd,
        start_new_session=True,
    )
    return ChildProcess(name, popen, path, started, log_file)


@dataclass
class LocalAgents:
    """The agent processes one command started; ``stop_all`` ends every one of them."""

    children: dict[int, ChildProcess] = field(default_factory=dict)

    def start(self, area: int, cmd: Sequence[str], log_path: str | os.PathLike[str] | None = None) -> ChildProcess:
        old = self.children.get(area)
        if old is not None and old.poll() is None:
            raise RuntimeError(f"agent of area {area} is still running (pid {old.pid})")
        child = spawn(cmd, name=f"agent-{area}", log_path=log_path)
        self.children[area] = child
        return child

    def failed(self) -> list[tuple[int, int]]:
        """(area, exit code) of agents that ended with a non-zero code."""
        out = []
        for area, child in sorted(self.children.items()):
            rc = child.poll()
            if rc not in (None, 0):
                out.append((area, rc))
        return out

    def wait_all(self, timeout_s: float) -> bool:
        """Wait until every agent has ended (True) or ``timeout_s`` passed (False)."""
        deadline = time.monotonic() + timeout_s
        return all(child.wait(max(0.0, deadline - time.monotonic())) is not None for child in self.children.values())

    def stop_all(self, grace_s: float = 3.0, areas: Iterable[int] | None = None) -> None:
        chosen = [self.children[a] for a in (areas if areas is not None else list(self.children))]
        for child in chosen:
            if child.poll() is None:
                child.signal_group(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for child in chosen:
            if child.wait(max(0.0, deadline - time.monotonic())) is None:
                child.signal_group(signal.SIGKILL)
                child.wait(5.0)
