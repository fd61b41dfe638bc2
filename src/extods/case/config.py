"""The case configuration: a TOML file a person writes, validated by pydantic.

Paths inside a config are relative to the config file. Every error is one line naming the file,
the field and the value. ``docs/config.md`` documents every key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, field_validator, model_validator

from extods.case.operation import OperationSection
from extods.case.stopping_rule import METHOD_STOPPING, StoppingRule, resolve_stopping_rule
from extods.errors import ExtodsError, InputError
from extods.errors.validation import load_toml_model
from extods.feeder.model import Feeder, FeederFormatError, Phase, PVUnit, load_feeder
from extods.wire.fragments import DEFAULT_MAX_DATAGRAM_BYTES, MIN_MAX_DATAGRAM_BYTES


class ConfigError(ExtodsError, ValueError):
    """A configuration that cannot be used; the message is one line."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class WeightsSection(_Section):
    """``[opf.weights]``: the weights of the ``band`` and ``weighted`` objectives (docs/model.md, "Objectives")."""

    voltage: float = Field(1.0, ge=0, description="per pu^2 of (w - 1)^2 per node (objective weighted only)")
    curtailment: float = Field(1.0, ge=0, description="per kWh of available PV energy not produced")
    reactive: float = Field(0.01, ge=0, description="per kvarh of reactive energy, produced or absorbed")
    losses: float = Field(0.1, ge=0, description="per kWh of series losses (the linear model's flows)")
    band_violation: float = Field(100.0, ge=0, description="soft band: per pu^2 of w outside the band per node")


class OPFSection(_Section):
    objective: Literal["voltage", "band", "weighted"] = Field(
        "voltage", description="voltage: sum (w - 1)^2 (the paper's); band: curtailment, reactive power and "
                               "losses inside the band; weighted: weights.voltage x the voltage term + those costs")
    band: Literal["hard", "soft"] = Field(
        "hard", description="hard: the band is a constraint (a case without a feasible point is infeasible); "
                            "soft: an exact penalty per node (weights.band_violation)")
    weights: WeightsSection = Field(default_factory=WeightsSection)
    band_margin_pu: float = Field(
        0.0, ge=0, lt=0.1, description="the OPF keeps |V| this far inside [v_min, v_max] (room for the linear "
                                       "model's error against AC); results still count the band itself")
    v_min_pu: float = Field(0.95, gt=0.5, lt=1.5)
    v_max_pu: float = Field(1.05, gt=0.5, lt=1.5)
    s_base_mva: float | None = Field(
        None, gt=0, description="per-unit power base; sets how rho weighs flows against voltages (default: feeder's)"
    )

    @property
    def limits(self):  # -> VoltageLimits (imported here: the model package need not load with the config)
        from extods.model.qp import VoltageLimits

        return VoltageLimits(self.v_min_pu, self.v_max_pu)

    @property
    def opf_objective(self):  # -> Objective (the model package need not load with the config)
        from extods.model.objective import Objective, ObjectiveWeights

        return Objective(self.objective, self.band, ObjectiveWeights(**self.weights.model_dump()),
                         self.band_margin_pu)


class PVSection(_Section):
    """A PV unit added to the feeder by the case (ratings are totals over its phases)."""

    name: str
    bus: str
    phases: list[Phase]
    kva: float = Field(gt=0)
    kw_available: float = Field(ge=0)


class PartitionSection(_Section):
    areas: int = Field(5, ge=1)
    seed: int = 0
    embedding: Literal["njw", "sklearn"] = Field(
        "njw", description="njw: row-normalised eigenvectors as the paper; sklearn: SpectralClustering's own"
    )
    assignment: dict[str, int] | None = Field(None, description="explicit bus -> area map; overrides clustering")
    balance: float | None = Field(
        None, ge=1.0, description="max/min area size target; moves boundary subtrees between neighbouring areas"
    )


#: the ADMM presets: method name -> (residual balancing, acceleration); ``[admm] balancing`` and ``accelerated``
#: set either setting on its own; ``paper`` is plain ADMM with the paper's stopping rule and one rho
ADMM_PRESETS: dict[str, tuple[bool, bool]] = {
    "plain": (False, False),
    "adaptive": (True, False),
    "accelerated": (False, True),
    "adaptive-accelerated": (True, True),
    "paper": (False, False),
}
ADMM_METHODS = tuple(ADMM_PRESETS)
PAPER_RHO = 50.0  # the paper's one penalty, in pu, when a config with method "paper" names none


