"""The area QP in a standard form, as the configuration payload carries it (docs/protocol.md section 9).

    min  0.5 sum_i p_diag_i x_i^2 + q0 @ x + const
    s.t. A_eq x = b_eq,   lb <= x <= ub,   sqrt(x[soc_p_j]^2 + x[soc_q_j]^2) <= soc_s_j  (every j)

plus the positions of the shared (consensus) entries in x and of every PV phase's p and q. With it,
an agent in any language needs a QP solver and nothing of the power-system model; the project's own
agent rebuilds the QP from the feeder data in the payload and refuses a configuration whose QP
differs from its own (``compare_qp``). Arrays travel packed as ``extods.protocol.packing`` packs them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from extods.protocol.packing import F8, U4, pack_f8, pack_u4, unpack_array

QP_FORMAT = 1


@dataclass(frozen=True)
class StandardQP:
    """One area's QP (no ADMM terms) and how to read its solution."""

    variables: tuple[str, ...]
    p_diag: np.ndarray
    q0: np.ndarray
    const: float
    a_eq: sp.csr_matrix
    b_eq: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    soc_s: np.ndarray
    soc_p: np.ndarray
    soc_q: np.ndarray
    shared: np.ndarray
    pv_phases: tuple[tuple[str, str, str], ...]  # (pv, bus, phase) of soc cone j / PV phase j
    s_base_kw: float

    @property
    def n(self) -> int:
        return len(self.variables)


def variable_names(model: Any) -> tuple[str, ...]:
    """``w/bus.phase``, ``P/branch.phase``, ``Q/branch.phase``, ``p_pv/pv.phase``, ``q_pv/pv.phase`` in x order
    (an objective's own variables follow: ``standard_qp`` appends the QP's ``extra_variables``)."""
    names = [f"w/{bus}.{ph}" for bus, ph in model.nodes]
    names += [f"P/{br}.{ph}" for br, ph in model.flows]
    names += [f"Q/{br}.{ph}" for br, ph in model.flows]
    names += [f"p_pv/{p.pv}.{p.phase}" for p in model.pv_phases]
    names += [f"q_pv/{p.pv}.{p.phase}" for p in model.pv_phases]
    return tuple(names)


def standard_qp(model: Any, qp: Any, shared_index: np.ndarray) -> StandardQP:
    """The standard form of a LinDist3Flow area model, its OPF QP and its shared-entry positions."""
    return StandardQP(
        variables=variable_names(model) + tuple(getattr(qp, "extra_variables", ())),
        p_diag=np.asarray(qp.p_diag, dtype=float),
        q0=np.asarray(qp.q, dtype=float),
        const=float(qp.const),
        a_eq=sp.csr_matrix(qp.a_eq),
        b_eq=np.asarray(qp.b_eq, dtype=float),
        lb=np.asarray(qp.lb, dtype=float),
        ub=np.asarray(qp.ub, dtype=float),
        soc_s=np.asarray(qp.soc_s, dtype=float),
        soc_p=np.asarray(qp.soc_p, dtype=np.int64),
        soc_q=np.asarray(qp.soc_q, dtype=np.int64),
        shared=np.asarray(shared_index, dtype=np.int64),
        pv_phases=tuple((p.pv, p.bus, p.phase) for p in model.pv_phases),
        s_base_kw=float(model.feeder.s_base_mva * 1000.0),
    )


def qp_section(qp: StandardQP) -> dict[str, Any]:
    """The payload's ``qp`` map."""
    coo = qp.a_eq.tocoo()
    order = np.lexsort((coo.col, coo.row))  # row-major, columns ascending
    return {
        "format": QP_FORMAT,
        "n": qp.n,
        "variables": list(qp.variables),
        "p_diag": pack_f8(qp.p_diag),
        "q0": pack_f8(qp.q0),
        "const": qp.const,
        "a_eq": {"m": int(qp.a_eq.shape[0]), "row": pack_u4(coo.row[order]), "col": pack_u4(coo.col[order]),
                 "val": pack_f8(coo.data[order])},
        "b_eq": pack_f8(qp.b_eq),
        "lb": pack_f8(qp.lb),
        "ub": pack_f8(qp.ub),
        "soc": {"s": pack_f8(qp.soc_s), "p": pack_u4(qp.soc_p), "q": pack_u4(qp.soc_q)},
        "shared": pack_u4(qp.shared),
        "pv_phases": [list(p) for p in qp.pv_phases],
        "s_base_kw": qp.s_base_kw,
    }


