"""What ``extods-agent``'s single-area front end (``cli/agent.py``) and its ``--areas`` one
(``cli/multi_agent.py``) share: the program name, the usage error and the output line."""

from __future__ import annotations

from extods.errors import ExtodsError

PROG = "extods-agent"


class AgentUsageError(ExtodsError):
    """A bad command line, key or impairment file: one line, exit status 2."""


def say(line: str) -> None:
    print(f"{PROG}: {line}", flush=True)