def method_implies(method: str) -> dict[str, Any]:
    """The settings a method brings that the config may leave out: its own stopping rule, and ``paper``'s
    one rho (the others' absent rho means per-quantity ``rho_w`` and ``rho_pq_mw``)."""
    return {"stopping": METHOD_STOPPING[method], "rho": PAPER_RHO if method == "paper" else None}


class ADMMSection(_Section):
    """ADMM settings (docs/admm.md). The defaults are the robust ones; the paper's are ``method = "plain"``,
    ``stopping = "paper"``, ``rho = 50``, ``epsilon = 1e-4`` (configs/ieee123_5area.toml states them)."""

    method: Literal["plain", "adaptive", "accelerated", "adaptive-accelerated", "paper"] = Field(
        "adaptive-accelerated",
        description="plain consensus ADMM, residual balancing, over-relaxation + Anderson, or both; paper: plain "
                    "with the paper's stopping rule and one rho")
    stopping: Literal["paper", "physical"] = Field(
        "physical", description="paper: max residual < epsilon (pu); physical: per quantity, Boyd s. 3.3.1 "
                                "(absent: the method's own, docs/config.md)")
    rho: float | None = Field(None, gt=0, description="one penalty for every entry, in pu (the paper's); "
                                                      "absent: rho_w and rho_pq_mw")
    rho_w: float = Field(50.0, gt=0, description="penalty of the voltage entries w (per pu^2)")
    rho_pq_mw: float = Field(0.5, gt=0, description="penalty of the P and Q entries per MW^2 (any power base)")
    epsilon: float = Field(1e-4, gt=0, description="the paper rule's tolerance")
    eps_abs_w: float = Field(1e-6, gt=0, description="physical rule: absolute tolerance of w (pu^2)")
    eps_abs_kw: float = Field(0.01, gt=0, description="physical rule: absolute tolerance of P and Q (kW, kvar)")
    eps_rel: float = Field(1e-5, ge=0, description="physical rule: relative tolerance")
    alpha: float = Field(1.0, gt=0, lt=2, description="over-relaxation factor, any method (1: none; Boyd: 1.5..1.8)")
    acceleration: Literal["anderson", "nesterov"] = Field(
        "anderson", description="accelerated methods: Anderson type II, or Nesterov momentum with restart")
    anderson_memory: int = Field(10, ge=0, description="Anderson memory of the accelerated methods (0: none)")
    anderson_stale: Literal["clear", "skip", "keep"] = Field(
        "skip", description="an iteration with a reused gamma: clear Anderson's memory, skip the sample, or keep it")
    rho_interval: int = Field(5, ge=1, description="adaptive: iterations between rho changes at least")
    rho_mu: float = Field(10.0, gt=1, description="adaptive: residual ratio that triggers a change")
    rho_t: float = Field(2.0, gt=1, description="adaptive: factor of one change")
    rho_range: float = Field(30.0, ge=1, description="adaptive: rho stays within [1/range, range] x its start")
    rho_scope: Literal["quantity", "area"] = Field(
        "quantity", description="adaptive: one rho per quantity (w, P, Q), or one per area and quantity")
    balancing: bool | None = Field(None, description="residual balancing of rho on or off (absent: the method's)")
    accelerated: bool | None = Field(
        None, description="acceleration (``acceleration``: Anderson or Nesterov) on or off (absent: the method's)")
    max_iter: int = Field(1000, ge=1)
    # the settings the config left out and the method filled in (``method_implies``): ``--admm`` replaces them;
    # None until validated (pydantic runs this validator again when the section is put into a CaseConfig)
    _implied: frozenset[str] | None = PrivateAttr(None)

    @model_validator(mode="after")
    def _fill_from_method(self) -> ADMMSection:
        if self._implied is not None:
            return self
        implied = frozenset(name for name in ("stopping", "rho") if name not in self.model_fields_set)
        for name, value in method_implies(self.method).items():
            if name in implied:
                setattr(self, name, value)
        self._implied = implied
        return self

    @property
    def stopping_rule(self) -> StoppingRule:
        """The stopping rule in force (``stopping``) and whether the config named it or the method brought it."""
        explicit = "stopping" not in (self._implied or ()) or self.stopping != METHOD_STOPPING[self.method]
        return resolve_stopping_rule(self.method, explicit=self.stopping if explicit else None)

    @property
    def uses_balancing(self) -> bool:
        """Residual balancing: ``balancing`` if given, else the method preset's."""
        return ADMM_PRESETS[self.method][0] if self.balancing is None else self.balancing

    @property
    def uses_acceleration(self) -> bool:
        """Anderson or Nesterov acceleration: ``accelerated`` if given, else the method preset's."""
        return ADMM_PRESETS[self.method][1] if self.accelerated is None else self.accelerated

    @property
    def method_name(self) -> str:
        """The preset that names the two settings in effect (summary.json's ``admm.method``)."""
        chosen = (self.uses_balancing, self.uses_acceleration)
        return next(name for name, settings in ADMM_PRESETS.items() if settings == chosen)

    @property
    def payload_rho(self) -> float:
        """The scalar rho every configuration payload carries: the agents' QPs start with it and keep it until a
        broadcast carries per-entry rho (the configured ``rho``, else ``rho_w``)."""
        return self.rho if self.rho is not None else self.rho_w


