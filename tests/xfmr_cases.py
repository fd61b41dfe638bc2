"""Small OpenDSS feeders with the transformer connections the coupled reader handles (written by the tests).

Every case has a stiff 12.47 kV source, a short three-phase primary line, the transformer(s) under test
and loads behind them at moderate levels (voltages stay inside 0.95-1.05 pu, so OpenDSS's loads stay
constant power). ``CASES`` maps a name to its DSS text.
"""

from __future__ import annotations

from pathlib import Path

_HEAD = """\
Clear
Set DefaultBaseFrequency=60
New Circuit.{name} basekv=12.47 pu=1.03 phases=3 bus1=src R1=0 X1=0.0001 R0=0 X0=0.0001
New LineCode.pri nphases=3 units=kft
~ rmatrix=[0.0868 | 0.0312 0.0887 | 0.0306 0.0302 0.0882]
~ xmatrix=[0.2025 | 0.0950 0.1961 | 0.0773 0.0724 0.2000]
~ cmatrix=[2.85 | -0.92 3.05 | -0.35 -0.58 2.73]
New LineCode.sec nphases=3 units=kft
~ rmatrix=[0.13 | 0.04 0.13 | 0.04 0.04 0.13] xmatrix=[0.30 | 0.10 0.30 | 0.09 0.10 0.30]
~ cmatrix=[3.0 | -0.8 3.0 | -0.6 -0.8 3.0]
New Line.feed phases=3 bus1=src bus2=p linecode=pri length=3 units=kft
"""

_TAIL = """
Set VoltageBases=[12.47, 4.16, 0.208]
CalcVoltageBases
Solve
"""

# split-phase service transformers on phases c and a (secondary legs on nodes 1 and 2, the second
# half-winding reversed: s.0.2), triplex secondaries with 120 V loads on each leg and 240 V loads across
CENTRE_TAPPED = """
New LineCode.tpx nphases=2 units=kft rmatrix=[0.50 | 0.16 0.50] xmatrix=[0.17 | 0.11 0.17] cmatrix=[3.2 | -1.6 3.2]
New Transformer.ct1 phases=1 windings=3 buses=[p.3 s1.1.0 s1.0.2] conns=[wye wye wye] kvs=[7.2 0.12 0.12]
~ kvas=[50 50 50] %rs=[0.6 1.2 1.2] xhl=2.04 xht=2.04 xlt=1.36
New Transformer.ct2 phases=1 windings=3 buses=[p.1 s2.1.0 s2.0.2] conns=[wye wye wye] kvs=[7.2 0.12 0.12]
~ kvas=[25 25 25] %rs=[0.6 1.2 1.2] xhl=2.04 xht=2.04 xlt=1.36
New Line.tx1 phases=2 bus1=s1.1.2 bus2=h1.1.2 linecode=tpx length=0.1 units=kft
New Line.tx2 phases=2 bus1=s1.1.2 bus2=h2.1.2 linecode=tpx length=0.08 units=kft
New Line.tx3 phases=2 bus1=s2.1.2 bus2=h3.1.2 linecode=tpx length=0.12 units=kft
New Load.h1a bus1=h1.1 phases=1 kV=0.12 kW=4 kvar=1.2
New Load.h1b bus1=h1.2 phases=1 kV=0.12 kW=2.5 kvar=0.8
New Load.h2ab bus1=h2.1.2 phases=1 kV=0.24 kW=7 kvar=2
New Load.h3a bus1=h3.1 phases=1 kV=0.12 kW=3 kvar=1
New Load.h3ab bus1=h3.1.2 phases=1 kV=0.24 kW=4 kvar=1.5
New PVSystem.pv3 bus1=h3.1.2 phases=1 kV=0.24 kVA=6 Pmpp=5 irradiance=1 pf=1
New Load.pb bus1=p.2 phases=1 kV=7.2 kW=60 kvar=20
"""

# delta primary, grounded-wye secondary: the secondary is shifted by 30 degrees
DELTA_WYE = """
New Transformer.dy phases=3 windings=2 buses=[p s] conns=[delta wye] kvs=[12.47 4.16] kvas=[1500 1500]
~ xhl=5.5 %rs=[0.6 0.6]
New Line.sl phases=3 bus1=s bus2=s2 linecode=sec length=2 units=kft
New Load.s2a bus1=s2.1 phases=1 kV=2.4 kW=300 kvar=120
New Load.s2b bus1=s2.2 phases=1 kV=2.4 kW=180 kvar=60
New Load.s2c bus1=s2.3 phases=1 kV=2.4 kW=240 kvar=90
"""

