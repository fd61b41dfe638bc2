"""The shipped day configs show a day (issue 20 item 6): loads and sun that move, and on IEEE 123 and SMART-DS
the midday over-voltage and the evening under-voltage a distribution feeder has without control."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

import pytest

from extods.case.config import load_config
from extods.operation.ac_check import ACChecker
from extods.operation.profiles import ProfileSource

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _source(cfg, feeder):
    op = cfg.operation
    return ProfileSource(feeder, op.profiles, base_dir=cfg.base_dir, start=op.start, period_s=op.period_s)


def _period_at(cfg, hh_mm: str) -> int:
    at = datetime.fromisoformat(f"{cfg.operation.start.date()}T{hh_mm}")
    return int((at - cfg.operation.start).total_seconds() // cfg.operation.period_s)


@pytest.mark.parametrize("name", ["ieee123_5area_day", "smartds_4area_day"])
def test_the_day_has_over_voltage_at_noon_and_under_voltage_in_the_evening_without_control(name):
    cfg = load_config(CONFIGS / f"{name}.toml")
    feeder = cfg.load_case_feeder()
    source, checker = _source(cfg, feeder), ACChecker(feeder, v_band_pu=(cfg.opf.v_min_pu, cfg.opf.v_max_pu))
    noon = checker.solve(source.inputs(_period_at(cfg, "13:00")), strategy="no-control")
    evening = checker.solve(source.inputs(_period_at(cfg, "19:30")), strategy="no-control")
    night = checker.solve(source.inputs(_period_at(cfg, "03:00")), strategy="no-control")
    assert noon.v_max_pu > cfg.opf.v_max_pu + 0.02 and noon.nodes_outside > 0
    assert evening.v_min_pu < cfg.opf.v_min_pu and evening.nodes_outside > 0
    assert night.nodes_outside == 0  # the night has nothing to fix


def test_the_ieee9500_day_moves_its_loads_and_sun_from_period_to_period():
    """configs/ieee9500_20area.toml keeps the feeder's constant loads; its day config gives them a day."""
    cfg = load_config(CONFIGS / "ieee9500_20area_day.toml")
    static = load_config(CONFIGS / "ieee9500_20area.toml")
    feeder = cfg.load_case_feeder()
    assert static.operation.profiles.csv is None and not feeder.loadshapes
    source = _source(cfg, feeder)
    load = next(x for x in feeder.loads if sum(x.kw) > 0)
    pv = feeder.pvs[0]
    at = {hh: source.inputs(_period_at(cfg, hh)) for hh in ("03:00", "13:00", "19:30")}
    kw = {hh: sum(i.load_kw[load.name]) for hh, i in at.items()}
    sun = {hh: i.pv_kw_available[pv.name] for hh, i in at.items()}
    assert kw["19:30"] == pytest.approx(sum(load.kw)) and kw["03:00"] < 0.75 * kw["19:30"]  # evening peak
    assert sun["03:00"] == 0.0 and sun["13:00"] == pytest.approx(pv.kw_available) and 0 < sun["19:30"] < sun["13:00"]