ALGORITHMS = ("admm", "aladin")


class DOPFSection(_Section):
    """The coordination scheme (docs/coordination.md)."""

    algorithm: Literal["admm", "aladin"] = Field(
        "admm", description="consensus ADMM ([admm]) or ALADIN, the second-order method ([aladin])")


class AladinSection(_Section):
    """ALADIN settings (docs/coordination.md). Its proximal penalty is the configuration payload's rho
    (``[admm] rho``, else ``rho_w``)."""

    damping: float = Field(0.5, gt=0, le=1, description="step factor while any area's active set changes "
                                                          "(1: full steps always)")
    damp_on_stall: bool = Field(True, description="damp also after a full step that did not lower the primal "
                                                  "residual by 10 % (full steps cycling)")
    fallback: Literal["admm", "none"] = Field(
        "admm", description="a coupled QP the areas' models cannot meet: one ADMM round instead, or the QP anyway")
    slack_tol_pu: float = Field(1e-5, gt=0, description="largest coupling slack (pu) a coupled QP may need")
    delta: float = Field(1e-9, gt=0, description="coupling slack regularisation, times 1 / rho")
    eps_abs_w: float = Field(1e-6, gt=0, description="stop: every |gamma - tau| and tau change of w within (pu^2)")
    eps_abs_kw: float = Field(0.01, gt=0, description="stop: ... of P and Q within (kW, kvar)")
    max_iter: int = Field(300, ge=1)


class PolicySection(BaseModel):
    """``name`` picks a registered threshold policy; every other key is one of its parameters."""

    model_config = ConfigDict(extra="allow")
    name: str = "wait-all"

    def params(self) -> dict[str, Any]:
        return dict(self.model_extra or {})


class NetworkSection(_Section):
    host: str = "127.0.0.1"
    port: int = Field(47800, ge=0, le=65535)
    register_timeout_s: float = Field(30.0, gt=0)
    max_datagram_bytes: int = Field(
        DEFAULT_MAX_DATAGRAM_BYTES, ge=MIN_MAX_DATAGRAM_BYTES, le=65507,
        description="the largest datagram the coordinator sends; a larger message travels in fragments "
                    "(docs/protocol.md section 18)")
    key_dir: str | None = Field(None, description="folder of area-N.key files (extods keys writes them)")


class SimSection(_Section):
    compute: Literal["measured", "modelled"] = "measured"
    impairment: str | None = None


class ProtocolSection(_Section):
    rebroadcast: Literal["wait-all", "always", "never"] = Field(
        "wait-all", description="re-send an overdue area's broadcast: only under wait-all, always, or never"
    )


class ClockSection(_Section):
    """How the coordinator splits each RTT into downlink and uplink (docs/results.md, "What the clocks can tell")."""

    source: Literal["estimated", "system"] = Field(
        "estimated", description="estimated: NTP-style offset filter (dD, dU only up to the path asymmetry); "
                                 "system: the agents' clocks are disciplined (GPS/PPS, PTP, chrony), dD and dU one way"
    )