# the same unit defined from its secondary (bus1 downstream): the importer orients it away from the source
DELTA_WYE_REVERSED = DELTA_WYE.replace(
    "buses=[p s] conns=[delta wye] kvs=[12.47 4.16]", "buses=[s p] conns=[wye delta] kvs=[4.16 12.47]"
)

# delta - delta with delta legs (no ground on the secondary but the lines' capacitance)
DELTA_DELTA = """
New Transformer.dd phases=3 windings=2 buses=[p s] conns=[delta delta] kvs=[12.47 4.16] kvas=[1500 1500]
~ xhl=5.5 %rs=[0.6 0.6]
New Line.sl phases=3 bus1=s bus2=s2 linecode=sec length=2 units=kft
New Load.ab bus1=s2.1.2 phases=1 conn=delta kV=4.16 kW=300 kvar=120
New Load.bc bus1=s2.2.3 phases=1 conn=delta kV=4.16 kW=180 kvar=60
New Load.ca bus1=s2.3.1 phases=1 conn=delta kV=4.16 kW=240 kvar=90
"""

# wye primary with its neutral floating on node 4, delta secondary; the delta system's ground reference
# is a balanced grounded capacitor bank
FLOATING_WYE_DELTA = """
New Transformer.yd phases=3 windings=2 buses=[p.1.2.3.4 s] conns=[wye delta] kvs=[12.47 4.16] kvas=[1500 1500]
~ xhl=5.5 %rs=[0.6 0.6]
New Line.sl phases=3 bus1=s bus2=s2 linecode=sec length=2 units=kft
New Load.ab bus1=s2.1.2 phases=1 conn=delta kV=4.16 kW=250 kvar=100
New Load.bc bus1=s2.2.3 phases=1 conn=delta kV=4.16 kW=150 kvar=50
New Load.abc bus1=s2 phases=3 conn=delta kV=4.16 kW=300 kvar=120
New Capacitor.ref bus1=s2 phases=3 kvar=30 kV=4.16
"""

# grounded-wye primary, delta secondary (the same ground reference)
GROUNDED_WYE_DELTA = FLOATING_WYE_DELTA.replace("p.1.2.3.4", "p.1.2.3.0").replace("Transformer.yd", "Transformer.gyd")

# open wye - open delta: two single-phase units, primary phase to ground on a and b, secondaries across
# 1-2 and 2-3; one three-phase delta system behind them (merged into one branch)
OPEN_WYE_OPEN_DELTA = """
New Transformer.oa phases=1 windings=2 buses=[p.1.0 s.1.2] conns=[wye delta] kvs=[7.2 4.16] kvas=[750 750]
~ xhl=4 %rs=[0.5 0.5]
New Transformer.ob phases=1 windings=2 buses=[p.2.0 s.2.3] conns=[wye delta] kvs=[7.2 4.16] kvas=[750 750]
~ xhl=4 %rs=[0.5 0.5]
New Line.sl phases=3 bus1=s bus2=s2 linecode=sec length=1 units=kft
New Load.abc bus1=s2 phases=3 conn=delta kV=4.16 kW=450 kvar=180
New Load.ab bus1=s2.1.2 phases=1 conn=delta kV=4.16 kW=120 kvar=40
New Capacitor.ref bus1=s2 phases=3 kvar=30 kV=4.16
"""

# a bank of three single-phase three-winding units, wye - wye - delta, the tertiary serving its own bus
# (two branches from the primary bus that share the primary winding's impedance)
THREE_WINDING_TERTIARY = """
New XfmrCode.u3 phases=1 windings=3 conns=[wye wye delta] kvs=[7.2 2.4 4.16] kvas=[500 500 200]
~ xhl=6 xht=12 xlt=8 %rs=[0.3 0.3 0.6]
New Transformer.ta xfmrcode=u3 buses=[p.1.0 s.1.0 t.1.2]
New Transformer.tb xfmrcode=u3 buses=[p.2.0 s.2.0 t.2.3]
New Transformer.tc xfmrcode=u3 buses=[p.3.0 s.3.0 t.3.1]
New Line.sl phases=3 bus1=s bus2=s2 linecode=sec length=1.5 units=kft
New Line.tl phases=3 bus1=t bus2=t2 linecode=sec length=0.5 units=kft
New Load.sa bus1=s2.1 phases=1 kV=2.4 kW=250 kvar=90
New Load.sb bus1=s2.2 phases=1 kV=2.4 kW=300 kvar=120
New Load.sc bus1=s2.3 phases=1 kV=2.4 kW=200 kvar=60
New Load.t3 bus1=t2 phases=3 conn=delta kV=4.16 kW=240 kvar=90
New Capacitor.ref bus1=t2 phases=3 kvar=20 kV=4.16
"""

