"""Transformers the plain two-winding reader cannot hold, read as a nodal admittance from the solved engine.

Delta and ungrounded-wye windings, phase-to-phase single-phase units (open-wye / open-delta banks),
three-winding units such as split-phase centre-tapped service transformers (``buses=[p.3 s.1.0 s.0.2]``)
all become one *coupled* branch per bus pair:

1. each unit's primitive admittance ``YPrim`` (siemens, one row per terminal conductor) is assembled on
   its (bus, node) pairs; conductors on node 0 are grounded and dropped; the units of a bank on the same
   two buses are added up;
2. nodes other than 1, 2, 3 (a floating wye neutral on node 4) carry no outside current and are
   eliminated (Kron reduction);
3. with the from side's voltages V_f given, the to side is its Thevenin equivalent
   ``V_t = N V_f - Z I_t`` with ``Z = pinv(Y_tt)`` and ``N = -pinv(Y_tt) Y_tf``. A delta or ungrounded
   secondary has no zero-sequence path, so Y_tt is singular; the pseudo-inverse then gives the
   zero-sequence-free solution, the phase voltages a linear model can use.

N in pu of the two buses' bases is the branch's ``coupling`` (it holds the ratio, the taps and the
30 degree shift of a delta-wye unit), Z in ohm its ``r_ohm``/``x_ohm``. The units' nameplates are kept
(``transformer.units``) so the OpenDSS export (export.py) rebuilds exactly the connection the model came from.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from extods.feeder.dss.engine import any_terminal_open, element_buses, rounded_matrix, sig, terminals, yprim
from extods.feeder.model import PHASE_INDEX, PHASES, Branch, TransformerData, TransformerUnit, TransformerWinding

SQRT3 = math.sqrt(3.0)
#: singular values of Y_tt below this fraction of the largest are the (absent) zero-sequence path
_PINV_RCOND = 1e-5
#: largest |imaginary part| of a coupling entry (pu) that is dropped; more is an error. Small imaginary
#: parts are real physics, not noise: a loaded delta tertiary divides the zero sequence through the
#: windings' complex impedances (2e-3 pu in the tests' three-winding bank); the linear model keeps the real part
_MAX_IMAG = 0.05

Key = tuple[str, int]  # (bus, node)


@dataclass
class CoupledBank:
    """One transformer unit, or a bank of them on the same buses, as an admittance over (bus, node) pairs."""

    names: list[str]
    buses: list[str]  # the two (or, with a tertiary on its own bus, three) buses, in the first unit's winding order
    keys: list[Key]
    y_s: np.ndarray  # nodal admittance over keys, siemens
    units: list[dict[str, Any]] = field(default_factory=list)  # nameplates; windings carry "bus" until oriented


def is_plain(dss: Any, terms: list[list[int]]) -> bool:
    """True for what the two-winding reader handles: wye-wye, neutrals grounded, the same phase nodes."""
    if dss.Transformers.NumWindings() != 2:
        return False
    nph = dss.CktElement.NumPhases()
    for w, nodes in zip((1, 2), terms, strict=True):
        dss.Transformers.Wdg(w)
        if dss.Transformers.IsDelta():
            return False
        if len(nodes) > nph and nodes[nph] != 0:
            return False
    return terms[0][:nph] == terms[1][:nph]


def read_unit(dss: Any, elem: str, fail: Callable[[str], Exception]) -> CoupledBank:
    """The active transformer ``elem`` as a CoupledBank (its YPrim from the solved engine, its nameplate)."""
    terms = terminals(dss)
    buses = element_buses(dss)
    distinct = list(dict.fromkeys(buses))
    if len(distinct) == 1:
        raise fail(f"all windings are on bus {distinct[0]!r}")
    if any_terminal_open(dss, len(terms)):
        raise fail("has an open terminal")
    y_prim = yprim(dss)
    conductor_keys = [(bus, node) for bus, nodes in zip(buses, terms, strict=True) for node in nodes]
    keys = list(dict.fromkeys(k for k in conductor_keys if k[1] != 0))
    index = {k: i for i, k in enumerate(keys)}
    inc = np.zeros((len(conductor_keys), len(keys)))
    for c, k in enumerate(conductor_keys):
        if k[1] != 0:
            inc[c, index[k]] = 1.0
    y_s = inc.T @ y_prim @ inc

    nph = dss.CktElement.NumPhases()
    windings = []
    for w, (bus, nodes) in enumerate(zip(buses, terms, strict=True), start=1):
        dss.Transformers.Wdg(w)
        windings.append(
            {
                "bus": bus,
                "nodes": list(nodes),
                "conn": "delta" if dss.Transformers.IsDelta() else "wye",
                "kv": sig(dss.Transformers.kV()),
                "kva": sig(dss.Transformers.kVA()),
                "r_percent": sig(dss.Transformers.R()),
                "tap": sig(dss.Transformers.Tap()),
            }
        )
        rneut, xneut = float(dss.Transformers.Rneut()), float(dss.Transformers.Xneut())
        if not dss.Transformers.IsDelta() and rneut >= 0:  # a neutral grounded through an impedance
            windings[-1].update(rneut_ohm=sig(rneut), xneut_ohm=sig(xneut))
    if len(windings) == 2:
        x = [dss.Transformers.Xhl()]
    else:
        x = [dss.Transformers.Xhl(), dss.Transformers.Xht(), dss.Transformers.Xlt()]
    dss.Text.Command(f"? Transformer.{elem}.ppm_antifloat")
    try:
        ppm = float(dss.Text.Result())
    except ValueError:
        ppm = 1.0
    unit = {"name": elem, "phases": nph, "windings": windings, "x_percent": [sig(v) for v in x], "ppm_antifloat": ppm}
    return CoupledBank(names=[elem], buses=distinct, keys=keys, y_s=y_s, units=[unit])


def merge_banks(banks: list[CoupledBank], common_name: Callable[[list[str]], str]) -> list[CoupledBank]:
    """Units on the same two buses become one bank: their admittances add up on the union of their nodes."""
    groups: dict[frozenset[str], list[CoupledBank]] = {}
    for b in banks:
        groups.setdefault(frozenset(b.buses), []).append(b)
    out = []
    for members in groups.values():
        if len(members) == 1:
            out.append(members[0])
            continue
        keys = list(dict.fromkeys(k for m in members for k in m.keys))
        index = {k: i for i, k in enumerate(keys)}
        y_s = np.zeros((len(keys), len(keys)), dtype=complex)
        for m in members:
            idx = [index[k] for k in m.keys]
            y_s[np.ix_(idx, idx)] += m.y_s
        names = [n for m in members for n in m.names]
        out.append(
            CoupledBank(
                names=[common_name(names), *names],
                buses=members[0].buses,
                keys=keys,
                y_s=y_s,
                units=[u for m in members for u in m.units],
            )
        )
    return out


def bank_name(bank: CoupledBank) -> str:
    """The branch name: the unit's own name, or the bank's merged name."""
    return bank.names[0]


def tertiary_name(bank: CoupledBank) -> str:
    """The name of the branch to the tertiary's bus of a transformer whose windings reach three buses."""
    return f"{bank.names[0]}_tertiary"


