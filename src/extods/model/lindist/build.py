"""``build_model``: LinDist3Flow as a layout plus its row families, and the AC offset of w on top."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from extods.feeder.model import Feeder
from extods.model.lindist.layout import Layout, LinDistModel, layout_of
from extods.model.lindist.losses import LossSolution, apply_losses, solve_losses
from extods.model.lindist.rows import (
    RowBuilder,
    balance_rows,
    drop_rows,
    linearisation,
    pv_link_rows,
    source_rows,
)
from extods.model.lindist.terms import LossTerms, Node, Nominal, nominal_phasors


def assemble(feeder: Feeder, layout: Layout, losses: LossTerms, nominal: Nominal | None) -> LinDistModel:
    """The model's rows, family by family (balance, drop, source, PV links), with ``losses`` as constants."""
    lin = linearisation(feeder, layout, nominal)
    rows = RowBuilder()
    balance = balance_rows(rows, layout, feeder, lin, losses)
    drops = drop_rows(rows, layout, feeder, lin, losses)
    sources = source_rows(rows, layout, feeder)
    n_link = pv_link_rows(rows, layout, lin)
    return LinDistModel(
        feeder=feeder,
        nodes=layout.nodes,
        flows=layout.flows,
        pv_phases=layout.pv_phases,
        objective_nodes=[n for n in layout.nodes if n[0] in layout.owned],
        a_eq=rows.matrix(layout.n_vars),
        b_eq=np.asarray(rows.rhs, dtype=float),
        node_index=layout.node_index,
        flow_index=layout.flow_index,
        balance_rows=balance,
        drop_rows=drops,
        n_pv_link_rows=n_link,
        offset_rows=np.array(sorted([*drops.values(), *sources]), dtype=int),
    )


def build_model(
    feeder: Feeder,
    *,
    buses: Iterable[str] | None = None,
    ghost_ties: Sequence[str] = (),
    root_tie: str | None = None,
    losses: LossTerms | str | None = "auto",
    nominal: Nominal | None = None,
    w_offset: Mapping[Node, float] | None = None,
) -> LinDistModel:
    """LinDist3Flow over ``buses`` (default: the whole feeder, rooted at the source with w fixed).

    ``ghost_ties`` names the branches leaving the set towards buses modelled as ghosts;
    ``root_tie`` the branch arriving at the set's root from outside (its flow is kept as the root's
    balance and the root voltage is left free). A set that holds the source fixes w at the source.
    ``nominal``: (phasors, neutral shifts) as ``nominal_phasors`` of the whole feeder gives them.
    ``losses``: the loss terms to add, as the caller computed them once (``PreparedCase.losses``,
    ``feeder_losses``); ``"auto"`` computes the base case's here, every call (it needs the whole feeder);
    None: lossless LinDist3Flow.
    ``w_offset``: the AC offset correction (pu^2 per node, DESIGN "keeping the linear model honest"): the
    model's w at node n becomes ``w_lin(x) + w_offset[n]``. It enters ``b_eq`` only (``w_offset_rhs``), so a
    new period's offset is a data update of the same ``a_eq``; nodes the model lacks are ignored.
    """
    layout = layout_of(feeder, buses, ghost_ties, root_tie)
    if losses == "auto" and buses is None and not ghost_ties and root_tie is None:
        # the whole feeder: its lossless model is the one the loss terms are computed on, so build it once
        nominal = nominal_phasors(feeder) if nominal is None else nominal
        model = assemble(feeder, layout, {}, nominal)
        apply_losses(model, solve_losses(model, nominal=nominal).terms)
    else:
        terms = loss_terms(feeder) if losses == "auto" else losses
        model = assemble(feeder, layout, terms or {}, nominal)  # type: ignore[arg-type]
    if w_offset:
        model.b_eq = model.b_eq + w_offset_rhs(model, w_offset)
        model.w_offset = dict(w_offset)
    return model


def feeder_losses(feeder: Feeder, *, nominal: Nominal | None = None, iterations: int = 30,
                  tol: float = 1e-10) -> LossSolution:
    """The base case's loss terms of the whole feeder (PV units at available power, unity pf), and how their
    fixed point ended: what a prepared case computes once and passes to every model it builds."""
    nominal = nominal_phasors(feeder) if nominal is None else nominal
    return solve_losses(build_model(feeder, losses=None, nominal=nominal), iterations=iterations, tol=tol,
                        nominal=nominal)


def loss_terms(feeder: Feeder, *, iterations: int = 30, tol: float = 1e-10) -> LossTerms:
    """The base case's loss terms (``feeder_losses`` without its status); computed afresh every call."""
    return feeder_losses(feeder, iterations=iterations, tol=tol).terms


def w_offset_rhs(model: LinDistModel, w_offset: Mapping[Node, float]) -> np.ndarray:
    """The change of ``b_eq`` that shifts the model's w by ``w_offset`` (pu^2 per node; others 0).

    Substituting ``w_lin = w - delta`` in a voltage-drop row ``w_j - t^2 w_i + M s = b`` (a coupled
    transformer: ``w_j - sum_k alpha_k w_k``) gives ``b + delta_j - t^2 delta_i``; the source row
    ``w_src = v^2`` gives ``v^2 + delta_src``. The balance rows keep their w terms (voltage-dependent loads
    and capacitors then see the corrected w). So the change is ``A_w delta`` on those rows only.
    """
    delta = np.zeros(model.n_nodes)
    for node, value in w_offset.items():
        i = model.node_index.get(node)
        if i is not None:
            delta[i] = float(value)
    out = np.zeros(len(model.b_eq))
    rows = model.offset_rows
    if len(rows) and delta.any():
        a_w = model.a_eq.tocsr()[rows][:, : model.n_nodes]
        out[rows] = a_w @ delta
    return out
