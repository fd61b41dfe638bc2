"""The key directory: one ``area-N.key`` file per area (``extods keys`` writes it, the coordinator reads it).

Each file holds one line of hex (``extods.wire.keys`` format, mode 0600). The coordinator needs every
area's file; an agent needs only its own, copied to its machine.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable
from pathlib import Path

from extods.wire.keys import load_key, make_key, save_key


def key_path(key_dir: str | os.PathLike[str], area: int) -> Path:
    """Where area ``area``'s key lives in ``key_dir``."""
    return Path(key_dir) / f"area-{area}.key"


def write_area_keys(key_dir: str | os.PathLike[str], areas: Iterable[int], *, overwrite: bool = False
                    ) -> dict[int, bytes]:
    """Fresh keys for ``areas`` in ``key_dir`` (created 0700); FileExistsError unless ``overwrite``."""
    key_dir = Path(key_dir)
    areas = sorted(set(areas))
    if not overwrite:
        existing = [key_path(key_dir, a) for a in areas if key_path(key_dir, a).exists()]
        if existing:
            raise FileExistsError(f"{existing[0]} exists (keys already given out would stop working)")
    key_dir.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(OSError):  # e.g. a folder owned by someone else: the files are 0600 anyway
        os.chmod(key_dir, 0o700)
    keys = {a: make_key() for a in areas}
    for a, key in keys.items():
        save_key(key_path(key_dir, a), key)
    return keys


def load_area_keys(key_dir: str | os.PathLike[str], areas: Iterable[int]) -> dict[int, bytes]:
    """Every area's key from ``key_dir``; KeyFileError (one line naming the file) on the first problem."""
    return {a: load_key(key_path(key_dir, a)) for a in sorted(set(areas))}
