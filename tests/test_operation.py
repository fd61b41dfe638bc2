"""Continuous operation (issue 12): period data without rebuild, the period message, warm start, fallback."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from extods.area_payload import build_payload
from extods.area_worker import AreaWorker
from extods.case import prepare_case
from extods.config import load_config
from extods.operation.area_data import PeriodDataBuilder
from extods.protocol.period_data import PeriodData, decode_period, encode_period
from extods.wire.codec import Codec
from extods.wire.keys import make_key
from extods.wire.messages import PeriodAck, PeriodChunk

ROOT = Path(__file__).resolve().parents[1]
SMARTDS = ROOT / "configs" / "smartds_4area.toml"


def _scaled(feeder, load: float, kvar: float, pv: float):
    out = feeder.model_copy(deep=True)
    for x in out.loads:
        x.kw = [v * load for v in x.kw]
        x.kvar = [v * kvar for v in x.kvar]
    for unit in out.pvs:
        unit.kw_available *= pv
    return out


@pytest.fixture(scope="module")
def smartds_case():
    return prepare_case(load_config(SMARTDS))


def test_period_data_updates_the_same_solver_and_equals_a_fresh_build(smartds_case):
    case = smartds_case
    period_feeder = _scaled(case.feeder, 0.6, 0.5, 0.4)
    builder = PeriodDataBuilder(case.feeder, case.specs, case.payloads, case.limits)
    data = builder.period_data(3, 1.7e9, 900.0, period_feeder)
    assert all(d.changes > 0 for d in data.values())
    for a, spec in case.specs.items():
        worker = AreaWorker()
        assert worker.build(case.payloads[a]) is None
        solver = worker.problem._solver
        before = worker.solve(case.tau0[case.index[a]], np.zeros(worker.problem.n_shared))
        assert worker.update(encode_period(data[a])) is None  # through the wire form
        assert worker.problem._solver is solver and worker.problem.data_updates == 1 and worker.period == 3
        fresh = AreaWorker()
        payload = build_payload(period_feeder, spec, rho=case.config.admm.paper_rho, limits=case.limits,
                                pv_phases=case.pv_phases[a])
        assert fresh.build(payload) is None
        tau = case.tau0[case.index[a]]
        lam = np.random.default_rng(a).normal(size=len(tau)) * 1e-3
        got, want = worker.solve(tau, lam), fresh.solve(tau, lam)
        assert got.solution.ok and want.solution.ok
        np.testing.assert_allclose(got.solution.gamma, want.solution.gamma, atol=1e-8)
        assert got.solution.objective == pytest.approx(want.solution.objective, rel=1e-7, abs=1e-10)
        np.testing.assert_allclose(got.pv, want.pv, atol=1e-4)
        if len(got.pv):  # less PV available: the new bounds bind
            assert not np.allclose(got.pv, before.pv)


def test_bad_period_data_is_refused_and_the_problem_keeps_its_data(smartds_case):
    case = smartds_case
    worker = AreaWorker()
    assert worker.build(case.payloads[1]) is None
    m = len(worker.config.qp.b_eq)
    bad = PeriodData(1, 0.0, 900.0, [m], [1.0], [], [], [], [])
    assert "outside" in worker.update(encode_period(bad))
    assert worker.update(b"\x91\x01").startswith("ValueError")
    n = worker.config.qp.n
    inf_to_finite = int(np.flatnonzero(~np.isfinite(worker.config.qp.ub))[0])
    assert "finite" in worker.update(encode_period(PeriodData(1, 0.0, 900.0, [], [], [inf_to_finite], [2.0], [], [])))
    assert worker.problem.data_updates == 0 and worker.period is None and n > 0


def test_period_data_and_its_messages_round_trip():
    data = PeriodData(7, 1765650000.0, 900.0, [0, 5], [0.25, -1.5], [9], [0.125], [], [])
    assert decode_period(encode_period(data)) == data
    key = make_key()
    coord, agent = Codec(sender_id=0, keys={2: key}), Codec(sender_id=2, keys={2: key})
    coord.open_session(2, b"a" * 16, b"c" * 16)
    agent.open_session(0, b"a" * 16, b"c" * 16)
    chunk = PeriodChunk(period=7, index=0, count=1, data=encode_period(data))
    assert agent.decode(coord.encode(chunk, to=2)).message == chunk
    ack = PeriodAck(period=7, received=(0,), ready=True)
    assert coord.decode(agent.encode(ack, to=0)).message == ack
