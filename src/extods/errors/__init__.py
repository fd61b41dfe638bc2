"""The bottom of the package: the errors every layer raises and the one-line messages for the files a person
writes (``validation``).

Every layer may import it; it imports nothing of extods. Every error the project raises for something a
person can fix (a file, a flag, a value) derives from ``ExtodsError``, and the command line catches that
(printed as one line, exit status 2) instead of any ``ValueError`` a bug might raise. The classes keep the
built-in base they had (``ConfigError`` is still a ``ValueError``), so existing callers keep working.
"""

from __future__ import annotations


class ExtodsError(Exception):
    """A problem with the project's input (a file, a flag, a value, the network): its message is one line."""


class InputError(ExtodsError, ValueError):
    """A value a person gave (a command-line flag, a spec string, a range) that cannot be used."""