# a delta secondary whose only ground reference is a cable with unequal capacitances to ground:
# OpenDSS's phase-to-ground voltages there carry a neutral shift of several percent
FLOATING_NEUTRAL_SHIFT = """
New LineCode.cab nphases=3 units=kft rmatrix=[0.15 | 0.05 0.15 | 0.05 0.05 0.15]
~ xmatrix=[0.12 | 0.04 0.12 | 0.04 0.04 0.12] cmatrix=[60 | -5 40 | -2 -5 75]
New Transformer.gyd phases=3 windings=2 buses=[p.1.2.3.0 s] conns=[wye delta] kvs=[12.47 4.16] kvas=[1500 1500]
~ xhl=5.5 %rs=[0.6 0.6] ppm_antifloat=0
New Line.cable phases=3 bus1=s bus2=s2 linecode=cab length=3 units=kft
New Load.abc bus1=s2 phases=3 conn=delta kV=4.16 kW=600 kvar=200
New Load.ab bus1=s2.1.2 phases=1 conn=delta kV=4.16 kW=150 kvar=50
"""

# the same delta-wye unit loaded until its far bus sags to about 0.82 pu: the lossless model is 0.04 pu off
HEAVY_DELTA_WYE = """
New Transformer.dy phases=3 windings=2 buses=[p s] conns=[delta wye] kvs=[12.47 4.16] kvas=[6000 6000]
~ xhl=6 %rs=[0.5 0.5]
New Line.sl phases=3 bus1=s bus2=s2 linecode=sec length=2.5 units=kft
New Load.big bus1=s2 phases=3 conn=wye kV=4.16 kW=4200 kvar=2000 vminpu=0.7
"""

# grounded wye - wye whose secondary neutral (node 4) is grounded through 0.5 + j1 ohm (Rneut, Xneut):
# unbalanced loads drive a neutral current that shifts all three phases
IMPEDANCE_GROUNDED_WYE = """
New Transformer.zg phases=3 windings=2 buses=[p.1.2.3.0 s.1.2.3.4] conns=[wye wye] kvs=[12.47 4.16]
~ kvas=[1500 1500] xhl=5 %rs=[0.5 0.5]
~ wdg=2 rneut=0.5 xneut=1
New Line.sl phases=3 bus1=s bus2=s2 linecode=sec length=1 units=kft
New Load.s2a bus1=s2.1 phases=1 kV=2.4 kW=400 kvar=150
New Load.s2b bus1=s2.2 phases=1 kV=2.4 kW=100 kvar=30
New Load.s2c bus1=s2.3 phases=1 kV=2.4 kW=250 kvar=80
"""

CASES = {
    "centre_tapped": CENTRE_TAPPED,
    "delta_wye": DELTA_WYE,
    "delta_wye_reversed": DELTA_WYE_REVERSED,
    "delta_delta": DELTA_DELTA,
    "floating_wye_delta": FLOATING_WYE_DELTA,
    "grounded_wye_delta": GROUNDED_WYE_DELTA,
    "open_wye_open_delta": OPEN_WYE_OPEN_DELTA,
    "three_winding_tertiary": THREE_WINDING_TERTIARY,
    "floating_neutral_shift": FLOATING_NEUTRAL_SHIFT,
    "heavy_delta_wye": HEAVY_DELTA_WYE,
    "impedance_grounded_wye": IMPEDANCE_GROUNDED_WYE,
}


def write_case(folder: Path, name: str) -> Path:
    """Write case ``name`` as ``folder/name.dss`` and return its path."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.dss"
    path.write_text(_HEAD.format(name=name) + CASES[name] + _TAIL, encoding="utf-8")
    return path
