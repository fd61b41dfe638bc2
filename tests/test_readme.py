"""The README's two commands are contracts: CI runs the test command exactly as written there."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_commands() -> list[str]:
    lines = (ROOT / "README.md").read_text().splitlines()
    start = lines.index("```sh")
    end = lines.index("```", start + 1)
    return lines[start + 1 : end]


def test_readme_opens_with_exactly_two_commands():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert lines[0].startswith("# ") and lines[2] == "```sh"
    commands = readme_commands()
    assert len(commands) == 2
    assert "extods run --config configs/ieee123_5area.toml" in commands[0]
    assert "pytest" in commands[1]


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert readme_commands()[1] in ci


def test_readme_names_every_console_script_and_subcommand():
    from extods.cli.main import build_parser

    readme = (ROOT / "README.md").read_text()
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    for name in scripts:
        assert f"`{name}" in readme, name
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for name in sub.choices:
        assert f"`extods {name}" in readme, name


def _flags(text: str) -> set[str]:
    import re

    return set(re.findall(r"--[a-z][a-z-]*", text))


def test_extods_plot_has_one_set_of_flags():
    """README, docs/figures.md and the parser name the same `extods plot` flags."""
    from extods.cli.main import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    parsed = {s for a in sub.choices["plot"]._actions for s in a.option_strings if s.startswith("--")} - {"--help"}
    readme_row = next(line for line in (ROOT / "README.md").read_text().splitlines()
                      if line.startswith("| `extods plot DIR"))
    synopsis = next(line for line in (ROOT / "docs" / "figures.md").read_text().splitlines()
                    if line.startswith("`extods plot DIR"))
    assert _flags(readme_row.split("|")[1]) == parsed
    assert _flags(synopsis.split("`")[1]) == parsed


def test_the_systemd_unit_starts_the_agent_with_flags_it_has():
    from extods.cli.agent import build_parser

    unit = (ROOT / "scripts" / "extods-agent.service").read_text()
    exec_start = unit.split("ExecStart=", 1)[1].split("\n# ", 1)[0].replace("\\\n", " ")
    known = {s for a in build_parser()._actions for s in a.option_strings}
    assert _flags(exec_start) and _flags(exec_start) <= known
    assert "sequence numbers come from" not in unit  # protocol v2 numbers datagrams per session, not by clock