class VerifySection(_Section):
    """How the coordinator checks the agents' updates and the final result (docs/config.md)."""

    v_margin_pu: float = Field(0.1, ge=0, description="shared voltages may leave the band by this much")
    flow_margin: float = Field(0.5, ge=0, description="a leaf area's root flow within (1 + this) x its rating")
    flow_floor_kw: float = Field(10.0, ge=0, description="... plus this")
    free_limit: float = Field(1e6, gt=0, description="overflow guard of shared entries the area's QP leaves free")
    pv_tol_kw: float = Field(1e-3, ge=0, description="PV capability slack for solver tolerance, kW ...")
    pv_tol_rel: float = Field(0.05, ge=0, description="... plus this fraction of the phase's rating")
    implausible_limit: int = Field(5, ge=1, description="implausible updates in a row that end the run")
    audit_gamma_tol: float | None = Field(
        None, gt=0, description="final audit: reported gamma vs the coordinator's solve (absent: from the solver's "
        "accuracy, 2 sqrt(2 x 1e-8 max(1, |objective|) / rho) per entry)")
    audit_objective_tol: float = Field(1e-5, gt=0, description="... objective, relative to 1 + |objective|")
    audit_pv_tol_kw: float = Field(1e-2, gt=0, description="... PV setpoints, kW and kvar ...")
    audit_pv_tol_rel: float = Field(0.02, ge=0, description="... plus this fraction of the phase's rating")
    measured_load_max_ratio: float = Field(
        3.0, gt=0, description="an agent's measured load, per leg, within this x the load's nominal |S|")


class CaseConfig(_Section):
    name: str
    feeder: str
    feeder_made_by: str | None = Field(
        None, description="the command that writes the feeder file, named in the error when the file is missing"
    )
    load_scale: float = Field(1.0, gt=0, description="multiplies every load's kW and kvar (e.g. a peak hour)")
    seed: int = 1
    opf: OPFSection = OPFSection()
    pv: list[PVSection] | None = Field(None, description="PV units of the case; absent: the feeder file's own")
    partition: PartitionSection = PartitionSection()
    admm: ADMMSection = ADMMSection()
    dopf: DOPFSection = DOPFSection()
    aladin: AladinSection = AladinSection()
    policy: PolicySection = PolicySection()
    network: NetworkSection = NetworkSection()
    sim: SimSection = SimSection()
    protocol: ProtocolSection = ProtocolSection()
    clock: ClockSection = ClockSection()
    verify: VerifySection = VerifySection()
    operation: OperationSection = Field(default_factory=OperationSection)

    # set by load_config: the folder relative paths are resolved against
    base_dir: Path = Field(Path("."), exclude=True)
    source_path: Path | None = Field(None, exclude=True)

    @field_validator("pv")
    @classmethod
    def _unique_pv(cls, value: list[PVSection] | None) -> list[PVSection] | None:
        if value is not None:
            names = [p.name for p in value]
            dup = {n for n in names if names.count(n) > 1}
            if dup:
                raise ValueError(f"PV names repeat: {sorted(dup)}")
        return value

    def resolve(self, path: str) -> Path:
        p = Path(path)
        return p if p.is_absolute() else (self.base_dir / p)

    @property
    def feeder_path(self) -> Path:
        return self.resolve(self.feeder)

    def load_case_feeder(self) -> Feeder:
        """The feeder with the case's PV units (one-line ConfigError on any problem)."""
        where = self.source_path or "config"
        if self.feeder_made_by and not self.feeder_path.is_file():
            raise ConfigError(
                f"{where}: feeder: {self.feeder_path}: no such file; `{self.feeder_made_by}` writes it"
            )
        try:
            feeder = load_feeder(self.feeder_path)
        except FeederFormatError as exc:
            raise ConfigError(f"{where}: feeder: {exc}") from None
        if self.opf.s_base_mva is not None:
            feeder = feeder.model_copy(update={"s_base_mva": self.opf.s_base_mva})
        if self.load_scale != 1.0:
            feeder = feeder.model_copy(deep=True)
            for load in feeder.loads:
                load.kw = [x * self.load_scale for x in load.kw]
                load.kvar = [x * self.load_scale for x in load.kvar]
        if self.pv is None:
            return feeder
        pvs = [PVUnit(name=p.name, bus=p.bus, phases=p.phases, kva_rating=p.kva, kw_available=p.kw_available)
               for p in self.pv]
        for i, pv in enumerate(pvs):
            try:
                bus = feeder.bus(pv.bus)
            except KeyError:
                raise ConfigError(f"{where}: pv.{i}.bus: no bus {pv.bus!r} in {self.feeder_path.name}") from None
            if not set(pv.phases) <= set(bus.phases):
                raise ConfigError(f"{where}: pv.{i}.phases: {pv.phases} not all on bus {pv.bus!r} ({bus.phases})")
        return feeder.with_pvs(pvs)


