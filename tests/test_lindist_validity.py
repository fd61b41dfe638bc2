"""LinDist3Flow knows its limits (w >= 0, one-line warnings, the iterated power flow) and runs the PV units as
OpenDSS does (``extods powerflow --pv model``); every case is checked against real OpenDSS."""

from __future__ import annotations

import csv
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from extods.case.config import default_config_for_feeder
from extods.cli.main import main
from extods.cli.model_cmds import prepared_case
from extods.feeder.dss_import import import_dss
from extods.feeder.dss_solve import dss_solution_of, solve_dss
from extods.feeder.model import Feeder, Load, load_feeder, save_feeder
from extods.model.lindist import (
    MAX_DROP_FRACTION,
    ModelRangeError,
    drop_warnings,
    iterated_powerflow,
    powerflow_state,
    solve_powerflow,
)
from extods.model.lindist.losses import LossEvaluator
from extods.model.lindist.pv import mode_powerflow, pv_outputs

ROOT = Path(__file__).resolve().parents[1]

# The heavily loaded 3-bus line: 4.16 kV, two overhead sections of 2000 and 2500 ft (a 4-wire line's phase
# impedance matrix, the neutral reduced), 5.4 MW at pf 0.9 held constant-power down to 0.75 pu (vminpu).
HEAVY_KW, HEAVY_PF, HEAVY_VMIN = 5400.0, 0.9, 0.75
HEAVY_DSS = f"""\
Clear
New Circuit.heavy3 basekv=4.16 pu=1.0 phases=3 bus1=s R1=0 X1=0.0001 R0=0 X0=0.0001
New Linecode.ohd nphases=3 units=mi rmatrix=[0.4576 | 0.1560 0.4666 | 0.1535 0.1580 0.4615] \
xmatrix=[1.0780 | 0.5017 1.0482 | 0.3849 0.4236 1.0651]
New Line.l1 phases=3 bus1=s bus2=n2 linecode=ohd length=2000 units=ft
New Line.l2 phases=3 bus1=n2 bus2=n3 linecode=ohd length=2500 units=ft
New Load.big bus1=n3 phases=3 conn=wye kV=4.16 kW={HEAVY_KW:g} pf={HEAVY_PF:g} model=1 vminpu={HEAVY_VMIN:g}
Set VoltageBases=[4.16]
CalcVoltageBases
"""


def _write(folder: Path, text: str, name: str = "case.dss") -> Path:
    path = folder / name
    path.write_text(text, encoding="utf-8")
    return path


def _import(master: Path) -> Feeder:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return import_dss(master)


def _read_csv(path: Path) -> dict[tuple[str, str], float]:
    with path.open(newline="") as fh:
        return {(r["bus"], r["phase"]): float(r["v_pu"]) for r in csv.DictReader(fh)}


def _heavy_loads(feeder: Feeder, *, phase_a: str) -> Feeder:
    """The heavy line with its load split per phase, phase a with the power at 1 pu of the impedance OpenDSS
    runs it as below vminpu (3.2 MW) as ``phase_a``: "constant_impedance" (what OpenDSS does) or
    "constant_power" (3.2 MW whatever its voltage: more than the line can carry)."""
    leg_kw = HEAVY_KW / 3
    leg_kvar = leg_kw * math.tan(math.acos(HEAVY_PF))
    scale = 1.0 / HEAVY_VMIN**2  # the impedance at vminpu, as a power at 1 pu
    loads = [
        Load(name="big_a", bus="n3", phases=["a"], connection="wye", kw=[leg_kw * scale], kvar=[leg_kvar * scale],
             model=phase_a),
        Load(name="big_bc", bus="n3", phases=["b", "c"], connection="wye", kw=[leg_kw] * 2, kvar=[leg_kvar] * 2),
    ]
    return feeder.model_copy(update={"loads": loads})


@pytest.fixture(scope="module")
def heavy(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[tuple[str, str], float]]:
    folder = tmp_path_factory.mktemp("heavy3")
    master = _write(folder, HEAVY_DSS)
    return master, solve_dss(master)


def test_opendss_runs_the_heavy_line_as_the_issue_states(heavy) -> None:
    _, ac = heavy
    assert [round(ac[("n3", p)], 2) for p in "abc"] == [0.74, 0.84, 0.76]


