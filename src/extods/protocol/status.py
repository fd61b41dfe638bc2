"""How a run (one solve, or a day of periods) ended: the status strings of summary.json, periods.csv and
operation_summary.json.

The strings are contracts (docs/results.md); ``RunStatus`` is a ``StrEnum``, so a member is that string
in JSON, CSV and f-strings, and compares equal to the string read back from a file.
"""

from __future__ import annotations

from enum import StrEnum


class RunStatus(StrEnum):
    # how one ADMM solve ended (RunOutcome.status: summary.json "status", periods.csv "status")
    CONVERGED = "converged"  # the stopping rule held in a fresh iteration (and the final audit agreed)
    MAX_ITER = "max_iter"  # [admm] max_iter iterations without converging
    REGISTRATION_TIMEOUT = "registration_timeout"  # an area had no ready agent in time
    IMPLAUSIBLE = "implausible"  # an area sent implausible updates [verify] implausible_limit times in a row
    INCONSISTENT = "inconsistent"  # the final audit disagreed with the agents' reports
    POLICY_ERROR = "policy_error"  # the threshold policy raised or returned a bad window
    DEADLINE = "deadline"  # an operating period's solve ran out of its time
    INFEASIBLE = "infeasible"  # the case (or an area's problem) has no feasible point: ended before iterating
    # how a whole run or day ended (summary.json / operation_summary.json "status")
    DONE = "done"  # every period ran
    STALLED = "stalled"  # the simulated day made no progress
    REGISTRATION_FAILED = "registration_failed"  # the day never started: no registration
    INTERRUPTED = "interrupted"  # a signal ended the run in order
    ABORTED = "aborted"  # an operating-system error ended the run
    INCOMPLETE = "incomplete"  # no outcome (the run did not get that far)
