"""LinDist3Flow: the linearised unbalanced branch flow model as sparse linear equalities.

One builder serves the whole feeder (centralized OPF, power flow) and a single area of a partition
(the ADMM subproblem). The variable vector is laid out as

    x = [ w (one per node) | P (one per branch phase) | Q (same) | p_pv (one per PV phase) | q_pv ]

with w = |V|^2 in pu^2, flows the sending-end active/reactive power per phase in pu of the feeder's
S base, and PV outputs in the same unit (positive = injection). See docs/model.md for the equations
and the sign conventions, which the OpenDSS comparison in the tests pins down.

An area (DESIGN.md section 2) holds its own buses; for a tie i->j leaving the area it also models
bus j as a *ghost* (its voltage by the drop over the tie, the tie flow free: the flow into the
neighbour acts as a load), and for the tie arriving at its root it models the tie flow as the
balance at the root, with the root voltage free. Both end areas of a tie therefore hold w_j, P_ij
and Q_ij: the consensus variables.

The package: ``terms`` (impedances, drop operators, nominal phasors, loads and shunts), ``layout`` (what a
model holds and where in x), ``rows`` (one function per row family: balance, drop, source, PV links),
``losses`` (the loss terms' evaluator and fixed point), ``build`` (``build_model``, a short composition),
``powerflow`` (fixed PV outputs, and the iterated power flow), ``pv`` (each unit's output as OpenDSS runs it)
and ``validity`` (where the model stops being a power flow: thresholds, warnings, refusals).
"""

from extods.feeder.model import PHASES
from extods.model.lindist.build import build_model, feeder_losses, loss_terms, w_offset_rhs
from extods.model.lindist.layout import LinDistModel, PVOutput, PVPhase, pv_vector
from extods.model.lindist.losses import LossSolution
from extods.model.lindist.powerflow import iterated_powerflow, powerflow_state, solve_powerflow
from extods.model.lindist.terms import (
    GAMMA,
    LOAD_W_SPLIT,
    LossTerms,
    Node,
    Nominal,
    capacitor_pu,
    coupling_terms,
    drop_matrices,
    impedance_pu,
    line_charging_pu,
    mutual_matrices,
    mutual_pu,
    nodal_load_pu,
    nodal_load_terms,
    nominal_phasors,
)
from extods.model.lindist.validity import (
    MAX_DROP_FRACTION,
    LossStatus,
    ModelRangeError,
    drop_warnings,
    loss_warnings,
    print_warnings,
    validity_warnings,
)

__all__ = [
    "GAMMA",
    "LOAD_W_SPLIT",
    "MAX_DROP_FRACTION",
    "PHASES",
    "LinDistModel",
    "LossSolution",
    "LossStatus",
    "LossTerms",
    "ModelRangeError",
    "Node",
    "Nominal",
    "PVOutput",
    "PVPhase",
    "build_model",
    "capacitor_pu",
    "coupling_terms",
    "drop_matrices",
    "drop_warnings",
    "feeder_losses",
    "impedance_pu",
    "iterated_powerflow",
    "line_charging_pu",
    "loss_terms",
    "loss_warnings",
    "mutual_matrices",
    "mutual_pu",
    "nodal_load_pu",
    "nodal_load_terms",
    "nominal_phasors",
    "powerflow_state",
    "print_warnings",
    "pv_vector",
    "solve_powerflow",
    "validity_warnings",
    "w_offset_rhs",
]
