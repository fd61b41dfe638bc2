"""What the element readers produce: the model as read from the engine, before assembly into a Feeder.

The readers (``readers.py`` and the ``read_*`` modules) fill one :class:`RawModel` through a
:class:`ReadContext`; the assembly stage (``assemble.py``) merges, orients and validates it. Branches keep
OpenDSS's own terminal order (bus1/bus2) until the assembly orients them away from the source.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from extods.errors import ExtodsError
from extods.feeder.dss.coupled import CoupledBank
from extods.feeder.model import PHASES, Capacitor, Load, LoadShape, PVUnit, Reactor


class DssImportError(ExtodsError, ValueError):
    """An OpenDSS model that cannot be imported; the message is one line naming the file and element."""


class DssImportWarning(UserWarning):
    """An approximation the importer made (the message says which element and what was approximated)."""


@dataclass
class Winding:
    """One winding of a plain (wye-wye, grounded) two-winding transformer, as its nameplate states it."""

    kv: float
    kva: float
    r_percent: float
    delta: bool
    tap: float


@dataclass
class RawBranch:
    """A branch as read from the engine, before merging and orientation (bus1/bus2 in DSS order)."""

    name: str
    bus1: str
    bus2: str
    phases: list[str]
    kind: str
    closed: bool = True
    z_ohm: np.ndarray | None = None  # 3x3 complex (lines)
    b_s: np.ndarray | None = None  # 3x3 total shunt susceptance, S (lines)
    w1: Winding | None = None
    w2: Winding | None = None
    x_percent: float = 0.0
    unit_phases: int = 0  # phases of the OpenDSS transformer object(s)
    taps: dict[str, float] = field(default_factory=dict)  # per phase: winding-2 tap / winding-1 tap
    members: list[str] = field(default_factory=list)
    controls: list[dict[str, Any]] = field(default_factory=list)  # regulators: RegulatorControl fields per unit
    coupled: CoupledBank | None = None  # a transformer held as an admittance (coupled.py)


@dataclass
class RawModel:
    """Everything read from the engine."""

    master: Path
    circuit: str
    source_bus: str = ""
    source_v_pu: float = 1.0
    bus_kv_ln: dict[str, float] = field(default_factory=dict)
    bus_phases: dict[str, list[str]] = field(default_factory=dict)
    bus_xy: dict[str, tuple[float, float]] = field(default_factory=dict)
    branches: list[RawBranch] = field(default_factory=list)
    loads: list[Load] = field(default_factory=list)
    capacitors: list[Capacitor] = field(default_factory=list)
    pvs: list[PVUnit] = field(default_factory=list)
    reactors: list[Reactor] = field(default_factory=list)
    coupled: list[CoupledBank] = field(default_factory=list)
    loadshapes: dict[str, LoadShape] = field(default_factory=dict)  # the ones loads and PV units reference
    # capacitor -> its enabled CapControl: CapacitorControl's fields, with the monitored OpenDSS element
    # ("element_raw"), the bus of its monitored terminal ("terminal_bus") and its phases ("element_phases")
    cap_controls: dict[str, dict[str, Any]] = field(default_factory=dict)


@dataclass
class ReadContext:
    """What a reader gets beside the element's name: the engine (the element already active), the model
    being filled, and one-line errors and warnings that name the file and the element."""

    dss: Any
    raw: RawModel
    regulated: set[str] = field(default_factory=set)  # transformers a RegControl names
    reg_controls: dict[str, dict[str, Any]] = field(default_factory=dict)  # transformer -> its enabled control
    open_lines: list[RawBranch] = field(default_factory=list)  # re-read closed once all elements are in

    def error(self, element: str, msg: str) -> DssImportError:
        return DssImportError(f"{self.raw.master}: {element}: {msg}")

    def warn(self, element: str, msg: str) -> None:
        warnings.warn(f"{self.raw.master}: {element}: {msg}", DssImportWarning, stacklevel=5)

    def phase_nodes(self, element: str, nodes: Iterable[int]) -> list[str]:
        """The phases of ``nodes`` (1, 2, 3 -> a, b, c) in the given order; other nodes are an error."""
        nodes = list(nodes)
        if any(not 1 <= n <= 3 for n in nodes):
            raise self.error(element, f"connects to nodes {nodes}; only phase nodes 1, 2, 3 are supported")
        if len(set(nodes)) != len(nodes):
            raise self.error(element, f"connects a node twice ({nodes})")
        return [PHASES[n - 1] for n in nodes]

    def base_kv_ln(self, element: str, bus: str) -> float:
        """The bus's line-to-neutral base voltage in kV; a bus without one is an error naming it."""
        kv_ln = self.raw.bus_kv_ln.get(bus, 0.0)
        if kv_ln <= 0:
            raise self.error(element, f"bus {bus!r} has no base voltage")
        return kv_ln
