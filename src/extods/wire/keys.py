"""Link keys: generation and the key file format (one line of hex, file mode 0600)."""

from __future__ import annotations

import os
import secrets
from pathlib import Path

from extods.errors import ExtodsError

KEY_BYTES = 32
MIN_KEY_BYTES = 16


class KeyFileError(ExtodsError, ValueError):
    """A key file that cannot be read or does not hold a key; the message is one line naming the file."""


def make_key() -> bytes:
    """A fresh random link key (32 bytes from the OS's CSPRNG)."""
    return secrets.token_bytes(KEY_BYTES)


def save_key(path: str | os.PathLike[str], key: bytes) -> None:
    """Write ``key`` to ``path`` as one line of hex, readable by the owner only (mode 0600)."""
    if not isinstance(key, bytes) or len(key) < MIN_KEY_BYTES:
        raise ValueError(f"a link key must be at least {MIN_KEY_BYTES} bytes")
    path = Path(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.fchmod(fd, 0o600)  # the mode given to open() does not apply to an existing file
            os.write(fd, (key.hex() + "\n").encode("ascii"))
        finally:
            os.close(fd)
    except OSError as exc:
        raise KeyFileError(f"key file {path}: cannot write: {exc.strerror or exc}") from None


def load_key(path: str | os.PathLike[str]) -> bytes:
    """The key stored in ``path`` by ``save_key``; KeyFileError (one line) if unreadable or malformed."""
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii")
    except OSError as exc:
        raise KeyFileError(f"key file {path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise KeyFileError(f"key file {path}: not hex text") from None
    stripped = text.strip()
    try:
        if len(stripped.split()) != 1:
            raise ValueError(stripped)
        key = bytes.fromhex(stripped)
    except ValueError:
        raise KeyFileError(f"key file {path}: not one line of hex digits") from None
    if len(key) < MIN_KEY_BYTES:
        raise KeyFileError(f"key file {path}: key has {len(key)} bytes, need at least {MIN_KEY_BYTES}")
    return key