def _embed(m: np.ndarray, rows: list[str], cols: list[str]) -> np.ndarray:
    out = np.zeros((3, 3), dtype=complex)
    out[np.ix_([PHASE_INDEX[p] for p in rows], [PHASE_INDEX[p] for p in cols])] = m
    return out


def _reduced_admittance(bank: CoupledBank, outer_keys: list[Key]) -> np.ndarray:
    """The bank's admittance over ``outer_keys``, with every other node (a floating neutral: no outside
    current) eliminated by Kron reduction."""
    index = {k: i for i, k in enumerate(bank.keys)}
    inner = [k for k in bank.keys if k not in outer_keys]
    outer = [index[k] for k in outer_keys]
    y = bank.y_s[np.ix_(outer, outer)]
    if inner:
        ii = [index[k] for k in inner]
        y_oi = bank.y_s[np.ix_(outer, ii)]
        y_io = bank.y_s[np.ix_(ii, outer)]
        y = y - y_oi @ np.linalg.pinv(bank.y_s[np.ix_(ii, ii)], rcond=_PINV_RCOND) @ y_io
    return y


def _nameplate(bank: CoupledBank, end_of_bus: dict[str, str]) -> TransformerData:
    """The bank's units, their windings named by end (from, to; any other bus: tertiary), and its summary."""
    units = []
    for u in bank.units:
        windings = [
            TransformerWinding(end=end_of_bus.get(w["bus"], "tertiary"), **{k: v for k, v in w.items() if k != "bus"})
            for w in u["windings"]
        ]
        units.append(TransformerUnit(**{**u, "windings": windings}))
    first = units[0]
    w_from = next(w for w in first.windings if w.end == "from")
    w_to = next(w for w in first.windings if w.end == "to")
    return TransformerData(
        kva=sig(sum(u.windings[0].kva for u in units)),
        kv_from=w_from.kv,
        kv_to=w_to.kv,
        conn_from=w_from.conn,
        conn_to=w_to.conn,
        r_percent=sig(sum(w.r_percent for w in first.windings[:2])),
        x_percent=first.x_percent[0],
        units=units,
    )


