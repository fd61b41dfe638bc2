"""Run an OpenDSS master file headless, up to the snapshot an OPF needs.

A master written for the OpenDSS GUI shows reports in an editor (``Show``), draws (``Plot``,
``Visualize``), writes CSV files (``Export``) and opens them (``FileEdit``), and often ends with a study
(a yearly ``Solve mode=yearly``, a fault study ``Solve mode=direct`` after ``New Fault``). The importer
and the OpenDSS reference solution run the master's own commands one by one instead of ``Compile``, so
that:

- report, plot and editor commands of the master are not run (the engine also has its editor and forms
  switched off, for files the master redirects to);
- the snapshot is the state at the master's last snapshot ``Solve`` before its first study ``Solve``
  (time series, fault, harmonics...); when no snapshot solve precedes the study, the commands up to the
  study. The mode is set back to snapshot afterwards, so loads are at their base kW (times LoadMult).

Only the master is split into commands; every file it redirects to is run by the engine itself. The
engine's working folder (``cd``, OpenDSS's DataPath) is the master's folder, so relative paths in the
master resolve as OpenDSS resolves them; the process's own working directory is left alone.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: master commands that only report, draw or open files: never run
SKIPPED_VERBS = ("show", "plot", "export", "fileedit", "visualize", "dump", "cktlosses", "summary")
_MODE = re.compile(r"\bmode\s*=\s*([A-Za-z0-9]+)", re.IGNORECASE)


@dataclass
class SnapshotScript:
    """The master's commands to run for the snapshot, and what was left out (for the record)."""

    folder: Path
    commands: list[str]
    skipped: list[str] = field(default_factory=list)
    study: str | None = None  # the first study Solve, where the snapshot part ends


def _is_snapshot_mode(mode: str) -> bool:
    mode = mode.lower()
    return mode in ("s", "snap") or (len(mode) >= 2 and "snapshot".startswith(mode))


def _verb(line: str) -> str:
    word = re.split(r"[\s=]", line, maxsplit=1)[0]
    return word.lower()


def _strip_block_comments(text: str) -> list[str]:
    """Lines of ``text`` without ``/* ... */`` blocks (OpenDSS opens a block at a line starting with /*)."""
    out: list[str] = []
    in_block = False
    for raw in text.splitlines():
        line = raw.strip()
        if in_block:
            if "*/" in line:
                in_block = False
            continue
        if line.startswith("/*"):
            in_block = "*/" not in line[2:]
            continue
        out.append(line)
    return out


def snapshot_script(master: Path) -> SnapshotScript:
    """Split ``master`` into the commands that build its snapshot (see the module docstring)."""
    text = master.read_text(encoding="utf-8", errors="replace")
    lines = [ln for ln in _strip_block_comments(text) if ln and not ln.startswith(("!", "//"))]
    mode = "snapshot"
    last_snapshot_solve: int | None = None
    study_at: int | None = None
    for i, line in enumerate(lines):
        verb = _verb(line)
        m = _MODE.search(line)
        if verb == "set" and m:
            mode = m.group(1)
        if verb == "solve":
            this_mode = m.group(1) if m else mode
            if _is_snapshot_mode(this_mode):
                last_snapshot_solve = i
            else:
                study_at = i
                break
    if study_at is None:
        end = len(lines)
    elif last_snapshot_solve is not None:
        end = last_snapshot_solve + 1
    else:
        end = study_at
    commands, skipped = [], []
    for line in lines[:end]:
        (skipped if _verb(line) in SKIPPED_VERBS else commands).append(line)
    skipped += lines[end:]
    return SnapshotScript(
        folder=master.resolve().parent,
        commands=commands,
        skipped=skipped,
        study=lines[study_at] if study_at is not None else None,
    )


def run_snapshot(dss: Any, master: Path, run: Callable[[str], None]) -> SnapshotScript:
    """Run ``master``'s snapshot commands in ``dss`` through ``run(cmd)``; leaves the mode at snapshot."""
    script = snapshot_script(master)
    dss.Basic.AllowChangeDir(False)  # `cd` then moves only OpenDSS's own folder, not the process's
    dss.Basic.AllowEditor(False)
    dss.Basic.AllowForms(False)
    run(f'cd "{script.folder}"')
    for cmd in script.commands:
        run(cmd)
    run("Set mode=snapshot")
    return script
