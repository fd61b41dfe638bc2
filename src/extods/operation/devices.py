"""Regulators and capacitors left to their own controls between periods (``[operation] devices``).

With ``devices = "own-controls"`` the AC check's OpenDSS model carries each regulator's own RegControl
(``export_dss(controls=True)``; the settings come from the feeder file, ``Branch.controls``) and each
capacitor's CapControl where the feeder has one, and every solve runs OpenDSS's control loop: a tap moves,
a capacitor switches, as their controls would over the period. :class:`DeviceTracker` keeps that state
from period to period, one state per strategy (the DOPF's applied setpoints, no control and Volt-VAR each
have their own regulators: the baselines share the engine but never each other's taps), and counts the
operations: a tap's change in steps, a capacitor step's switching. :func:`apply_devices` puts the applied
strategy's state into the next period's feeder, so its linear model is built at the new taps (the matrix
stays the configuration's: ``operation.area_data.fold_into_b`` moves the change into b at w = 1, and the AC
correction re-anchors the rest). docs/operation.md, "Regulators and capacitors".
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from extods.feeder.dss.export import regulator_units
from extods.feeder.model import Feeder

DeviceMode = Literal["fixed", "own-controls"]
DEVICE_MODES: tuple[str, ...] = ("fixed", "own-controls")


@dataclass(frozen=True)
class RegulatorUnit:
    """One tap changer of the exported model: its OpenDSS transformer and the feeder branch's phases."""

    branch: str
    unit: str
    phases: tuple[str, ...]
    to_ratio: float  # the branch's ratio (pu of the bus bases) per unit of winding-2 tap
    step_pu: float  # one tap step, in winding-2 tap


@dataclass(frozen=True)
class DeviceReading:
    """The devices after one solve, and what moved since that strategy's previous solve."""

    taps: dict[str, dict[str, float]]  # regulator branch -> phase -> ratio in pu of the bus bases
    capacitors_on: dict[str, float]  # capacitor (feeder name) -> share of its steps in service
    tap_operations: int  # tap steps moved, summed over the tap changers
    capacitor_operations: int  # capacitor steps switched (on or off)


@dataclass
class _State:
    taps: dict[str, float]  # unit -> winding-2 tap
    capacitors: dict[str, tuple[int, ...]]  # OpenDSS capacitor -> its step states


@dataclass
class DeviceTracker:
    """Per-strategy state of the controlled regulators and capacitors of one checker's engines."""

    units: list[RegulatorUnit]
    capacitors: dict[str, list[str]]  # feeder capacitor -> its OpenDSS capacitors
    initial: _State
    states: dict[str, _State] = field(default_factory=dict)

    @classmethod
    def of(cls, feeder: Feeder, dss: Any) -> DeviceTracker:
        """The tracker of an engine holding ``export_dss(feeder, controls=True)``; every strategy starts at
        the feeder file's taps and with every capacitor step in service."""
        units: list[RegulatorUnit] = []
        taps: dict[str, float] = {}
        base_kv = {b.name: b.base_kv for b in feeder.buses}
        for br in feeder.branches:
            if br.kind != "regulator" or not br.controls:
                continue
            xf = br.transformer
            nominal = (xf.kv_to / xf.kv_from) if xf is not None else base_kv[br.to_bus] / base_kv[br.from_bus]
            to_ratio = nominal / (base_kv[br.to_bus] / base_kv[br.from_bus])
            for (unit, phases), ctl in zip(regulator_units(br), br.controls, strict=True):
                units.append(RegulatorUnit(br.name, unit, tuple(phases), to_ratio=to_ratio, step_pu=ctl.tap_step_pu))
                taps[unit] = (br.taps or {}).get(phases[0], 1.0) / to_ratio
        engine_caps = {n.lower() for n in dss.Capacitors.AllNames()}
        capacitors: dict[str, list[str]] = {}
        states: dict[str, tuple[int, ...]] = {}
        for cap in feeder.capacitors:
            names = [cap.name.lower()] if cap.name.lower() in engine_caps else [
                f"{cap.name}_{p}".lower() for p in cap.phases if f"{cap.name}_{p}".lower() in engine_caps]
            capacitors[cap.name] = names
            on = 1 if cap.control is None or any(abs(q) > 1e-9 for q in cap.kvar) else 0  # as the base case
            for name in names:
                dss.Capacitors.Name(name)
                states[name] = tuple(on for _ in dss.Capacitors.States())
        return cls(units, capacitors, _State(taps, states))

    def restore(self, dss: Any, strategy: str) -> None:
        """Put ``strategy``'s devices (its last solve's, or the initial ones) into ``dss`` before it solves."""
        state = self.states.get(strategy, self.initial)
        for u in self.units:
            dss.Transformers.Name(u.unit)
            dss.Transformers.Wdg(2)
            dss.Transformers.Tap(state.taps[u.unit])
        for name, steps in state.capacitors.items():
            dss.Capacitors.Name(name)
            dss.Capacitors.States(list(steps))

    def record(self, dss: Any, strategy: str) -> DeviceReading:
        """Read the devices after ``strategy``'s solve, count what moved since its last one, keep them."""
        before = self.states.get(strategy, self.initial)
        taps: dict[str, float] = {}
        for u in self.units:
            dss.Transformers.Name(u.unit)
            dss.Transformers.Wdg(2)
            taps[u.unit] = round(float(dss.Transformers.Tap()), 12)
        caps: dict[str, tuple[int, ...]] = {}
        for name in before.capacitors:
            dss.Capacitors.Name(name)
            caps[name] = tuple(int(s) for s in dss.Capacitors.States())
        tap_ops = sum(round(abs(taps[u.unit] - before.taps[u.unit]) / u.step_pu) for u in self.units)
        cap_ops = sum(sum(1 for a, b in zip(caps[n], before.capacitors[n], strict=False) if a != b) for n in caps)
        self.states[strategy] = _State(taps, caps)
        ratios: dict[str, dict[str, float]] = {}
        for u in self.units:
            for p in u.phases:
                ratios.setdefault(u.branch, {})[p] = round(taps[u.unit] * u.to_ratio, 12)
        on = {}
        for cap, names in self.capacitors.items():
            steps = [s for n in names for s in caps[n]]
            on[cap] = sum(steps) / len(steps) if steps else 1.0
        return DeviceReading(ratios, on, int(tap_ops), int(cap_ops))


def apply_devices(feeder: Feeder, taps: Mapping[str, Mapping[str, float]],
                  capacitors_on: Mapping[str, float] | None = None) -> Feeder:
    """A copy of ``feeder`` with its regulators at ``taps`` (branch -> phase -> ratio) and each capacitor's
    kvar scaled by its share of steps in service (``capacitors_on``); the rest is shared, not copied."""
    on = capacitors_on or {}
    if not taps and not on:
        return feeder
    branches = [br.model_copy(update={"taps": {**(br.taps or {}), **taps[br.name]}}) if br.name in taps else br
                for br in feeder.branches]
    caps = []
    for c in feeder.capacitors:
        if c.control is not None and c.name in on:  # a switched bank: its rating times the share in service
            caps.append(c.model_copy(update={"kvar": [k * on[c.name] for k in c.control.kvar_rated]}))
        elif on.get(c.name, 1.0) != 1.0:
            caps.append(c.model_copy(update={"kvar": [k * on[c.name] for k in c.kvar]}))
        else:
            caps.append(c)
    return feeder.model_copy(update={"branches": branches, "capacitors": caps})
