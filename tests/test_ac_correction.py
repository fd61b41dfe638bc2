"""AC offset correction (DESIGN "keeping the linear model honest") on a feeder whose linear error is large.

The feeder: 16 km of 12.47 kV line in 8 segments with light load and a 6 MW PV unit at the far end. The
model's base-case loss terms are those of full PV export; at the OPF's operating point (curtailed, absorbing)
the flows and losses are far from that, and the linear model is 0.05 pu off OpenDSS.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from extods.feeder.dss import DssImportWarning, import_dss
from extods.feeder.model import Feeder
from extods.model.centralized import solve_centralized
from extods.model.lindist import build_model, powerflow_state, w_offset_rhs
from extods.model.qp import VoltageLimits
from extods.operation.ac_check import ACChecker, ac_correction
from extods.operation.profiles import feeder_inputs

LIMITS = VoltageLimits(0.95, 1.05)


def _write(folder: Path) -> Path:
    lines = ["Clear", "New Circuit.long basekv=12.47 pu=1.03 phases=3 bus1=b0 R1=0 X1=0.0001 R0=0 X0=0.0001"]
    for i in range(8):
        lines.append(f"New Line.l{i + 1} phases=3 bus1=b{i} bus2=b{i + 1} r1=0.3 x1=0.6 r0=0.7 x0=1.8 c1=0 c0=0 "
                     "length=2 units=km")
        lines.append(f"New Load.ld{i + 1} bus1=b{i + 1} phases=3 kV=12.47 kW=100 kvar=45 model=1 vminpu=0.7 "
                     "vmaxpu=1.3")
    lines.append("New PVSystem.pv bus1=b8 phases=3 kV=12.47 kVA=6000 Pmpp=6000 irradiance=1")
    lines += ["Set VoltageBases=[12.47]", "CalcVoltageBases", "Solve", ""]
    master = folder / "long.dss"
    master.write_text("\n".join(lines))
    return master


@pytest.fixture(scope="module")
def feeder(tmp_path_factory: pytest.TempPathFactory) -> Feeder:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DssImportWarning)
        return import_dss(_write(tmp_path_factory.mktemp("long")))


def test_the_offset_is_data_only_and_shifts_w_exactly(feeder: Feeder) -> None:
    plain = build_model(feeder)
    rng = np.random.default_rng(3)
    offset = {node: float(rng.uniform(-0.02, 0.02)) for node in plain.nodes}
    shifted = build_model(feeder, w_offset=offset)
    assert (shifted.a_eq != plain.a_eq).nnz == 0  # the same matrix: a period's offset is a b update
    assert np.allclose(shifted.b_eq - plain.b_eq, w_offset_rhs(plain, offset))
    assert not np.allclose(shifted.b_eq, plain.b_eq)
    # constant-power loads: the power flow's w moves by exactly the offset, node by node
    setpoints = {("pv", p): (800.0, -100.0) for p in "abc"}
    _, x0 = powerflow_state(feeder, setpoints)
    _, x1 = powerflow_state(feeder, setpoints, w_offset=offset)
    w0, w1 = x0[: plain.n_nodes], x1[: plain.n_nodes]
    assert np.allclose(w1 - w0, [offset[n] for n in plain.nodes], atol=1e-12)
    # an area's model takes the whole feeder's offsets and uses those of its own nodes
    buses = [b.name for b in feeder.buses[:5]]
    area = build_model(feeder, buses=buses, ghost_ties=["l5"], losses=None)
    area_off = build_model(feeder, buses=buses, ghost_ties=["l5"], losses=None, w_offset=offset)
    assert (area.a_eq != area_off.a_eq).nnz == 0 and not np.allclose(area.b_eq, area_off.b_eq)


def test_correction_matches_opendss_and_keeps_the_opf_inside_the_band(feeder: Feeder) -> None:
    checker = ACChecker(feeder, v_band_pu=(LIMITS.v_min_pu, LIMITS.v_max_pu))
    inputs = feeder_inputs(feeder)
    # the uncorrected OPF: inside the band in the linear model, outside it in AC
    opf = solve_centralized(feeder, LIMITS)
    assert opf.ok and max(opf.voltages_pu.values()) <= LIMITS.v_max_pu + 1e-6
    ac = checker.solve(inputs, setpoints=opf.setpoints)
    err0 = max(abs(opf.voltages_pu[n] - ac.v_pu[n]) for n in opf.voltages_pu)
    assert err0 > 0.02 and ac.nodes_outside > 0 and ac.v_max_pu > LIMITS.v_max_pu + 0.002
    # the offset at that operating point: the corrected linear model reproduces OpenDSS there
    offset = ac_correction({n: v * v for n, v in opf.voltages_pu.items()}, ac)
    assert set(offset) == set(opf.voltages_pu)
    at = {(pv, ph): (p, q) for pv, _, ph, p, q in opf.setpoints}
    model, x = powerflow_state(feeder, at, w_offset=offset)
    corrected = model.voltages_pu(x)
    err1 = max(abs(corrected[n] - ac.v_pu[n]) for n in corrected)
    assert err1 < err0 / 100
    # the corrected OPF stays inside the band in AC; a second round shrinks the remaining error further
    errs = []
    for _ in range(2):
        opf = solve_centralized(feeder, LIMITS, w_offset=offset)
        assert opf.ok
        ac = checker.solve(inputs, setpoints=opf.setpoints)
        assert ac.nodes_outside == 0 and ac.v_max_pu <= LIMITS.v_max_pu + 1e-4
        errs.append(max(abs(opf.voltages_pu[n] - ac.v_pu[n]) for n in opf.voltages_pu))
        offset = ac_correction({n: v * v for n, v in opf.voltages_pu.items()}, ac, previous=offset)
    assert errs[0] < err0 / 5 and errs[1] < errs[0]