def with_admm_method(cfg: CaseConfig, method: str) -> CaseConfig:
    """The config with ``[admm] method`` replaced (``--admm``). The method brings its own stopping rule (and
    ``paper`` its one rho, 50) unless the config names one explicitly: the settings the config left out follow
    the new method (``method_implies``), those it states stay."""
    if method not in ADMM_METHODS:
        raise InputError(f"--admm {method!r}: must be one of {', '.join(ADMM_METHODS)}")
    presets_only = {"balancing": None, "accelerated": None}  # the preset decides both settings
    implied = {name: value for name, value in method_implies(method).items() if name in (cfg.admm._implied or ())}
    cfg = cfg.model_copy()
    cfg.admm = cfg.admm.model_copy(update={"method": method, **presets_only, **implied})
    return cfg


def with_algorithm(cfg: CaseConfig, algorithm: str) -> CaseConfig:
    """The config with ``[dopf] algorithm`` replaced (``--algorithm``)."""
    if algorithm not in ALGORITHMS:
        raise InputError(f"--algorithm {algorithm!r}: must be one of {', '.join(ALGORITHMS)}")
    cfg = cfg.model_copy()
    cfg.dopf = cfg.dopf.model_copy(update={"algorithm": algorithm})
    return cfg


def stopping_rule_of(cfg: CaseConfig) -> StoppingRule:
    """The stopping rule a run of ``cfg`` uses, and who chose it: what every run prints at its start and writes
    into its summary (``StoppingRule.summary_keys``). Another algorithm resolves its own here
    (``resolve_stopping_rule`` with its method and rule)."""
    if cfg.dopf.algorithm == "aladin":  # ALADIN's own rule (docs/coordination.md, "Stopping rule")
        return resolve_stopping_rule("aladin", explicit=None, own="aladin")
    return cfg.admm.stopping_rule


def with_objective(cfg: CaseConfig, objective: str | None = None, band: str | None = None) -> CaseConfig:
    """The config with ``[opf] objective`` and/or ``band`` replaced (``--objective``, ``--band``)."""
    from extods.model.objective import BANDS, OBJECTIVES

    update: dict[str, str] = {}
    if objective is not None:
        if objective not in OBJECTIVES:
            raise InputError(f"--objective {objective!r}: must be one of {', '.join(OBJECTIVES)}")
        update["objective"] = objective
    if band is not None:
        if band not in BANDS:
            raise InputError(f"--band {band!r}: must be one of {', '.join(BANDS)}")
        update["band"] = band
    cfg = cfg.model_copy()
    cfg.opf = cfg.opf.model_copy(update=update)
    return cfg


def load_config(path: str | Path) -> CaseConfig:
    """Read and validate a case config; raises ConfigError with one line naming file and field."""
    cfg = load_toml_model(path, CaseConfig, ConfigError)
    cfg.base_dir = Path(path).resolve().parent
    cfg.source_path = Path(path)
    return cfg


def default_config_for_feeder(feeder_path: str | Path, *, areas: int = 5) -> CaseConfig:
    """The default settings (the robust ADMM defaults, wait-all) around a bare feeder file (its own PV units), for
    ``--feeder`` runs."""
    feeder_path = Path(feeder_path).resolve()
    name = Path(feeder_path.name.removesuffix(".gz")).stem  # ieee9500.json.gz -> ieee9500
    cfg = CaseConfig(name=name, feeder=str(feeder_path), partition=PartitionSection(areas=areas))
    cfg.base_dir = feeder_path.parent
    return cfg
