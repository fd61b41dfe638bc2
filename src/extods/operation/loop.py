"""The period loop of continuous operation, the same in the simulator and live (docs/operation.md).

``OperationDay`` is the coordinator's side around the protocol machine, shared by both drivers: per
period it turns the profile's inputs into the period's feeder (``apply_inputs``), every area's
``PeriodData`` (``PeriodDataBuilder``, plus the AC correction when it is on), the verifier's new PV
bounds and the audit's period; after the period it checks the applied setpoints in OpenDSS (the
fallback's too: "volt-var" is the inverters' own curve, solved by OpenDSS's InvControl), solves the
centralized OPF of the period, the baselines (``DaySettings.baseline_strategies``: no control, Volt-VAR,
Volt-VAR with Volt-Watt, PF 0.95 absorbing) and writes one periods.csv row; the strategies' day is added up
as it goes (``extods.operation.metrics.DayTotals``).
The period loop itself is ``extods.runtime.day.run_periods``, over a simulated and a live driver
(``extods.runtime.sim_day``, ``extods.runtime.live_day``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from extods.area.worker import AreaWorker
from extods.case.bounds import audit_area, build_verifier, pv_output_of
from extods.case.config import stopping_rule_of
from extods.case.operation import OperationSection
from extods.case.prepared import PreparedCase
from extods.feeder.model import Feeder
from extods.model.lindist import Node, loss_terms
from extods.model.objective import objective_by_area
from extods.operation.area_data import PeriodDataBuilder
from extods.operation.day_model import CentralResult, DayModel, LinearState
from extods.operation.devices import apply_devices
from extods.operation.measure_check import MeasurementBounds, check_measurements
from extods.operation.period_rows import PeriodRows
from extods.operation.profiles import PeriodInputs, ProfileSource, apply_inputs, merge_agent_values
from extods.protocol.coordinator import CoordinatorMachine
from extods.protocol.operation import PeriodOutcome, PeriodSession
from extods.protocol.period_data import PeriodData, encode_period
from extods.protocol.verify import Recomputation, Verifier, own_setpoints
from extods.results.writer import write_json
from extods.wire.messages import Broadcast

NAN = float("nan")


@dataclass(frozen=True)
class DaySettings:
    """How one day runs (the ``[operation]`` table with the command line's overrides)."""

    periods: int
    period_s: float
    start: datetime
    deadline_s: float
    fallback: str = "hold"
    warm_start: bool = True
    ac_correction: bool = False
    ready_timeout_s: float = 10.0
    baselines: bool = True  # also solve the baselines in OpenDSS for every period
    baseline_strategies: tuple[str, ...] = ("no-control", "volt-var", "volt-watt", "pf-0.95-absorbing")
    reference: bool = True  # solve each period's centralized OPF (the benchmark of periods.csv)
    measure: bool = False  # ask the agents' measurement hooks every period ("agent" in the precedence)
    measure_timeout_s: float = 2.0
    agent_profile: Path | None = None  # sim: the file every simulated agent's default hook reads
    devices: str = "fixed"  # regulators and capacitors: "fixed" or "own-controls" (operation/devices.py)

    @classmethod
    def from_section(cls, section: OperationSection, *, periods: int | None = None, period_s: float | None = None,
                     start: datetime | None = None, cold: bool = False, baselines: bool = True) -> DaySettings:
        p_s = section.period_s if period_s is None else float(period_s)
        return cls(periods=section.periods if periods is None else int(periods), period_s=p_s,
                   start=section.start if start is None else start, deadline_s=section.deadline_for(p_s),
                   fallback=section.fallback, warm_start=section.warm_start and not cold,
                   ac_correction=section.ac_correction, ready_timeout_s=section.ready_timeout_s, baselines=baselines,
                   measure="agent" in section.profiles.precedence, measure_timeout_s=section.measure_timeout_s,
                   agent_profile=section.agent_profile, baseline_strategies=tuple(section.baselines),
                   devices=section.devices)


def unix_s(t: datetime) -> float:
    return (t if t.tzinfo is not None else t.replace(tzinfo=UTC)).timestamp()


class PeriodRecompute:
    """The coordinator's own computation at the end of a period (``protocol.verify.Recompute``): the
    period's whole-feeder linear power flow at the setpoints and every area's problem, built once from its
    configuration and given each period's data like the agent's, solved at the broadcast its last used
    update answered."""

    def __init__(self, case: PreparedCase, day: DayModel) -> None:
        self.case = case
        self.day = day
        self.workers: dict[int, AreaWorker] = {}
        for a, payload in case.payloads.items():
            worker = AreaWorker()
            error = worker.build(payload)
            if error is not None:
                raise ValueError(f"area {a}: the coordinator cannot build its own copy of the area problem: {error}")
            self.workers[a] = worker

    def set_period(self, data: Mapping[int, PeriodData]) -> None:
        for a, d in data.items():
            self.workers[a].apply(d)

    def __call__(self, setpoints: Mapping[int, np.ndarray], inputs: Mapping[int, Broadcast]) -> Recomputation:
        case = self.case
        audit = {a: audit_area(self.workers[a], broadcast) for a, broadcast in inputs.items()}
        setpoints = own_setpoints(setpoints, audit)  # the power flow at what the coordinator sends
        state = self.day.powerflow(pv_output_of(case, setpoints))
        model = self.day.model
        lim = case.limits
        objective = objective_by_area(model, state.x, case.partition.bus_area, case.index, case.objective,
                                      lim.v_min_pu, lim.v_max_pu, self.day.pv_avail_pu)
        shared = state.x[[model.quantity_index(k.quantity, k.branch, k.bus, k.phase) for k in case.shared_keys]]
        return Recomputation(objective, shared, state.v_min_pu, state.v_max_pu, audit, setpoints)


@dataclass
class StrategyResult:
    """One strategy's AC outcome in one period (from ``ACChecker.solve``)."""

    v_min_pu: float = NAN
    v_max_pu: float = NAN
    nodes_outside: int = 0
    objective: float = NAN  # sum over the nodes of (|V| - 1)^2, AC
    curtailed_kwh: float = NAN
    reactive_kvarh: float = NAN
    ok: bool = False
    worst_violation_pu: float = NAN
    available_kwh: float = NAN
    losses_kwh: float = NAN
    tap_operations: int = 0
    regulators: int = 0
    taps_controlled: bool = False

    @classmethod
    def of(cls, m: Any) -> StrategyResult:
        """From a period's ``PeriodMetrics`` (``extods.operation.metrics``)."""
        return cls(m.v_min_pu, m.v_max_pu, m.nodes_outside, m.objective, m.curtailed_kwh, m.reactive_kvarh, True,
                   m.worst_violation_pu, m.available_kwh, m.losses_kwh, m.tap_operations, m.regulators,
                   m.taps_controlled)

    def metrics(self, period: int) -> Any:
        """Back to a ``PeriodMetrics`` of ``period``."""
        from extods.operation.metrics import PeriodMetrics

        return PeriodMetrics(period, self.v_min_pu, self.v_max_pu, self.nodes_outside, self.objective,
                             self.curtailed_kwh, self.reactive_kvarh, self.worst_violation_pu, self.available_kwh,
                             self.losses_kwh, int(self.tap_operations), int(self.regulators),
                             bool(self.taps_controlled))


@dataclass
class PeriodRow:
    """One row of periods.csv (the contract's columns first, then more)."""

    period: int
    t_start: str
    converged: bool
    iterations: int
    total_time_s: float
    objective: float
    centralized_objective: float
    ac_v_min_pu: float
    ac_v_max_pu: float
    ac_nodes_outside: int
    curtailed_kwh: float
    fallback_used: str
    status: str = ""
    k_first: int = -1
    ready_s: float = NAN
    missing_areas: str = ""
    ac_objective: float = NAN
    reactive_kvarh: float = NAN
    linear_v_min_pu: float = NAN
    linear_v_max_pu: float = NAN
    data_changes: int = 0
    measured_areas: int = 0
    bad_measurements: int = 0  # measurement entries dropped this period (operation/measure_check.py)
    tap_operations: int = 0  # devices="own-controls": tap steps the applied setpoints' regulators moved
    capacitor_operations: int = 0  # ... and capacitor steps switched (operation/devices.py)
    #: the band violation the DOPF could not remove: the largest distance of a node's |V| from [v_min, v_max]
    #: in the linear power flow at its setpoints (pu; 0 inside; NaN without a DOPF solution)
    band_violation_pu: float = NAN
    strategies: dict[str, StrategyResult] = field(default_factory=dict)  # the baselines' and "dopf"


def _ac_module():
    """dssops' OpenDSS check (``extods.operation.ac_check``), None in a build without it."""
    try:
        from extods.operation import ac_check
    except ImportError:
        return None
    return ac_check


class OperationDay:
    """The coordinator's work around each period (see the module docstring); sim and live share it."""

    def __init__(self, case: PreparedCase, settings: DaySettings, *, profiles: ProfileSource | None = None,
                 ac: bool = True) -> None:
        self.case = case
        self.settings = settings
        cfg = case.config
        self.source = profiles or ProfileSource(case.feeder, cfg.operation.profiles, base_dir=cfg.base_dir,
                                                start=settings.start, period_s=settings.period_s)
        self.source.check(settings.periods)  # bad profile rows are refused now, not at their period
        self.builder = PeriodDataBuilder(case.feeder, case.specs, case.payloads, case.limits, case.objective)
        self.day = DayModel(case.feeder, case.limits, losses=case.losses or "auto", objective=case.objective)
        self.recompute = PeriodRecompute(case, self.day)
        base = build_verifier(case)
        self.base_limits = dict(base.limits)
        self.verifier = Verifier(limits=dict(base.limits), recompute=self.recompute, settings=base.settings)
        self.bus_of = {pv.name: pv.bus for pv in case.feeder.pvs}
        module = _ac_module() if ac else None
        self.ac_module = module
        band = (case.limits.v_min_pu, case.limits.v_max_pu)
        self.checker = (module.ACChecker(case.feeder, v_band_pu=band, devices=settings.devices)  # type: ignore[arg-type]
                        if module is not None else None)
        # devices="own-controls": the applied setpoints' regulators and capacitors after the last period (the next
        # period's model is built there), and the day's operations per strategy
        self.device_taps: dict[str, dict[str, float]] = {}
        self.device_capacitors: dict[str, float] = {}
        self.device_operations: dict[str, dict[str, int]] = {}
        from extods.operation.metrics import DayTotals, TapCounter

        self.totals: Any = DayTotals()  # the strategies' day so far
        self.taps: Any = TapCounter(self.checker.initial_tap_ratios_pu if self.checker is not None else None)
        self.w_offset: dict[Node, float] | None = None
        self.applied: dict[tuple[str, str], tuple[float, float]] | None = None  # the AC correction's setpoints
        self.period_losses: dict | str = "auto"  # the loss terms of the current period's models
        self.inputs: PeriodInputs | None = None
        self.feeder_p: Feeder | None = None
        self.data: dict[int, PeriodData] = {}
        self.rows = PeriodRows(PeriodRow, StrategyResult)  # packed: a --serve day runs for months
        self.corrections: list[float] = []  # max |w_offset| per period (AC correction)
        self.measured_areas = 0  # areas whose measurements the current period used
        self.central: CentralResult | None = None  # the current period's centralized OPF (solved in prepare)
        self.infeasible: str | None = None  # why the current period has no feasible point (None: it has one)
        self.infeasible_periods: list[dict[str, Any]] = []  # {period, message} of every such period
        # measurement entries dropped (not the sender's element, out of bounds, undecodable), per area over the day
        self.bad_measurements: dict[int, int] = {a: 0 for a in case.specs}
        self.period_bad_measurements = 0  # ... in the current period
        self.measurement_bounds = MeasurementBounds.of_feeder(case.feeder, case.partition.bus_area,
                                                              cfg.verify.measured_load_max_ratio)

    def new_session(self) -> PeriodSession:
        """The coordinator machine's session for this day (``build_coordinator(..., session=...)``)."""
        return PeriodSession(fallback=self.settings.fallback, ready_timeout_s=self.settings.ready_timeout_s)

    def period_start(self, period: int) -> tuple[float, float]:
        """(Unix start, length) of ``period`` (what a MeasureRequest carries)."""
        return unix_s(self.source.t_start(period)), self.settings.period_s
    # -- before a period ---------------------------------------------------------------------------
    def prepare(self, period: int, *, measured: Mapping[int, bytes] | None = None) -> dict[int, bytes]:
        """The period's inputs (with the agents' measurements, ``measured``: each area's encoded answer), feeder
        and every area's PeriodData payload; the verifier's and audit's period."""
        inputs = self.source.inputs(period)
        self.measured_areas = self.period_bad_measurements = 0
        if measured:
            checked = check_measurements(measured, self.measurement_bounds)  # owners only, within bounds
            for a, n in checked.bad.items():
                self.bad_measurements[a] = self.bad_measurements.get(a, 0) + n
            self.period_bad_measurements = checked.bad_total
            self.measured_areas = len(checked.used_areas)
            inputs = merge_agent_values(inputs, self.case.config.operation.profiles, **checked.values)
        feeder_p = apply_devices(apply_inputs(self.case.feeder, inputs), self.device_taps, self.device_capacitors)
        t0 = unix_s(inputs.t_start)
        # the period's loss terms, once for the areas and the whole feeder: the base case's, or with the AC
        # correction those of the last applied setpoints (where its offset starts from: ac_check.iterated_start)
        start = (self.ac_module.iterated_start(feeder_p, self.applied) if self.applied is not None
                 and self.ac_module is not None else None)
        losses = loss_terms(feeder_p) if start is None else start[1]
        self.period_losses = losses
        data = self.builder.period_data(period, t0, inputs.period_s, feeder_p, w_offset=self.w_offset, losses=losses)
        self.day.set_period(feeder_p, w_offset=self.w_offset, losses=losses)
        self.recompute.set_period(data)
        self._set_limits(feeder_p)
        self.inputs, self.feeder_p, self.data = inputs, feeder_p, data
        self._check_feasible(period, feeder_p)
        return {a: encode_period(d) for a, d in data.items()}

    def _check_feasible(self, period: int, feeder_p: Feeder) -> None:
        """Before the period's DOPF: its centralized OPF (the benchmark finish reports, solved here once)
        says whether the period has a feasible point; if not, ``infeasible`` names the limit
        (``model.feasibility``) and the period is ended at once with the fallback (``PeriodSession``)."""
        from extods.model.feasibility import INFEASIBLE_STATUSES, diagnose

        self.central = self.day.centralized()
        self.infeasible = None
        if self.central.status not in INFEASIBLE_STATUSES:
            return
        found = diagnose(feeder_p, self.case.limits, w_offset=self.w_offset, losses=self.period_losses)
        self.infeasible = (f"period {period}: " + (found.message if found is not None else
                           f"the centralized OPF has no feasible point (solver status {self.central.status})"))
        self.infeasible_periods.append({"period": period, "message": self.infeasible})

    def _set_limits(self, feeder_p: Feeder) -> None:
        pv_by_name = {pv.name: pv for pv in feeder_p.pvs}
        for a, lim in self.base_limits.items():
            p_max = [pv_by_name[name].kw_available / len(pv_by_name[name].phases) for name, _ in self.case.pv_phases[a]]
            self.verifier.limits[a] = replace(lim, pv_p_max_kw=np.asarray(p_max, dtype=float))  # type: ignore[index]

    # -- after a period ----------------------------------------------------------------------------
    def setpoint_rows(self, outcome: PeriodOutcome) -> list[tuple[str, str, str, float, float]]:
        return [(pv, self.bus_of.get(pv, ""), ph, p, q) for a in sorted(outcome.setpoints)
                for pv, ph, p, q in outcome.setpoints[a]]

    def _strategy(self, rows, strategy: str, track: str | None = None) -> tuple[StrategyResult, Any]:
        """One OpenDSS solve of the period with the PV units run by ``strategy``, and its metrics
        (``extods.operation.metrics.period_metrics``: the same definitions for the DOPF and the baselines),
        added to the day's totals under ``track`` (the applied setpoints': ``dopf``; default the strategy);
        ``track`` is also whose regulators and capacitors it moves."""
        name = track or strategy
        if self.checker is None or self.inputs is None:
            self.totals.add(name, None)
            return StrategyResult(), None
        from extods.operation.metrics import period_metrics  # reads ac_check: OpenDSS, optional (_ac_module)

        try:
            ac = self.checker.solve(self.inputs, setpoints=rows, strategy=strategy, track=track)
        except Exception:  # an AC solve that fails is reported as such, the day goes on
            self.totals.add(name, None)
            return StrategyResult(), None
        if self.settings.devices == "own-controls":
            ops = self.device_operations.setdefault(track or strategy, {"tap_operations": 0, "capacitor_operations": 0})
            ops["tap_operations"] += ac.tap_operations
            ops["capacitor_operations"] += ac.capacitor_operations
        counted = self.taps.operations(name, ac.tap_ratios_pu, ac.tap_steps_pu)  # from the taps the solve reports
        m = period_metrics(ac, period=self.inputs.period, period_s=self.settings.period_s,
                           tap_operations=ac.tap_operations if self.settings.devices == "own-controls" else counted)
        self.totals.add(name, m)
        return StrategyResult.of(m), ac

    def finish(self, outcome: PeriodOutcome, *, total_time_s: float) -> PeriodRow:
        """Check the applied setpoints in OpenDSS, solve the period's centralized OPF and baselines; one row."""
        assert self.inputs is not None
        rows = self.setpoint_rows(outcome)
        volt_var = outcome.fallback_used == "volt-var"
        pv_output = {(pv, ph): (p, q) for pv, _bus, ph, p, q in rows}
        linear: LinearState | None = None if volt_var else self.day.powerflow(pv_output)
        applied, ac = self._strategy(None if volt_var else rows, "volt-var" if volt_var else "setpoints", "dopf")
        if ac is not None and self.settings.devices == "own-controls":  # the next period's model at these taps
            self.device_taps, self.device_capacitors = dict(ac.taps), dict(ac.capacitors_on)
        central = self.central if self.settings.reference else None
        strategies: dict[str, StrategyResult] = {}
        for name in self.settings.baseline_strategies if self.settings.baselines else ():
            strategies[name] = self._strategy(None, name)[0]
        strategies["dopf"] = applied
        if self.settings.ac_correction and ac is not None and self.ac_module is not None:
            # at the devices the AC solve ended with (own controls: the taps the next period's model takes),
            # so that the offset holds the model's error, not the tap change the next model already has
            moved = apply_devices(self.feeder_p, self.device_taps, self.device_capacitors)
            start = None if volt_var else self.ac_module.iterated_start(moved, pv_output)
            if start is not None:  # the offset of the model's own fixed point at these setpoints
                self.w_offset = dict(self.ac_module.ac_correction(start[0], ac))
            elif moved is not self.feeder_p:  # own controls: the period's model at the taps the solve ended with
                from extods.model.lindist import powerflow_state

                model, x = powerflow_state(moved, None if volt_var else pv_output, losses=self.period_losses,
                                           w_offset=self.w_offset)
                model_w = {node: float(x[i]) for i, node in enumerate(model.nodes)}
                self.w_offset = dict(self.ac_module.ac_correction(model_w, ac, previous=self.w_offset))
            else:
                base = linear if linear is not None else self.day.powerflow(None)
                self.w_offset = dict(self.ac_module.ac_correction(base.w, ac, previous=self.w_offset))
            self.applied = None if start is None else pv_output
            self.corrections.append(max((abs(v) for v in self.w_offset.values()), default=0.0))
        objective = NAN
        if outcome.converged and linear is not None:
            objective = linear.objective
        row = PeriodRow(
            period=outcome.period, t_start=self.inputs.t_start.isoformat(), converged=outcome.converged,
            iterations=outcome.iterations, total_time_s=total_time_s, objective=objective,
            centralized_objective=NAN if central is None or central.objective is None else float(central.objective),
            ac_v_min_pu=applied.v_min_pu, ac_v_max_pu=applied.v_max_pu, ac_nodes_outside=applied.nodes_outside,
            curtailed_kwh=applied.curtailed_kwh, fallback_used=outcome.fallback_used, status=outcome.status,
            k_first=outcome.k_first,
            ready_s=NAN if outcome.ready_at is None else outcome.ready_at - outcome.started_at,
            missing_areas=" ".join(map(str, outcome.missing)), ac_objective=applied.objective,
            reactive_kvarh=applied.reactive_kvarh,
            linear_v_min_pu=NAN if linear is None else linear.v_min_pu,
            linear_v_max_pu=NAN if linear is None else linear.v_max_pu,
            data_changes=sum(d.changes for d in self.data.values()), measured_areas=self.measured_areas,
            bad_measurements=self.period_bad_measurements,
            tap_operations=0 if ac is None else ac.tap_operations,
            capacitor_operations=0 if ac is None else ac.capacitor_operations,
            band_violation_pu=NAN if linear is None else linear.band_violation_pu,
            strategies=strategies,
        )
        self.rows.append(row)
        return row


PeriodFn = Callable[[PeriodRow], None]


def operation_summary(day: OperationDay, machine: CoordinatorMachine, *, mode: str, status: str,
                      wall_time_s: float, extra: Mapping[str, Any] | None = None,
                      cold_iterations: list[int] | None = None) -> dict[str, Any]:
    """operation_summary.json: the day's settings, per-strategy metrics, warm-start statistics, the run."""
    from extods.operation.metrics import day_summary  # reads ac_check: OpenDSS, optional (_ac_module)

    case, st = day.case, day.settings
    settings = {
        "mode": mode, "case": case.config.name, "status": status, "periods": st.periods, "period_s": st.period_s,
        "start": st.start.isoformat(), "deadline_s": st.deadline_s, "fallback": st.fallback,
        "warm_start": st.warm_start, "ac_correction": st.ac_correction, "policy": machine.policy.describe(),
        "admm": machine.consensus.describe(), **stopping_rule_of(case.config).summary_keys(),
        "areas": len(case.specs),
        "ac_check": day.checker is not None, "devices": st.devices,
        "v_band_pu": [case.limits.v_min_pu, case.limits.v_max_pu],  # the band the AC check counts nodes outside
        "opf_objective": case.objective.as_wire(),  # what every period's OPF minimised (docs/model.md)
    }
    out = day_summary(day.rows, settings=settings, cold_iterations=cold_iterations, corrections=day.corrections,
                      totals=day.totals)
    out["wall_time_s"] = wall_time_s
    out["infeasible_periods"] = list(day.infeasible_periods)
    out["coordinator_counters"] = {k: int(v) for k, v in sorted(machine.counters.items())}
    out["bad_measurements"] = {str(a): int(n) for a, n in sorted(day.bad_measurements.items())}
    out["device_operations"] = device_operations(day)
    out.update(extra or {})
    return out


def device_operations(day: OperationDay) -> dict[str, Any]:
    """operation_summary.json ``device_operations``: the day's tap and capacitor operations, the applied
    setpoints' (``dopf``) and each baseline's, each on its own regulators (zero with devices = "fixed")."""
    strategies = {name: dict(ops) for name, ops in sorted(day.device_operations.items())}
    dopf = strategies.get("dopf", {"tap_operations": 0, "capacitor_operations": 0})
    return {"devices": day.settings.devices, "tap_operations": dopf["tap_operations"],
            "capacitor_operations": dopf["capacitor_operations"], "strategies": strategies}


def write_operation_files(out_dir: Path, summary: Mapping[str, Any], *, plots: bool = True) -> list[Path]:
    """operation_summary.json (atomically), report.md and the figures of a day's folder (none for a day that
    ended before its first period finished: there is nothing to draw)."""
    write_json(out_dir / "operation_summary.json", dict(summary))
    if not plots or not summary.get("periods_run"):
        return []
    try:
        from extods.plots.operation import plot_operation
    except ImportError:  # a build without the figures
        return []
    return plot_operation(out_dir)
