"""The coordinator's phases, who enters each, and the transitions allowed between them (h11's table style).

``CoordinatorMachine.phase`` is always a ``Phase``; the machine changes it only through ``enter``, which
refuses a transition the table does not list (a bug, never a protocol event: it raises). A ``Phase`` is
a ``str`` enum, so ``phase == "iterating"`` and the JSON / log strings are what they always were.

| phase | entered by | when |
|---|---|---|
| ``idle`` | the machine | built, before ``start`` |
| ``registering`` | the driver | ``start``: handshakes, configuration, clock probes |
| ``iterating`` | the machine / a session | registered (snapshot), or the period's data applied (period) |
| ``between`` | the period session | registration complete, a period ended, the measurements are in |
| ``measuring`` | the driver (period session) | ``PeriodSession.request_measurements`` |
| ``period_data`` | the driver (period session) | ``PeriodSession.begin_period`` |
| ``finishing`` | the machine | a solve ended (or a period's deadline passed): the setpoints go out, acked |
| ``done`` | the machine / the driver | every setpoint acked, registration timed out, or ``close`` |
"""

from __future__ import annotations

from enum import StrEnum


class Phase(StrEnum):
    """One phase of the coordinator machine (the table in the module docstring)."""

    IDLE = "idle"
    REGISTERING = "registering"
    BETWEEN = "between"
    MEASURING = "measuring"
    PERIOD_DATA = "period_data"
    ITERATING = "iterating"
    FINISHING = "finishing"
    DONE = "done"


TRANSITIONS: dict[Phase, frozenset[Phase]] = {
    Phase.IDLE: frozenset({Phase.REGISTERING}),
    Phase.REGISTERING: frozenset({Phase.ITERATING, Phase.BETWEEN, Phase.DONE}),
    Phase.BETWEEN: frozenset({Phase.MEASURING, Phase.PERIOD_DATA, Phase.DONE}),
    Phase.MEASURING: frozenset({Phase.BETWEEN, Phase.DONE}),
    Phase.PERIOD_DATA: frozenset({Phase.ITERATING, Phase.FINISHING, Phase.DONE}),
    Phase.ITERATING: frozenset({Phase.FINISHING, Phase.DONE}),
    Phase.FINISHING: frozenset({Phase.BETWEEN, Phase.DONE}),
    Phase.DONE: frozenset(),
}


class PhaseError(RuntimeError):
    """A transition the table does not allow (a bug in a session or a driver calling at the wrong time)."""


def check_transition(current: Phase, new: Phase) -> Phase:
    """``new`` if the table allows ``current -> new``; else ``PhaseError``."""
    if new not in TRANSITIONS[current]:
        raise PhaseError(f"coordinator phase {current.value} -> {new.value} is not allowed")
    return new