@pytest.mark.parametrize("flags", [[], ["--iterate"]])
def test_heavy_line_comes_within_0_08_pu_of_opendss_or_is_refused_in_one_line(heavy, tmp_path, capsys, flags):
    master, ac = heavy
    feeder_json = tmp_path / "heavy3.json"
    assert main(["import-dss", str(master), "-o", str(feeder_json)]) == 0
    out = tmp_path / "pf.csv"
    capsys.readouterr()
    rc = main(["powerflow", "--feeder", str(feeder_json), "--out", str(out), *flags])
    err = capsys.readouterr().err.strip().splitlines()
    if rc == 0:
        lin = _read_csv(out)
        assert max(abs(lin[k] - ac[k]) for k in lin) <= 0.08
    else:
        assert rc == 2 and not out.exists()
        refusal = err[-1]
        assert refusal.startswith("extods powerflow: error: feeder 'heavy3'") and "refused" in refusal
        assert "n3.a" in refusal or "branch l2" in refusal
        assert all(line.startswith("warning: ") for line in err[:-1])


def test_heavy_line_with_the_loads_opendss_runs_is_close_and_warned_about(heavy, tmp_path, capsys) -> None:
    master, ac = heavy
    feeder = _heavy_loads(_import(master), phase_a="constant_impedance")
    it_model, it_x, _ = iterated_powerflow(feeder)
    for lin in (solve_powerflow(feeder), it_model.voltages_pu(it_x)):
        assert max(abs(lin[k] - ac[k]) for k in lin) < 0.01
    path = tmp_path / "heavy3.json"
    save_feeder(feeder, path)
    capsys.readouterr()
    assert main(["powerflow", "--feeder", str(path), "--out", str(tmp_path / "pf.csv")]) == 0
    warned = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning:")]
    assert len(warned) == 1 and "node n3.a is at 0.7" in warned[0] and "below its source (1.000 pu)" in warned[0]
    # the same line where sim, run and operate prepare their case, and from the centralized OPF
    case = prepared_case(default_config_for_feeder(path, areas=1), 1)
    assert any("node n3.a" in w for w in case.model_warnings)
    assert "node n3.a" in capsys.readouterr().err
    main(["centralized", "--feeder", str(path), "--out", str(tmp_path / "central")])  # infeasible at 0.95 pu
    assert [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning:")] == warned


def test_a_load_the_line_cannot_carry_is_refused_never_clipped(heavy) -> None:
    master, _ = heavy
    feeder = _heavy_loads(_import(master), phase_a="constant_power")
    with pytest.raises(ModelRangeError, match=r"w = \|V\|\^2 = -[0-9.]+ pu\^2 at node n3\.a"):
        powerflow_state(feeder)
    with pytest.raises(ModelRangeError, match="loss terms do not settle"):
        iterated_powerflow(feeder)


def test_the_drop_threshold_is_ten_percent_below_nominal() -> None:
    assert MAX_DROP_FRACTION == 0.10
    assert drop_warnings("f", 1.0, {("b", "a"): 0.901, ("c", "a"): 1.0}) == []
    (line,) = drop_warnings("f", 1.05, {("b", "a"): 0.899, ("c", "b"): 0.85, ("d", "a"): 1.0})
    assert "node c.b is at 0.850 pu, 0.200 pu below its source" in line and "(and 1 other nodes)" in line


# PV units as OpenDSS runs them: a unit absorbing reactive power with its rating below Pmpp (SMART-DS's kind),
# one at unity pf capped by its rating, and one whose voltage rises above 1.1 pu (OpenDSS then runs it as a
# constant impedance)
PV_DSS = """\
Clear
New Circuit.pvm basekv=12.47 pu=1.0 phases=3 bus1=s R1=0 X1=0.0001 R0=0 X0=0.0001
New Line.l1 phases=3 bus1=s bus2=b1 r1=0.25 x1=0.6 r0=0.7 x0=1.8 length=2 units=mi
New Line.l2 phases=3 bus1=b1 bus2=b2 r1=0.25 x1=0.6 r0=0.7 x0=1.8 length=2 units=mi
New Line.l3 phases=3 bus1=b2 bus2=b3 r1=0.6 x1=0.8 r0=0.9 x0=2.0 length=9 units=mi
New Load.base bus1=b2 phases=3 kV=12.47 kW=300 kvar=100 model=1
New PVSystem.big bus1=b2 phases=3 kV=12.47 kVA=1800 Pmpp=2000 irradiance=0.95 pf=-0.85
New PVSystem.one bus1=b1.1 phases=1 kV=7.2 kVA=300 Pmpp=330 irradiance=1 pf=1
New PVSystem.far bus1=b3 phases=3 kV=12.47 kVA=4000 Pmpp=4000 irradiance=1 pf=1
Set VoltageBases=[12.47]
CalcVoltageBases
"""


@pytest.fixture(scope="module")
def pv_case(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Feeder, dict[tuple[str, str], float]]:
    folder = tmp_path_factory.mktemp("pvmodel")
    master = _write(folder, PV_DSS)
    feeder = _import(master)
    path = folder / "pvm.json"
    save_feeder(feeder, path)
    return path, feeder, solve_dss(master)


def test_pv_model_runs_the_units_as_opendss_does(pv_case, tmp_path) -> None:
    path, feeder, ac = pv_case
    assert {pv.name: pv.pf for pv in load_feeder(path).pvs} == {"big": -0.85, "one": None, "far": None}
    assert ac[("b3", "a")] > 1.1  # the far unit runs as a constant impedance in OpenDSS
    errors = {}
    for name, flags in (("model", ["--pv", "model"]), ("iterated", ["--iterate"]), ("unity", ["--pv", "unity"])):
        out = tmp_path / f"{name}.csv"
        assert main(["powerflow", "--feeder", str(path), "--out", str(out), *flags]) == 0
        lin = _read_csv(out)
        errors[name] = max(abs(lin[k] - ac[k]) for k in lin)
    # the base case's loss terms (PV at unity) are off here, where a unit absorbs 1.2 Mvar and another pushes
    # its bus above 1.1 pu: re-linearised at the operating point, the model comes within 0.005 pu
    assert errors["iterated"] <= 0.005 and errors["iterated"] < errors["model"] <= 0.01 < 0.02 < errors["unity"]
    # the default is the model's PVs; unity is the old convention
    assert main(["powerflow", "--feeder", str(path), "--out", str(tmp_path / "default.csv")]) == 0
    assert (tmp_path / "default.csv").read_bytes() == (tmp_path / "model.csv").read_bytes()
    assert _read_csv(tmp_path / "unity.csv") == pytest.approx(solve_powerflow(feeder), abs=1e-6)  # the CSV's 6 decimals


def test_no_pv_is_an_alias_of_pv_off(pv_case, tmp_path) -> None:
    path, feeder, _ = pv_case
    for name, flags in (("off", ["--pv", "off"]), ("alias", ["--no-pv"])):
        assert main(["powerflow", "--feeder", str(path), "--out", str(tmp_path / f"{name}.csv"), *flags]) == 0
    assert (tmp_path / "off.csv").read_bytes() == (tmp_path / "alias.csv").read_bytes()
    off = solve_powerflow(feeder, use_pv=False)
    assert _read_csv(tmp_path / "off.csv") == pytest.approx(off, abs=1e-6)  # the CSV's 6 decimals


def test_iterate_is_a_fixed_point_of_the_models_own_loss_terms(pv_case) -> None:
    _, feeder, ac = pv_case
    outputs = pv_outputs(feeder, "model")
    model, x, solution = iterated_powerflow(feeder, outputs)
    assert solution.status.converged
    loss, drop = LossEvaluator(model)(x)  # the terms at its own solution are the ones it was solved with
    used = np.array([solution.terms[f][0] for f in model.flows])
    assert np.max(np.abs(loss - used)) < 1e-8
    assert np.max(np.abs(drop - np.array([solution.terms[f][1] for f in model.flows]))) < 1e-8
    # and it differs from the base case's terms (PV at unity), which a PV absorbing 1 Mvar moves away from
    base_model, base_x = powerflow_state(feeder, outputs)
    assert np.max(np.abs(x[: model.n_nodes] - base_x[: base_model.n_nodes])) > 1e-5
    it_model, it_x, _ = mode_powerflow(feeder, "model", iterate=True)  # the units' voltage limits included
    it_v = it_model.voltages_pu(it_x)
    assert max(abs(it_v[k] - ac[k]) for k in it_v) <= 0.005


def test_smartds_with_its_pv_units_is_within_0_005_pu_of_opendss() -> None:
    feeder = load_feeder(ROOT / "feeders" / "smartds.json")
    assert sorted(pv.pf for pv in feeder.pvs if pv.pf is not None) == [-0.95, -0.95]
    model, x, _ = mode_powerflow(feeder, "model")
    lin = model.voltages_pu(x)
    # the outputs the model settled at (the units' voltages included), solved by OpenDSS
    outputs = pv_outputs(feeder, "model", lin)
    ac = dss_solution_of(feeder, outputs)
    assert max(abs(lin[k] - ac[k]) for k in lin if k in ac) < 0.005
    unity = solve_powerflow(feeder)
    assert max(abs(unity[k] - ac[k]) for k in unity if k in ac) > 0.02  # today's convention is not the model's
