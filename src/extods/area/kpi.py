"""Radio KPIs of the agent's modem: a command's JSON parsed into RSRP, RSRQ, SINR, RSSI, RAT and cell id.

``extods-agent --kpi-cmd "CMD"`` runs CMD every ``--kpi-interval`` seconds in a thread of its own (never on
the event loop, with a timeout), and every LocalUpdate carries the latest values it got (docs/protocol.md,
LocalUpdate ``kpi``). The parsing of ModemManager's JSON is built in::

    mmcli -m 0 --signal-get --output-json   # {"modem": {"signal": {"lte": {"rsrp": "-98.00", "rsrq": ..,
                                            #   "snr": .., "rssi": ..}, "5g": {..}, "umts": {..}, ...}}}
    mmcli -m 0 --output-json                # {"modem": {"generic": {"access-technologies": ["lte"], ..}}}
    mmcli -m 0 --location-get --output-json # {"modem": {"location": {"3gpp": {"cid": "01A2D001", ..}}}}

A command may print several JSON documents one after another (``sh -c 'mmcli ... ; mmcli ...'``); they are
merged. ModemManager writes ``"--"`` for a value it does not have: that KPI is then absent, never a guess.
ModemManager reports the LTE/5G signal-to-noise ratio as ``snr``; it goes to ``sinr_db`` (with ``sinr`` if a
command names it so). Anything else a command prints as top-level keys ``rsrp_dbm``, ``rsrq_db``,
``sinr_db``, ``rssi_dbm``, ``rat``, ``cell_id`` is taken as it is.

Standard library only: the agent's light install has it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import shlex
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from extods.wire.body import MAX_KPI_TEXT
from extods.wire.messages import RADIO_KPI_FIELDS

__all__ = ["KPI_FIELDS", "KpiPoller", "kpi_from_json", "parse_kpi_output"]

log = logging.getLogger("extods.agent.kpi")

#: the KPIs, in the order of area_iterations.csv's columns: name -> kind (float or str)
KPI_FIELDS = RADIO_KPI_FIELDS
# ModemManager's signal sections, the newest radio first: the first that has a value gives it
_SIGNAL_SECTIONS = ("5g", "lte", "umts", "gsm", "cdma1x", "evdo")
_SIGNAL_KEYS = {"rsrp_dbm": ("rsrp",), "rsrq_db": ("rsrq",), "sinr_db": ("sinr", "snr"), "rssi_dbm": ("rssi",)}
MAX_TEXT = MAX_KPI_TEXT  # characters of a RAT or cell id


def _number(value: Any) -> float | None:
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None  # "--" and the like: not known
    return x if math.isfinite(x) else None


def _text(value: Any) -> str | None:
    if isinstance(value, list):
        value = ",".join(str(v) for v in value if str(v) not in ("", "--"))
    if value is None or isinstance(value, dict):
        return None
    text = str(value).strip()
    return text[:MAX_TEXT] if text and text != "--" else None


def kpi_from_json(doc: Mapping[str, Any]) -> dict[str, float | str]:
    """The KPIs one JSON document says (ModemManager's shapes, or the KPI names at the top level)."""
    out: dict[str, float | str] = {}
    for name, kind in KPI_FIELDS.items():  # the plain form first: a script that prints the names
        value = _number(doc.get(name)) if kind is float else _text(doc.get(name))
        if value is not None:
            out[name] = value
    modem = doc.get("modem") if isinstance(doc.get("modem"), dict) else {}
    signal = modem.get("signal") if isinstance(modem.get("signal"), dict) else {}
    for name, keys in _SIGNAL_KEYS.items():
        for section in _SIGNAL_SECTIONS:
            values = signal.get(section) if isinstance(signal.get(section), dict) else {}
            found = next((v for v in (_number(values.get(k)) for k in keys) if v is not None), None)
            if found is not None:
                out.setdefault(name, found)
                break
    generic = modem.get("generic") if isinstance(modem.get("generic"), dict) else {}
    rat = _text(generic.get("access-technologies"))
    if rat is not None:
        out.setdefault("rat", rat)
    location = modem.get("location") if isinstance(modem.get("location"), dict) else {}
    gpp = location.get("3gpp") if isinstance(location.get("3gpp"), dict) else {}
    cell = _text(gpp.get("cid"))
    if cell is not None:
        out.setdefault("cell_id", cell)
    return out


def parse_kpi_output(text: str) -> dict[str, float | str]:
    """The KPIs of a command's whole output: one or more JSON documents, merged (a later one adds keys)."""
    decoder = json.JSONDecoder()
    out: dict[str, float | str] = {}
    i, n = 0, len(text)
    while True:
        while i < n and text[i].isspace():
            i += 1
        if i >= n:
            break
        doc, i = decoder.raw_decode(text, i)  # ValueError: not JSON (the caller logs it)
        if isinstance(doc, dict):
            for key, value in kpi_from_json(doc).items():
                out.setdefault(key, value)
    return out


def _run_with_timeout(argv: list[str], timeout_s: float) -> tuple[int, str, str]:
    """Run ``argv`` in a session of its own; on timeout the whole session is killed (a shell's children too,
    which would otherwise hold the pipes open) and TimeoutExpired raised."""
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(OSError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise
    return proc.returncode, stdout, stderr


class KpiPoller:
    """Runs the KPI command every ``interval_s`` in a daemon thread; :meth:`latest` is what it got last.

    The command runs with a timeout (``timeout_s``, default the interval), so a hanging modem tool is
    killed and never holds anything up; a failure (exit status, timeout, not JSON) is logged at most once
    a minute (``log_every_s``) and keeps the last good values. :meth:`latest` takes a lock for a copy and
    never waits for the command.
    """

    def __init__(self, command: str, *, interval_s: float = 5.0, timeout_s: float | None = None,
                 log_every_s: float = 60.0, warn: Callable[[str], None] | None = None) -> None:
        if interval_s <= 0:
            raise ValueError(f"--kpi-interval {interval_s}: must be > 0")
        self.argv = shlex.split(command)
        if not self.argv:
            raise ValueError("--kpi-cmd: an empty command")
        self.interval_s = interval_s
        self.timeout_s = interval_s if timeout_s is None else timeout_s
        self.log_every_s = log_every_s
        self.warn = warn or log.warning
        self.polls = 0
        self.failures = 0
        self._latest: dict[str, float | str] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._logged_at = -math.inf
        self._thread = threading.Thread(target=self._run, name="kpi", daemon=True)

    def start(self) -> KpiPoller:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()

    def latest(self) -> tuple[tuple[str, float | str], ...]:
        """The newest KPIs as (name, value) pairs in KPI_FIELDS order (empty before the first good answer)."""
        with self._lock:
            return tuple((k, self._latest[k]) for k in KPI_FIELDS if k in self._latest)

    def poll_once(self) -> None:
        """Run the command once and keep what it says (a failure is counted and maybe logged)."""
        self.polls += 1
        try:
            returncode, stdout, stderr = _run_with_timeout(self.argv, self.timeout_s)
            if returncode != 0:
                raise RuntimeError(f"exit status {returncode}: {stderr.strip()[:200]}")
            values = parse_kpi_output(stdout)
        except subprocess.TimeoutExpired:
            self._failed(f"no answer within {self.timeout_s:g} s (killed)")
            return
        except (OSError, RuntimeError, ValueError) as exc:
            self._failed(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
            return
        with self._lock:
            self._latest = values

    def _failed(self, why: str) -> None:
        self.failures += 1
        now = time.monotonic()
        if now - self._logged_at >= self.log_every_s:
            self._logged_at = now
            self.warn(f"--kpi-cmd {shlex.join(self.argv)}: {why} ({self.failures} failures so far; "
                      f"the last good values are kept)")

    def _run(self) -> None:
        while not self._stop.is_set():
            started = time.monotonic()
            self.poll_once()
            self._stop.wait(max(0.0, self.interval_s - (time.monotonic() - started)))
