"""The LinDist3Flow power flow: the whole feeder with its PV outputs fixed, and its loss-term fixed point.

``powerflow_state`` solves with the loss terms it is given (the base case's by default);
``iterated_powerflow`` re-linearises the loss terms at its own solution until they stop moving (a fixed
point of the model itself, no OpenDSS), and refuses an operating point where they never settle.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import scipy.sparse.linalg as spla

from extods.feeder.model import Feeder
from extods.model.lindist.build import build_model
from extods.model.lindist.layout import LinDistModel, PVOutput, pv_vector
from extods.model.lindist.losses import LossSolution, apply_losses, solve_losses
from extods.model.lindist.terms import LossTerms, Node, nominal_phasors
from extods.model.lindist.validity import ModelRangeError, check_w_nonnegative

#: the iterated power flow's limits: loss terms that move by less than this (pu) have settled
ITERATE_TOL_PU = 1e-9
ITERATE_MAX = 200


def solve_fixed_pv(model: LinDistModel, x: np.ndarray) -> np.ndarray:
    """Fill the state part of ``x`` (PV entries already set) from the power flow rows; refuse w < 0."""
    feeder = model.feeder
    n_state = model.n_nodes + 2 * model.n_flows
    a = model.a_eq.tocsr()[: model.n_flow_rows].tocsc()
    a_state = a[:, :n_state]
    if a_state.shape[0] != a_state.shape[1]:
        raise ValueError(
            f"feeder {feeder.name!r}: power flow system is {a_state.shape[0]}x{a_state.shape[1]};"
            " is every bus reachable from the source through closed branches?"
        )
    x[:n_state] = spla.spsolve(a_state, model.b_eq[: model.n_flow_rows] - a[:, n_state:] @ x[n_state:])
    check_w_nonnegative(model, x[: model.n_nodes])
    return x


def powerflow_state(
    feeder: Feeder,
    pv_output: PVOutput | None = None,
    *,
    use_pv: bool = True,
    losses: LossTerms | str | None = "auto",
    w_offset: Mapping[Node, float] | None = None,
) -> tuple[LinDistModel, np.ndarray]:
    """The whole-feeder model and its solution vector with PV outputs fixed.

    ``pv_output[(pv, phase)] = (p_kw, q_kvar)``; without it every PV runs at its available power,
    unity power factor (``use_pv=False``: all PV off). Fixing the PV outputs makes the system square.
    ``losses``: as ``build_model`` (pass the prepared case's to avoid recomputing them). ``w_offset``: an
    AC offset correction (see build_model). A solution with w < 0 is refused (``ModelRangeError``).
    """
    model = build_model(feeder, losses=losses, w_offset=w_offset)
    return model, solve_fixed_pv(model, pv_vector(model, pv_output, use_pv=use_pv))


def iterated_powerflow(
    feeder: Feeder,
    pv_output: PVOutput | None = None,
    *,
    use_pv: bool = True,
    iterations: int = ITERATE_MAX,
    tol: float = ITERATE_TOL_PU,
) -> tuple[LinDistModel, np.ndarray, LossSolution]:
    """The power flow with loss terms re-linearised at its own solution until they settle.

    Unlike ``powerflow_state`` (the base case's terms, wherever the PV units are), the terms are those of
    this operating point. Loss terms that do not settle within ``iterations`` are refused with
    ``ModelRangeError`` naming the branch phase of the largest loss: the model has no fixed point there.
    """
    nominal = nominal_phasors(feeder)
    model = build_model(feeder, losses=None, nominal=nominal)
    x = pv_vector(model, pv_output, use_pv=use_pv)
    solution = solve_losses(model, iterations=iterations, tol=tol, nominal=nominal, x_pv=x, fall_back=False)
    if not solution.status.converged:
        st = solution.status
        where = f"; largest loss at branch {st.worst_flow[0]} phase {st.worst_flow[1]}" if st.worst_flow else ""
        how = (f"still moving by {st.last_change_pu:.3g} pu" if np.isfinite(st.last_change_pu) else "diverged")
        raise ModelRangeError(
            f"feeder {feeder.name!r}: the loss terms do not settle at this operating point ({how} after "
            f"{st.iterations} iterations{where}): LinDist3Flow has no fixed point here (docs/model.md, "
            "\"Validity\"); refused"
        )
    apply_losses(model, solution.terms)
    return model, solve_fixed_pv(model, x), solution


def solve_powerflow(
    feeder: Feeder,
    pv_output: PVOutput | None = None,
    *,
    use_pv: bool = True,
    losses: LossTerms | str | None = "auto",
) -> dict[Node, float]:
    """LinDist3Flow node voltage magnitudes in pu with PV outputs fixed (see ``powerflow_state``)."""
    model, x = powerflow_state(feeder, pv_output, use_pv=use_pv, losses=losses)
    return model.voltages_pu(x)
