"""The assembly stage: the model as read (``RawModel``) becomes a validated, radial, oriented Feeder.

1. single-phase transformer units on one bus pair become one bank, single-phase lines of disjoint phases
   between one bus pair one line, coupled units on the same buses one coupled bank;
2. parallel closed branches and loops are refused (naming the branches); buses not reached from the
   source are dropped with their elements (announced);
3. buses are ordered breadth-first from the source, branches oriented away from it and written in the
   format's terms (impedance on the to side, taps in pu of the bus bases, transformer nameplate).
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import networkx as nx
import numpy as np
from pydantic import ValidationError

from extods.feeder.dss.coupled import bank_name, coupled_branch, merge_banks, tertiary_name
from extods.feeder.dss.engine import rounded_matrix, sig
from extods.feeder.dss.raw import DssImportError, DssImportWarning, RawBranch, RawModel
from extods.feeder.model import (
    PHASE_INDEX,
    SHAPE_KEYS,
    Branch,
    Bus,
    Capacitor,
    CapacitorControl,
    Feeder,
    RegulatorControl,
    Source,
    TransformerData,
    required_version,
)

SQRT3 = math.sqrt(3.0)


def _capacitors_with_controls(raw: RawModel, capacitors: list[Capacitor], kept: list[Branch],
                              branches: list[RawBranch]) -> list[Capacitor]:
    """Each capacitor with its CapControl (``raw.cap_controls``), the monitored line named as the feeder's
    branch that holds it (merged lines: the branch of its members; terminal 1 = the branch's from bus). A kvar
    control of a single-phase line merged into a multi-phase branch measures all the branch's phases, so its
    settings are scaled by the phase count (exact for balanced flows; warned)."""
    by_name = {b.name: b for b in kept}
    member_of = {m.lower(): rb.name for rb in branches for m in (*rb.members, rb.name)}
    out = []
    for cap in capacitors:
        settings = raw.cap_controls.get(cap.name)
        branch = by_name.get(member_of.get(settings["element_raw"], "")) if settings else None
        if settings is None or branch is None or "kvar_rated" not in settings:
            out.append(cap)
            continue
        scale = len(branch.phases) / settings["element_phases"]
        if settings["mode"] == "kvar" and scale != 1.0:
            warnings.warn(f"{raw.master}: capcontrol of {cap.name}: line {settings['element_raw']} is part of branch "
                          f"{branch.name}: its kvar settings are scaled by {scale:g}", DssImportWarning, stacklevel=4)
        fields = {k: v for k, v in settings.items() if k not in ("element_raw", "terminal_bus", "element_phases")}
        if settings["mode"] == "kvar":
            fields["on_setting"] *= scale
            fields["off_setting"] *= scale
        fields.update(element=branch.name, terminal=1 if settings["terminal_bus"] == branch.from_bus else 2)
        out.append(cap.model_copy(update={"control": CapacitorControl.model_validate(fields)}))
    return out


def assemble_feeder(raw: RawModel, name: str) -> Feeder:
    """The Feeder named ``name`` that ``raw`` describes (see the module docstring); DssImportError otherwise."""
    branches = _all_branches(raw)
    graph, energized = _energized_graph(raw, branches)
    _warn_islanded(raw, branches, energized)
    source = raw.source_bus
    order = {b: i for i, b in enumerate(nx.bfs_tree(graph, source, sort_neighbors=sorted))}
    parent = dict(nx.bfs_predecessors(graph, source, sort_neighbors=sorted))
    kept: list[tuple[int, Branch]] = []
    for br in branches:
        if br.bus1 not in energized or br.bus2 not in energized:
            continue
        if not br.closed:
            forward, rank = True, len(order)
        elif parent.get(br.bus2) == br.bus1:
            forward, rank = True, order[br.bus2]
        else:
            forward, rank = False, order[br.bus1]
        kept.append((rank, _to_branch(raw, br, forward)))
    kept.sort(key=lambda item: item[0])
    feeder_data: dict[str, Any] = {
        "name": name,
        "buses": _buses(raw, energized, order),
        "branches": [b for _, b in kept],
        "loads": [el for el in raw.loads if el.bus in energized],
        "capacitors": _capacitors_with_controls(raw, [el for el in raw.capacitors if el.bus in energized],
                                                [b for _, b in kept], branches),
        "pvs": [el for el in raw.pvs if el.bus in energized],
        "reactors": [el for el in raw.reactors if el.bus in energized],
    }
    used = {getattr(el, key) for el in (*feeder_data["loads"], *feeder_data["pvs"]) for key in SHAPE_KEYS}
    feeder_data["loadshapes"] = [shape for shape_name, shape in raw.loadshapes.items() if shape_name in used]
    try:
        feeder = Feeder(source=Source(bus=source, v_pu=raw.source_v_pu), **feeder_data)
    except ValidationError as exc:  # a bug here rather than bad input; still one line
        first = exc.errors()[0]
        raise DssImportError(f"{raw.master}: imported feeder is invalid: {first['msg']}") from None
    # the version save_feeder writes and load_feeder gives back (a load round trip compares equal)
    feeder.format_version = required_version(feeder)  # type: ignore[assignment]
    return feeder


# --- merging ------------------------------------------------------------------------------------------


def common_name(names: list[str]) -> str:
    """The merged name of a bank: the units' common prefix ('reg4a', 'reg4b' -> 'reg4'), else all joined."""
    prefix = ""
    for chars in zip(*names, strict=False):
        if len(set(chars)) > 1:
            break
        prefix += chars[0]
    prefix = prefix.rstrip("_-.")
    return prefix if prefix else "+".join(names)


def _all_branches(raw: RawModel) -> list[RawBranch]:
    branches = _merge_phase_lines(_merge_banks(raw))
    for bank in merge_banks(raw.coupled, common_name):
        for bus2, branch_name in zip(bank.buses[1:], (bank_name(bank), tertiary_name(bank)), strict=False):
            branches.append(
                RawBranch(name=branch_name, bus1=bank.buses[0], bus2=bus2, phases=[], kind="transformer",
                          coupled=bank, members=bank.names)
            )
    return branches


def _same_nameplate(u: RawBranch, first: RawBranch) -> bool:
    assert u.w1 is not None and u.w2 is not None and first.w1 is not None and first.w2 is not None
    return (
        math.isclose(u.w1.kv, first.w1.kv, rel_tol=1e-6)
        and math.isclose(u.w2.kv, first.w2.kv, rel_tol=1e-6)
        and math.isclose(u.w1.kva, first.w1.kva, rel_tol=1e-6)
        and math.isclose(u.w1.r_percent, first.w1.r_percent, rel_tol=1e-6, abs_tol=1e-12)
        and math.isclose(u.w2.r_percent, first.w2.r_percent, rel_tol=1e-6, abs_tol=1e-12)
        and math.isclose(u.w2.kva, first.w2.kva, rel_tol=1e-6)
        and math.isclose(u.x_percent, first.x_percent, rel_tol=1e-6, abs_tol=1e-12)
    )


def _merge_banks(raw: RawModel) -> list[RawBranch]:
    """Single-phase transformers on one bus pair with disjoint phases become one multi-phase branch."""
    groups: dict[tuple[str, str], list[RawBranch]] = {}
    out: list[RawBranch] = []
    for br in raw.branches:
        if br.w1 is not None and br.unit_phases == 1:
            groups.setdefault((br.bus1, br.bus2), []).append(br)
        else:
            out.append(br)
    for (bus1, bus2), units in groups.items():
        if len(units) == 1:
            out.append(units[0])
            continue
        first = units[0]
        names = [u.name for u in units]
        phases = [u.phases[0] for u in units]
        if len(set(phases)) != len(phases):
            raise DssImportError(
                f"{raw.master}: transformers {', '.join(names)} between {bus1!r} and {bus2!r} share a phase"
            )
        for u in units[1:]:
            if not _same_nameplate(u, first):
                raise DssImportError(
                    f"{raw.master}: single-phase transformers {first.name} and {u.name} between {bus1!r} and "
                    f"{bus2!r} have different nameplates and cannot be merged into one branch"
                )
        taps: dict[str, float] = {}
        for u in units:
            taps.update(u.taps)
        out.append(
            RawBranch(
                name=common_name(names),
                bus1=bus1,
                bus2=bus2,
                phases=sorted(phases, key=PHASE_INDEX.__getitem__),
                kind="regulator" if any(u.kind == "regulator" for u in units) else "transformer",
                w1=first.w1,
                w2=first.w2,
                x_percent=first.x_percent,
                unit_phases=1,
                taps=taps,
                members=names,
                controls=[c for u in units for c in u.controls],
            )
        )
    return out


def _merge_phase_lines(branches: list[RawBranch]) -> list[RawBranch]:
    """Closed lines (or switches) of disjoint phases between one bus pair become one multi-phase line.

    Models often run a capacitor's or a switch's phases as one single-phase line each (``cap_1a``,
    ``cap_1b``, ``cap_1c``); electrically that is one branch with a block-diagonal impedance.
    """
    groups: dict[tuple[str, str, str], list[RawBranch]] = {}
    out: list[RawBranch] = []
    for br in branches:
        if br.w1 is None and br.closed and br.kind in ("line", "switch") and br.z_ohm is not None:
            a, b = sorted((br.bus1, br.bus2))
            groups.setdefault((a, b, br.kind), []).append(br)
        else:
            out.append(br)
    taken = {br.name for br in branches}
    for units in groups.values():
        phases = [p for u in units for p in u.phases]
        if len(units) == 1 or len(set(phases)) != len(phases):
            out.extend(units)  # one line, or overlapping phases (a true loop, named by _check_parallel)
            continue
        first = units[0]
        z = np.zeros((3, 3), dtype=complex)
        b_s = np.zeros((3, 3))
        for u in units:
            z += u.z_ohm  # type: ignore[operator]
            b_s += u.b_s  # type: ignore[operator]
        name = common_name([u.name for u in units])
        if name in taken:
            name = "+".join(u.name for u in units)
        taken.add(name)
        out.append(
            RawBranch(
                name=name,
                bus1=first.bus1,
                bus2=first.bus2,
                phases=sorted(phases, key=PHASE_INDEX.__getitem__),
                kind=first.kind,
                z_ohm=z,
                b_s=b_s,
                members=[u.name for u in units],
            )
        )
    return out


# --- topology -----------------------------------------------------------------------------------------


def _check_parallel(raw: RawModel, branches: list[RawBranch]) -> None:
    seen: dict[frozenset[str], str] = {}
    for br in branches:
        if not br.closed:
            continue
        key = frozenset((br.bus1, br.bus2))
        if key in seen:
            raise DssImportError(
                f"{raw.master}: the closed branches {seen[key]} and {br.name} both connect buses "
                f"{br.bus1!r} and {br.bus2!r}, which makes a loop; open one of them (open_switches)"
            )
        seen[key] = br.name


def _energized_graph(raw: RawModel, branches: list[RawBranch]) -> tuple[nx.Graph, set[str]]:
    """The graph of closed branches and the buses the source reaches; a loop among them is an error."""
    _check_parallel(raw, branches)
    graph = nx.Graph()
    graph.add_nodes_from(raw.bus_phases)
    for br in branches:
        if br.closed:
            graph.add_edge(br.bus1, br.bus2, name=br.name)
    source = raw.source_bus
    energized = nx.node_connected_component(graph, source)
    try:
        cycle = nx.find_cycle(graph.subgraph(energized), source)
    except nx.NetworkXNoCycle:
        cycle = []
    if cycle:
        buses = [u for u, _ in cycle] + [cycle[0][0]]
        names = [graph.edges[u, v]["name"] for u, v in cycle]
        raise DssImportError(
            f"{raw.master}: the closed branches form a loop through buses {' - '.join(buses)} "
            f"(branches {', '.join(names)}); open one of them (open_switches / --open-switch)"
        )
    return graph, energized


def _warn_islanded(raw: RawModel, branches: list[RawBranch], energized: set[str]) -> None:
    islanded = [b for b in raw.bus_phases if b not in energized]
    if not islanded:
        return
    dropped = [br.name for br in branches if br.bus1 not in energized or br.bus2 not in energized]
    dropped += [el.name for el in (*raw.loads, *raw.capacitors, *raw.pvs, *raw.reactors) if el.bus not in energized]
    warnings.warn(
        f"{raw.master}: dropped {len(islanded)} islanded bus(es) {', '.join(islanded)} and their elements "
        f"{', '.join(dropped) or '(none)'}",
        DssImportWarning,
        stacklevel=4,
    )


def _buses(raw: RawModel, energized: set[str], order: dict[str, int]) -> list[Bus]:
    buses: list[Bus] = []
    for bus in sorted(energized, key=order.__getitem__):
        kv_ln = raw.bus_kv_ln[bus]
        if kv_ln <= 0:
            raise DssImportError(
                f"{raw.master}: bus {bus!r} has no base voltage (Set VoltageBases and CalcVoltageBases)"
            )
        if not raw.bus_phases[bus]:
            raise DssImportError(f"{raw.master}: bus {bus!r} has no phase nodes (1, 2, 3)")
        xy = raw.bus_xy.get(bus)
        buses.append(
            Bus(
                name=bus,
                phases=raw.bus_phases[bus],  # type: ignore[arg-type]
                base_kv=sig(kv_ln * SQRT3),
                x=xy[0] if xy else None,
                y=xy[1] if xy else None,
            )
        )
    return buses


# --- branches in the format's terms -------------------------------------------------------------------


def _to_branch(raw: RawModel, br: RawBranch, forward: bool) -> Branch:
    """The format's Branch for ``br``, oriented bus1 -> bus2 if ``forward`` else bus2 -> bus1."""
    from_bus, to_bus = (br.bus1, br.bus2) if forward else (br.bus2, br.bus1)
    if br.coupled is not None:
        names = ", ".join(f"transformer.{n}" for n in br.coupled.names[-len(br.coupled.units):])
        return coupled_branch(br.coupled, from_bus, to_bus, raw.bus_kv_ln,
                              lambda msg: DssImportError(f"{raw.master}: {names}: {msg}"))
    if br.w1 is None:  # line or switch
        assert br.z_ohm is not None and br.b_s is not None
        b_us = br.b_s * 1e6
        return Branch(
            name=br.name,
            from_bus=from_bus,
            to_bus=to_bus,
            phases=br.phases,  # type: ignore[arg-type]
            kind=br.kind,  # type: ignore[arg-type]
            r_ohm=rounded_matrix(br.z_ohm.real),
            x_ohm=rounded_matrix(br.z_ohm.imag),
            b_us=rounded_matrix(b_us) if np.abs(b_us).max() > 1e-9 else None,
            closed=br.closed,
        )
    return _transformer_branch(raw, br, from_bus, to_bus, forward)


def _transformer_branch(raw: RawModel, br: RawBranch, from_bus: str, to_bus: str, forward: bool) -> Branch:
    """A plain transformer or regulator: nameplate, per-phase taps in pu of the bus bases, series impedance."""
    assert br.w1 is not None and br.w2 is not None
    w_from, w_to = (br.w1, br.w2) if forward else (br.w2, br.w1)
    # voltage ratio to/from in pu of the bus bases: turns ratio x tap ratio / base ratio
    base_ratio = raw.bus_kv_ln[to_bus] / raw.bus_kv_ln[from_bus]
    nominal = (br.w2.kv / br.w1.kv) if forward else (br.w1.kv / br.w2.kv)
    taps = {}
    for p, t21 in br.taps.items():
        t = t21 if forward else 1.0 / t21
        taps[p] = sig(t * nominal / base_ratio)
    if br.kind == "transformer" and all(abs(t - 1.0) < 1e-9 for t in taps.values()):
        taps = {}
    # nameplate as OpenDSS states it for a transformer with this branch's number of phases
    n = len(br.phases)
    units = n // br.unit_phases if br.unit_phases == 1 else 1
    kv_scale = SQRT3 if (br.unit_phases == 1 and n >= 2) else 1.0
    r_percent = br.w1.r_percent + br.w2.r_percent * br.w1.kva / br.w2.kva
    xf = TransformerData(
        kva=sig(br.w1.kva * units),
        kv_from=sig(w_from.kv * kv_scale),
        kv_to=sig(w_to.kv * kv_scale),
        conn_from="delta" if w_from.delta else "wye",
        conn_to="delta" if w_to.delta else "wye",
        r_percent=sig(r_percent),
        x_percent=sig(br.x_percent),
    )
    if xf.conn_from != xf.conn_to:
        warnings.warn(
            f"{raw.master}: transformer {br.name} is {xf.conn_from}-{xf.conn_to}: its 30 degree phase shift is "
            "not represented; voltage magnitudes in pu are unchanged by it under balanced conditions",
            DssImportWarning,
            stacklevel=5,
        )
    # series impedance per phase in ohm on the to side (wye equivalent of the OpenDSS object's phases)
    kv_phase_to = w_to.kv / (SQRT3 if br.unit_phases >= 2 else 1.0)
    z_base = kv_phase_to**2 * 1e3 / (br.w1.kva / br.unit_phases)
    z = complex(r_percent, br.x_percent) / 100.0 * z_base
    idx = [PHASE_INDEX[p] for p in br.phases]
    zm = np.zeros((3, 3), dtype=complex)
    zm[idx, idx] = z
    return Branch(
        name=br.name,
        from_bus=from_bus,
        to_bus=to_bus,
        phases=br.phases,  # type: ignore[arg-type]
        kind=br.kind,  # type: ignore[arg-type]
        r_ohm=rounded_matrix(zm.real),
        x_ohm=rounded_matrix(zm.imag),
        taps=taps or None,  # type: ignore[arg-type]
        transformer=xf,
        controls=[RegulatorControl.model_validate(c) for c in br.controls] if br.controls and forward else None,
    )
