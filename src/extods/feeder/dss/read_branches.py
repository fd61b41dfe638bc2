"""Readers of lines, switches and series reactors: their impedance from the element's primitive admittance.

For a two-terminal element ``Y12 = -Y_series`` and ``Y11 + Y12 = Y_shunt / 2``. An open line is read once
every element is in, with its terminals closed (open conductors distort YPrim): ``reread_open_lines``.
"""

from __future__ import annotations

import numpy as np

from extods.feeder.dss.engine import any_terminal_open, element_buses, terminals, yprim
from extods.feeder.dss.raw import RawBranch, ReadContext
from extods.feeder.model import PHASE_INDEX


def read_line(ctx: ReadContext, elem: str) -> None:
    """A line (or switch: ``switch=yes`` or an open terminal) between the same phase nodes of two buses."""
    dss = ctx.dss
    element = f"line.{elem}"
    dss.Lines.Name(elem)
    nph = dss.CktElement.NumPhases()
    t1, t2 = terminals(dss)
    if len(t1) != nph:
        raise ctx.error(element, f"has {len(t1)} conductors for {nph} phases (Kron-reduce neutrals)")
    if t1 != t2:
        raise ctx.error(element, f"connects nodes {t1} to different nodes {t2}")
    conductors = ctx.phase_nodes(element, t1)
    buses = element_buses(dss)
    closed = not any_terminal_open(dss)
    br = RawBranch(
        name=elem,
        bus1=buses[0],
        bus2=buses[1],
        phases=sorted(conductors, key=PHASE_INDEX.__getitem__),
        kind="switch" if (dss.Lines.IsSwitch() or not closed) else "line",
        closed=closed,
        members=conductors,  # conductor order, for the matrices
    )
    if buses[0] == buses[1]:
        raise ctx.error(element, f"starts and ends at bus {buses[0]!r}")
    if closed:
        set_line_matrices(ctx, br)
    else:
        ctx.open_lines.append(br)
    ctx.raw.branches.append(br)


def read_series_reactor(ctx: ReadContext, elem: str, t1: list[int], t2: list[int], buses: list[str]) -> None:
    """A reactor between two buses: a branch of kind reactor, same phase nodes at both ends."""
    dss = ctx.dss
    element = f"reactor.{elem}"
    nph = dss.CktElement.NumPhases()
    if len(t1) != nph or t1 != t2:
        raise ctx.error(element, f"a series reactor from nodes {t1} to nodes {t2} is not supported")
    if buses[0] == buses[1]:
        raise ctx.error(element, f"starts and ends at bus {buses[0]!r}")
    conductors = ctx.phase_nodes(element, t1)
    br = RawBranch(
        name=elem,
        bus1=buses[0],
        bus2=buses[1],
        phases=sorted(conductors, key=PHASE_INDEX.__getitem__),
        kind="reactor",
        members=conductors,
    )
    if any_terminal_open(dss):
        raise ctx.error(element, "has an open terminal")
    set_line_matrices(ctx, br)
    ctx.raw.branches.append(br)


def set_line_matrices(ctx: ReadContext, br: RawBranch) -> None:
    """``br.z_ohm`` and ``br.b_s`` (3x3, phase order) from the active element's YPrim."""
    y = yprim(ctx.dss)
    n = len(br.members)
    y11, y12 = y[:n, :n], y[:n, n:]
    try:
        z = np.linalg.inv(-y12)
    except np.linalg.LinAlgError:
        cls = "reactor" if br.kind == "reactor" else "line"
        raise ctx.error(f"{cls}.{br.name}", "has a singular series admittance") from None
    idx = [PHASE_INDEX[p] for p in br.members]
    br.z_ohm = np.zeros((3, 3), dtype=complex)
    br.z_ohm[np.ix_(idx, idx)] = z
    br.b_s = np.zeros((3, 3))
    br.b_s[np.ix_(idx, idx)] = 2.0 * (y11 + y12).imag


def reread_open_lines(ctx: ReadContext) -> None:
    """Open conductors distort a line's YPrim: close the open lines, rebuild, read the true YPrim."""
    if not ctx.open_lines:
        return
    dss = ctx.dss
    for br in ctx.open_lines:
        dss.Lines.Name(br.name)
        for t in (1, 2):
            dss.CktElement.Close(t, 0)
    dss.Solution.BuildYMatrix(0, 0)
    for br in ctx.open_lines:
        dss.Lines.Name(br.name)
        set_line_matrices(ctx, br)
