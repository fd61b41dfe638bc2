"""The inverters' own local controls the AC check can run in OpenDSS (docs/operation.md, "AC check").

Each is a :class:`LocalControl`: what the PVSystem twins of the PV units carry and which OpenDSS elements
(XYcurves, one InvControl) act on them. The curves are IEEE 1547-2018's category B defaults:

- Volt-VAR (Table 8): (0.92 pu, +0.44), (0.98, 0), (1.02, 0), (1.08, -0.44), Q in pu of the rated kVA
  (+ injects), flat outside;
- Volt-Watt (Table 10, the same defaults for categories A and B): P limited to 1.0 pu of the rated power
  up to V1 = 1.06 pu, falling linearly to P2 = 0.2 pu at V2 = 1.10 pu (P2 for a unit that cannot absorb
  active power: the lesser of 0.2 Prated and Pmin), flat above. The rated power is the unit's kVA
  rating (its output at unity power factor); 1547 lets Volt-Watt run together with Volt-VAR, which is how
  the ``volt-watt`` strategy runs it (OpenDSS ``CombiMode=VV_VW``), with the control's active-power tolerance
  at 1e-4 pu of the rating (OpenDSS's default, 1e-2, leaves a unit whose solve starts from the previous
  period's state up to 1 % of its rating below its available power with no voltage above 1.06 pu: 28 kW
  curtailed over the IEEE 123 morning; at 1e-4 at most 0.3 kW);
- constant power factor 0.95 absorbing (1547's constant power factor mode; the setting SMART-DS's own
  PVSystems carry, ``pf=-0.95``), with power-factor priority: where P and the factor's Q together exceed the
  rating, both are scaled down so the factor holds.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

#: IEEE 1547-2018 Volt-VAR, category B default: (V pu, Q in pu of rated kVA; + injects)
VOLT_VAR_B: tuple[tuple[float, float], ...] = ((0.92, 0.44), (0.98, 0.0), (1.02, 0.0), (1.08, -0.44))
#: IEEE 1547-2018 Volt-Watt, category B default: (V pu, P limit in pu of the rated power)
VOLT_WATT_B: tuple[tuple[float, float], ...] = ((1.06, 1.0), (1.10, 0.2))
#: the fixed power factor of the ``pf-0.95-absorbing`` strategy (its magnitude; the unit absorbs)
FIXED_PF = 0.95


def _curve_value(v_pu: float, curve: Sequence[tuple[float, float]]) -> float:
    if v_pu <= curve[0][0]:
        return curve[0][1]
    for (v0, y0), (v1, y1) in itertools.pairwise(curve):
        if v_pu <= v1:
            return y0 + (v_pu - v0) / (v1 - v0) * (y1 - y0)
    return curve[-1][1]


def volt_var_q_pu(v_pu: float, curve: Sequence[tuple[float, float]] = VOLT_VAR_B) -> float:
    """Q in pu of rated kVA the Volt-VAR curve asks at ``v_pu`` (linear between the points, flat outside)."""
    return _curve_value(v_pu, curve)


def volt_watt_p_pu(v_pu: float, curve: Sequence[tuple[float, float]] = VOLT_WATT_B) -> float:
    """The active power limit in pu of the rated power the Volt-Watt curve sets at ``v_pu``."""
    return _curve_value(v_pu, curve)


def fixed_pf_q_kvar(p_kw: float, pf: float = FIXED_PF) -> float:
    """Reactive power (+ injects) of an absorbing unit producing ``p_kw`` at power factor ``pf``."""
    return -abs(p_kw) * math.tan(math.acos(pf))


def _xy(name: str, points: Sequence[tuple[float, float]]) -> str:
    """An OpenDSS XYcurve flat beyond the points (extended to 0.5 and 1.5 pu)."""
    pts = [(min(0.5, points[0][0] - 0.01), points[0][1]), *points, (max(1.5, points[-1][0] + 0.01), points[-1][1])]
    return (f"New XYcurve.{name} npts={len(pts)} xarray=[{' '.join(f'{v:g}' for v, _ in pts)}] "
            f"yarray=[{' '.join(f'{y:g}' for _, y in pts)}]")


@dataclass(frozen=True)
class LocalControl:
    """One local inverter control: extra PVSystem properties of every twin and the elements that control them."""

    name: str
    twin_properties: str  # appended to every twin's ``New PVSystem`` (after ``pf=1 ... WattPriority=no``)
    curves: tuple[tuple[str, tuple[tuple[float, float], ...]], ...] = ()
    inv_control: str = ""  # the InvControl's properties (without DERList); "" for none

    def commands(self, der_list: Sequence[str]) -> list[str]:
        """The OpenDSS commands that add the control over the twins ``der_list`` (``PVSystem.NAME``)."""
        out = [_xy(name, pts) for name, pts in self.curves]
        if self.inv_control and der_list:
            out.append(f"New InvControl.{self.name.replace('-', '_')} DERList=[{' '.join(der_list)}] "
                       f"{self.inv_control}")
        return out


LOCAL_CONTROLS: dict[str, LocalControl] = {
    "volt-var": LocalControl(
        "vv1547", "", (("vv1547b", VOLT_VAR_B),),
        "mode=VOLTVAR vvc_curve1=vv1547b voltage_curvex_ref=rated RefReactivePower=VARMAX"),
    "volt-watt": LocalControl(
        "vvvw1547", "", (("vv1547b", VOLT_VAR_B), ("vw1547b", VOLT_WATT_B)),
        "CombiMode=VV_VW vvc_curve1=vv1547b voltwatt_curve=vw1547b VoltwattYAxis=KVARATINGPU "
        "ActivePChangeTolerance=0.0001 voltage_curvex_ref=rated RefReactivePower=VARMAX"),
    "pf-0.95-absorbing": LocalControl("pf095", f"pf={-FIXED_PF:g} PFPriority=yes"),
}
