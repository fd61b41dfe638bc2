"""Everything the coordinator side prepares before a run, shared by the simulator and the live runtime.

config -> feeder with the case's PV units -> partition -> per area: the spec, the configuration
payload, its positions in the global consensus vector and its PV phases -> the starting tau (the
LinDist3Flow power flow with PV off, so the first local solves start near a physical point). The base
case's loss terms are computed once here and passed to every model built from the case; where that power
flow or the loss terms leave the linear model's range, ``model_warnings`` says so (one line each).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from extods.admm.acceleration import AndersonSettings, NesterovSettings
from extods.admm.consensus import ADMMMethod, ConsensusState
from extods.admm.penalty import BalancingSettings, entry_rho
from extods.admm.stopping import Quantities, Tolerances
from extods.aladin.coupled import AladinMethod, AladinState
from extods.area.payload import AreaSpec, build_payload
from extods.case.config import ADMMSection, CaseConfig, ConfigError
from extods.feeder.model import Feeder
from extods.model.lindist import LossTerms, ModelRangeError, feeder_losses, powerflow_state, validity_warnings
from extods.model.qp import VoltageLimits
from extods.partition import (
    Partition,
    SharedKey,
    area_shared_index,
    area_shared_keys,
    partition_feeder,
    shared_keys,
)


@dataclass
class PreparedCase:
    config: CaseConfig
    feeder: Feeder
    partition: Partition
    specs: dict[int, AreaSpec]
    payloads: dict[int, bytes]
    index: dict[int, np.ndarray]
    pv_phases: dict[int, tuple[tuple[str, str], ...]]
    tau0: np.ndarray
    shared_keys: tuple[SharedKey, ...] = ()  # the global consensus entries: what each position of tau0 is
    losses: LossTerms = field(default_factory=dict)  # the base case's loss terms, computed once (feeder_losses)
    model_warnings: tuple[str, ...] = ()  # where the linear model leaves its range (docs/model.md, "Validity")

    @property
    def limits(self) -> VoltageLimits:
        return self.config.opf.limits

    @property
    def objective(self):  # -> Objective
        """What every QP of the case minimises (``[opf] objective``, ``band``, ``[opf.weights]``)."""
        return self.config.opf.opf_objective

    @property
    def quantities(self) -> Quantities:
        """Which consensus entry is w, P or Q, and the power base: what the coordinator's ADMM needs."""
        return Quantities.from_names([k.quantity for k in self.shared_keys], self.feeder.s_base_mva * 1000.0)

    def admm_method(self) -> ADMMMethod:
        return admm_method(self.config.admm, self.quantities)

    def start_consensus(self) -> ConsensusState | AladinState:
        """The coordinator's state at the start: ADMM with the case's method, or ALADIN (``[dopf] algorithm``)."""
        if self.config.dopf.algorithm == "aladin":
            return AladinState.start(self.index, self.config.admm.payload_rho, self.tau0, self.aladin_method())
        return ConsensusState.start(self.index, self.config.admm.payload_rho, self.tau0, self.admm_method())

    def aladin_method(self) -> AladinMethod:
        a = self.config.aladin
        return AladinMethod(tolerances=Tolerances(eps_abs_w=a.eps_abs_w, eps_abs_kw=a.eps_abs_kw),
                            quantities=self.quantities, damping=a.damping, damp_on_stall=a.damp_on_stall, delta=a.delta,
                            slack_tol_pu=a.slack_tol_pu, fallback=a.fallback)

    @cached_property
    def centralized(self):  # -> CentralizedResult; imported lazily (cvxpy is slow to import)
        from extods.model.centralized import solve_centralized

        return solve_centralized(self.feeder, self.limits, losses=self.losses, objective=self.objective)


def prepare_case(cfg: CaseConfig, *, areas: int | None = None) -> PreparedCase:
    """Partition the case's feeder and build every area's configuration (ConfigError on bad input)."""
    feeder = cfg.load_case_feeder()
    n_areas = cfg.partition.areas if areas is None else areas
    if n_areas < 1:
        raise ConfigError(f"{cfg.source_path or cfg.name}: the number of areas must be >= 1, got {n_areas}")
    where = cfg.source_path or cfg.name
    try:
        partition = partition_feeder(feeder, n_areas, seed=cfg.partition.seed, assignment=cfg.partition.assignment,
                                     embedding=cfg.partition.embedding, balance=cfg.partition.balance)
    except ValueError as exc:
        raise ConfigError(f"{where}: partition: {exc}") from None
    keys = shared_keys(partition)
    limits = cfg.opf.limits
    losses = feeder_losses(feeder)
    specs, payloads, index, pv_phases = {}, {}, {}, {}
    for area in partition.areas:
        a = area.area
        spec = AreaSpec(
            area=a,
            buses=tuple(area.buses),
            ghost_ties=tuple(t.branch for t in area.ties_out),
            root_tie=area.ties_in[0].branch if area.ties_in else None,
            shared_keys=tuple((k.quantity, k.branch, k.bus, k.phase) for k in area_shared_keys(partition, a)),
        )
        specs[a] = spec
        pv_phases[a] = feeder.pv_phase_order(area.buses)  # pinned in the payload; the agent's model must match
        payloads[a] = build_payload(feeder, spec, rho=cfg.admm.payload_rho, limits=limits, pv_phases=pv_phases[a],
                                    losses=losses.terms, objective=cfg.opf.opf_objective)
        index[a] = np.asarray(area_shared_index(partition, a), dtype=int)
    try:
        model, x = powerflow_state(feeder, use_pv=False, losses=losses.terms)
    except ModelRangeError as exc:  # w < 0 with PV off
        raise ConfigError(f"{where}: {exc}") from None
    tau0 = x[[model.quantity_index(k.quantity, k.branch, k.bus, k.phase) for k in keys]]
    warnings = tuple(validity_warnings(model, x, losses.status))
    return PreparedCase(cfg, feeder, partition, specs, payloads, index, pv_phases, tau0, keys, losses.terms, warnings)


def admm_method(admm: ADMMSection, quantities: Quantities) -> ADMMMethod:
    """The coordinator's ADMM method from the config's [admm] section (docs/admm.md)."""
    rho = None if admm.rho is not None else entry_rho(quantities, rho_w=admm.rho_w, rho_pq_mw=admm.rho_pq_mw)
    adaptive, accelerated = admm.uses_balancing, admm.uses_acceleration
    return ADMMMethod(
        stopping=admm.stopping,
        tolerances=Tolerances(admm.eps_abs_w, admm.eps_abs_kw, admm.eps_rel),
        quantities=quantities,
        rho=rho,
        balancing=BalancingSettings(mu=admm.rho_mu, t=admm.rho_t, interval=admm.rho_interval, scope=admm.rho_scope,
                                    rho_min_ratio=1.0 / admm.rho_range)
        if adaptive else None,
        alpha=admm.alpha,
        anderson=(AndersonSettings(memory=admm.anderson_memory, stale=admm.anderson_stale)
                  if accelerated and admm.acceleration == "anderson" and admm.anderson_memory > 0 else None),
        nesterov=NesterovSettings() if accelerated and admm.acceleration == "nesterov" else None,
        name=admm.method_name,
    )
