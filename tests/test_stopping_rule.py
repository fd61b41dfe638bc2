"""One stopping rule per method (issue 19 item 6): ``--admm METHOD`` brings the method's own stopping rule unless
the config names one explicitly; every run prints the rule in force before it starts, and summary.json says it.

The configs are IEEE 13 in 3 areas at v_max 1.06 (configs/ieee13_3area.toml, converged in about 50
iterations) with the paper's ADMM stated two ways: implicitly, by ``method = "paper"`` (the method's own rule),
and explicitly, by ``method = "plain"`` with ``stopping = "paper"``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from extods.case.config import ADMMSection, CaseConfig, load_config, stopping_rule_of, with_admm_method
from extods.case.stopping_rule import METHOD_STOPPING, resolve_stopping_rule

ROOT = Path(__file__).resolve().parents[1]
IMPLICIT = '[admm]\nmethod = "paper"\n'  # the paper's rule as the paper method's own
EXPLICIT = '[admm]\nmethod = "plain"\nstopping = "paper"\nrho = 50.0\n'  # the paper's rule named by the config


def _config(tmp_path: Path, admm: str) -> Path:
    base = (ROOT / "configs" / "ieee13_3area.toml").read_text(encoding="utf-8")
    base = base.replace('feeder = "../feeders/ieee13.json"', f'feeder = "{ROOT / "feeders" / "ieee13.json"}"')
    path = tmp_path / "ieee13.toml"
    path.write_text(base + admm, encoding="utf-8")
    return path


def test_an_override_brings_its_own_rule_unless_the_config_names_one(tmp_path):
    implicit = load_config(_config(tmp_path, IMPLICIT))
    assert (implicit.admm.stopping, implicit.admm.rho) == ("paper", 50.0)  # the paper method's own
    assert not stopping_rule_of(implicit).from_config
    robust = with_admm_method(implicit, "adaptive-accelerated")
    assert robust.admm.stopping == "physical" and robust.admm.rho is None  # the robust method's own
    rule = stopping_rule_of(robust)
    assert (rule.rule, rule.set_by, rule.method) == ("physical", "method", "adaptive-accelerated")
    assert with_admm_method(robust, "paper").admm.stopping == "paper"  # and back: each method its own

    explicit = load_config(_config(tmp_path, EXPLICIT))
    kept = with_admm_method(explicit, "adaptive-accelerated")
    assert kept.admm.stopping == "paper" and kept.admm.rho == 50.0  # what the config names stays
    rule = stopping_rule_of(kept)
    assert (rule.rule, rule.set_by, rule.method_rule) == ("paper", "config", "physical")
    assert "set by the config's [admm] stopping" in rule.line() and "own is physical" in rule.line()


@pytest.mark.parametrize("method", sorted(METHOD_STOPPING))
def test_every_method_alone_stops_by_its_own_rule(method):
    cfg = with_admm_method(CaseConfig(name="x", feeder="x.json"), method)
    assert cfg.admm.stopping == METHOD_STOPPING[method] == stopping_rule_of(cfg).rule
    physical = with_admm_method(CaseConfig(name="x", feeder="x.json", admm=ADMMSection(stopping="physical")), method)
    assert physical.admm.stopping == "physical" and stopping_rule_of(physical).from_config


def test_another_algorithm_resolves_its_rule_the_same_way():
    own = resolve_stopping_rule("aladin", explicit=None, own="kkt", setting="[aladin] stopping")
    assert (own.rule, own.set_by) == ("kkt", "method") and "the aladin method's own" in own.line()
    named = resolve_stopping_rule("aladin", explicit="physical", own="kkt", setting="[aladin] stopping")
    assert (named.rule, named.set_by) == ("physical", "config") and "[aladin] stopping" in named.line()


@pytest.mark.parametrize(("admm", "rule", "set_by"), [(IMPLICIT, "physical", "method"),
                                                      (EXPLICIT, "paper", "config")], ids=["implicit", "explicit"])
def test_sim_with_admm_prints_the_rule_first_and_runs_and_records_it(tmp_path, capsys, admm, rule, set_by):
    from extods.cli.main import main

    out = tmp_path / "sim"
    status = main(["sim", "--config", str(_config(tmp_path, admm)), "--admm", "adaptive-accelerated",
                   "--out", str(out), "--quiet"])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"stopping rule: {rule} ("), lines
    summary = json.loads((out / "summary.json").read_text())
    assert status == 0 and summary["status"] == "converged"
    assert (summary["stopping_rule"], summary["stopping_rule_set_by"]) == (rule, set_by)
    assert summary["admm"]["stopping"] == rule  # the rule the coordinator ran
    assert summary["admm"]["method"] == "adaptive-accelerated"