def _arr(value: Any, dtype: np.dtype, length: int | None, name: str) -> np.ndarray:
    return unpack_array(value, dtype, f"qp.{name}", length)


def read_qp_section(section: Any) -> StandardQP:
    """The StandardQP of a payload's ``qp`` map; ValueError (one line, naming the field) if malformed."""
    if not isinstance(section, dict):
        raise ValueError("qp must be a map")
    try:
        if section["format"] != QP_FORMAT:
            raise ValueError(f"qp.format {section['format']!r} is not {QP_FORMAT}")
        n = int(section["n"])
        variables = tuple(str(v) for v in section["variables"])
        if len(variables) != n:
            raise ValueError(f"qp.variables has {len(variables)} names, expected n = {n}")
        a = section["a_eq"]
        m = int(a["m"])
        row, col = _arr(a["row"], U4, None, "a_eq.row"), _arr(a["col"], U4, None, "a_eq.col")
        val = _arr(a["val"], F8, len(row), "a_eq.val")
        if len(col) != len(row) or (len(row) and (row.max() >= m or col.max() >= n)):
            raise ValueError("qp.a_eq has entries outside its m x n shape")
        soc = section["soc"]
        soc_s = _arr(soc["s"], F8, None, "soc.s")
        soc_p, soc_q = _arr(soc["p"], U4, len(soc_s), "soc.p"), _arr(soc["q"], U4, len(soc_s), "soc.q")
        shared = _arr(section["shared"], U4, None, "shared")
        for name, idx in (("soc.p", soc_p), ("soc.q", soc_q), ("shared", shared)):
            if len(idx) and idx.max() >= n:
                raise ValueError(f"qp.{name} points outside x (n = {n})")
        pv_phases = tuple((str(r[0]), str(r[1]), str(r[2])) for r in section["pv_phases"])
        if len(pv_phases) != len(soc_s):
            raise ValueError(f"qp.pv_phases has {len(pv_phases)} rows, qp.soc {len(soc_s)} cones")
        return StandardQP(
            variables=variables,
            p_diag=_arr(section["p_diag"], F8, n, "p_diag"),
            q0=_arr(section["q0"], F8, n, "q0"),
            const=float(section["const"]),
            a_eq=sp.csr_matrix((val, (row, col)), shape=(m, n)),
            b_eq=_arr(section["b_eq"], F8, m, "b_eq"),
            lb=_arr(section["lb"], F8, n, "lb"),
            ub=_arr(section["ub"], F8, n, "ub"),
            soc_s=soc_s,
            soc_p=soc_p,
            soc_q=soc_q,
            shared=shared,
            pv_phases=pv_phases,
            s_base_kw=float(section["s_base_kw"]),
        )
    except (KeyError, TypeError, IndexError) as exc:
        raise ValueError(f"qp field {exc} is missing or malformed") from None


def compare_qp(mine: StandardQP, theirs: StandardQP, *, rtol: float = 1e-9, atol: float = 1e-12) -> str | None:
    """None if the two QPs are the same (within rounding), else the name of the first field that differs."""
    if mine.variables != theirs.variables:
        return "variables"
    for name in ("p_diag", "q0", "b_eq", "lb", "ub", "soc_s"):
        a, b = getattr(mine, name), getattr(theirs, name)
        if a.shape != b.shape or not np.allclose(a, b, rtol=rtol, atol=atol, equal_nan=True):
            return name
    for name in ("soc_p", "soc_q", "shared"):
        if not np.array_equal(getattr(mine, name), getattr(theirs, name)):
            return name
    if mine.a_eq.shape != theirs.a_eq.shape:
        return "a_eq"
    diff = abs(mine.a_eq - theirs.a_eq)
    scale = max(1.0, float(abs(mine.a_eq).max()) if mine.a_eq.nnz else 1.0)
    if diff.nnz and float(diff.max()) > atol + rtol * scale:
        return "a_eq"
    if not np.isclose(mine.const, theirs.const, rtol=rtol, atol=atol):
        return "const"
    if mine.pv_phases != theirs.pv_phases:
        return "pv_phases"
    if not np.isclose(mine.s_base_kw, theirs.s_base_kw, rtol=rtol):
        return "s_base_kw"
    return None