def coupled_branch(
    bank: CoupledBank, from_bus: str, to_bus: str, bus_kv_ln: dict[str, float], fail: Callable[[str], Exception]
) -> Branch:
    """The feeder Branch of ``bank`` oriented from_bus -> to_bus (see the module docstring for N and Z).

    A bank whose windings reach three buses gives two branches from its first winding's bus, one to each
    other bus, each with the impedance it shares with the other (``mutual``); the first of them (to the
    second winding's bus) keeps the units.
    """
    others = [b for b in bank.buses if b != from_bus]
    if len(bank.buses) == 3 and from_bus != bank.buses[0]:
        raise fail(f"a three-bus transformer must be fed from its first winding's bus {bank.buses[0]!r}")

    def phase_keys(bus: str) -> list[Key]:
        return sorted((k for k in bank.keys if k[0] == bus and 1 <= k[1] <= 3), key=lambda k: k[1])

    f_keys = phase_keys(from_bus)
    to_keys = {b: phase_keys(b) for b in others}
    for bus, keys in ((from_bus, f_keys), *to_keys.items()):
        if not keys:
            raise fail(f"connects no phase node at bus {bus!r}")
    t_all = [k for b in others for k in to_keys[b]]
    y = _reduced_admittance(bank, [*f_keys, *t_all])
    nf = len(f_keys)
    y_tf, y_tt = y[nf:, :nf], y[nf:, nf:]
    z_all = np.linalg.pinv(y_tt, rcond=_PINV_RCOND)
    n_all = -z_all @ y_tf
    # rows of this branch's to bus, and of the twin's (three buses)
    start = 0 if to_bus == others[0] else len(to_keys[others[0]])
    rows = slice(start, start + len(to_keys[to_bus]))
    z_ohm = z_all[rows, rows]
    n_pu = n_all[rows] * bus_kv_ln[from_bus] / bus_kv_ln[to_bus]
    if np.abs(n_pu.imag).max() > _MAX_IMAG * max(1.0, np.abs(n_pu).max()):
        raise fail("its voltage ratio is not real (a phase-shifting transformer?), which the model cannot hold")
    if np.abs(n_pu.real).max() < 1e-6:
        raise fail(f"passes no voltage from bus {from_bus!r} to bus {to_bus!r}")
    to_phases = [PHASES[k[1] - 1] for k in to_keys[to_bus]]
    from_phases = [PHASES[k[1] - 1] for k in f_keys]
    zm = _embed(z_ohm, to_phases, to_phases)
    mutual = None
    if len(others) == 2:
        twin = others[1] if to_bus == others[0] else others[0]
        t_start = 0 if twin == others[0] else len(to_keys[others[0]])
        t_rows = slice(t_start, t_start + len(to_keys[twin]))
        zt = _embed(z_all[rows, t_rows], to_phases, [PHASES[k[1] - 1] for k in to_keys[twin]])
        mutual = {
            "branch": tertiary_name(bank) if to_bus == others[0] else bank_name(bank),
            "r_ohm": rounded_matrix(zt.real),
            "x_ohm": rounded_matrix(zt.imag),
        }
    common = {
        "from_bus": from_bus,
        "to_bus": to_bus,
        "phases": to_phases,
        "from_phases": None if from_phases == to_phases else from_phases,
        "kind": "transformer",
        "r_ohm": rounded_matrix(zm.real),
        "x_ohm": rounded_matrix(zm.imag),
        "coupling": rounded_matrix(n_pu.real),
        "mutual": mutual,
    }
    if len(others) == 2 and to_bus == others[1]:
        return Branch(name=tertiary_name(bank), **common)  # the units are written with the twin

    nameplate = _nameplate(bank, {from_bus: "from", to_bus: "to"})
    return Branch(name=bank_name(bank), transformer=nameplate, **common)
