"""Markdown for the experiments' report.md files: tables, number formats, the figures section.

The ``## Figures`` section lists the PNGs found in ``DIR/figures``; ``extods plot`` replaces that
section in place when it draws them, and keeps the rest of the report.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["figures_section", "fmt", "md_table", "replace_block", "write_text"]


def fmt(value: Any, digits: int = 3, *, scale: float = 1.0, unit: str = "") -> str:
    """A number for a table: ``digits`` decimals, ``-`` for missing; booleans as yes/no."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    try:
        x = float(value) * scale
    except (TypeError, ValueError):
        return str(value)
    if x != x:  # NaN
        return "-"
    return f"{x:.{digits}f}{unit}"


def pm(mean: Any, std: Any, digits: int = 2) -> str:
    """``mean ± std``."""
    if mean is None:
        return "-"
    return f"{fmt(mean, digits)} ± {fmt(std, digits)}" if std is not None else fmt(mean, digits)


def md_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub markdown table."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join(" --- " for _ in headers) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def figures_section(folder: Path) -> str:
    """``## Figures``: links to ``folder/figures/*.png`` if there are any."""
    figs = sorted((folder / "figures").glob("*.png"))
    lines = ["## Figures", ""]
    if not figs:
        lines.append(f"No figures yet: `extods plot {folder}` draws them into {folder / 'figures'}.")
    for f in figs:
        rel = os.path.relpath(f, folder)
        lines += [f"![{f.stem}]({rel})", ""]
    return "\n".join(lines).rstrip() + "\n"


def replace_block(text: str, name: str, block: str) -> str:
    """``text`` with the block between ``<!-- name -->`` and ``<!-- /name -->`` replaced (appended if absent)."""
    start, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    new = f"{start}\n{block.strip()}\n{end}\n"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end) + r"\n?", re.DOTALL)
    if pattern.search(text):
        return pattern.sub(lambda _m: new, text, count=1)
    return (text.rstrip() + "\n\n" if text.strip() else "") + new


def write_text(path: Path, text: str) -> None:
    """Write a text file atomically."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
