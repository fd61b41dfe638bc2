"""report.md: the key tables and links to the figures, without destroying an experiment's own report.

A report.md that ``extods plot`` wrote itself (it starts with the marker line) is rewritten whole.
Any other report.md (an experiment command's) keeps everything but its ``## Figures`` section,
which is replaced in place (up to the next ``## `` heading or ``<!--`` line), or appended.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path

from extods.plots.common import Written, relpath

MARKER = "<!-- written by `extods plot`; rerunning it rewrites this file -->"
_FIGURES = re.compile(r"^## Figures[ \t]*$", re.MULTILINE)
# the section ends at the next level-2 heading or at an HTML comment line (another tool's marked block,
# such as `extods fit`'s <!-- extods-fit --> ... <!-- /extods-fit -->)
_SECTION_END = re.compile(r"^(## |<!--)", re.MULTILINE)


def figures_section(report_dir: Path, written: Sequence[Written]) -> str:
    """``## Figures``: one image per figure, with its caption and PDF link."""
    lines = ["## Figures", ""]
    if not written:
        lines.append("No figure could be drawn from this folder's data.")
    for w in written:
        link = relpath(w.png, report_dir)
        lines.append(f"### {w.caption}")
        lines.append("")
        lines.append(f"![{w.caption}]({link})")
        if w.pdf is not None:
            lines.append("")
            lines.append(f"[PDF]({relpath(w.pdf, report_dir)})")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def write_report(report_dir: Path, title: str, tables_md: str, written: Sequence[Written]) -> Path:
    """Create or update ``report_dir/report.md``; returns its path."""
    path = report_dir / "report.md"
    section = figures_section(report_dir, written)
    existing = path.read_text(encoding="utf-8", errors="replace") if path.is_file() else None
    if existing is None or existing.startswith(MARKER):
        body = f"{MARKER}\n# {title}\n\n{tables_md.strip()}\n\n{section}" if tables_md.strip() else \
            f"{MARKER}\n# {title}\n\n{section}"
    else:
        body = replace_section(existing, section)
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text(body, encoding="utf-8")
    os.replace(tmp, path)
    return path


def replace_section(text: str, section: str) -> str:
    """``text`` with its ``## Figures`` section replaced by ``section``.

    The section runs to the next ``## `` heading or the next line that opens an HTML comment.
    """
    m = _FIGURES.search(text)
    if m is None:
        return text.rstrip() + "\n\n" + section
    nxt = _SECTION_END.search(text, m.end())
    tail = text[nxt.start():] if nxt else ""
    head = text[: m.start()]
    return head + section + ("\n" + tail if tail else "")
