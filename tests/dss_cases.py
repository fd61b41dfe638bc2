"""Small OpenDSS feeders written by the tests, so no test needs the reference feeders in ../shared.

Each function writes a self-contained ``.dss`` file into ``folder`` and returns its path. The main case,
:func:`write_small_feeder`, exercises every element kind the importer supports:

- a stiff 12.47 kV source, a delta-wye substation transformer down to 4.16 kV;
- three single-phase regulators on one bus pair whose RegControls move the taps off neutral;
- three-phase lines from a matrix linecode (units kft), from sequence data and from a LineGeometry;
- a two-phase lateral whose conductors are given out of phase order (``.3.1``) and a single-phase lateral;
- wye and delta loads of models 1, 2 and 5, a single-phase delta load, a three-phase delta load;
- a three-phase and a single-phase capacitor;
- an in-line wye-wye 4.16/0.48 kV transformer, defined from its 0.48 kV side with a fixed tap of 1.025,
  with a three-phase load and a Generator behind it;
- a PVSystem on the single-phase lateral;
- a switch opened by the script, behind which two buses and a load become an island;
- a tie switch ``tie`` that closes a loop unless it is opened (``open_switches=["tie"]``).
"""

from __future__ import annotations

import itertools
from pathlib import Path

_SMALL = """\
Clear
Set DefaultBaseFrequency=60
New Circuit.small basekv=12.47 pu=1.02 phases=3 bus1=src R1=0 X1=0.0001 R0=0 X0=0.0001

New Transformer.sub phases=3 windings=2 buses=[src b1] conns=[delta wye] kvs=[12.47 4.16] kvas=[5000 5000]
~ xhl=6 %loadloss=1

! three single-phase regulators, each with its own control
New Transformer.rega phases=1 windings=2 buses=[b1.1 b1r.1] conns=[wye wye] kvs=[2.4 2.4] kvas=[2000 2000]
~ xhl=0.01 %loadloss=0.0001
New Transformer.regb like=rega buses=[b1.2 b1r.2]
New Transformer.regc like=rega buses=[b1.3 b1r.3]
New RegControl.crega transformer=rega winding=2 vreg=124 band=1 ptratio=20
New RegControl.cregb transformer=regb winding=2 vreg=125 band=1 ptratio=20
New RegControl.cregc transformer=regc winding=2 vreg=123 band=1 ptratio=20

New LineCode.m3 nphases=3 units=kft
~ rmatrix=[0.0868 | 0.0312 0.0887 | 0.0306 0.0302 0.0882]
~ xmatrix=[0.2025 | 0.0950 0.1961 | 0.0773 0.0724 0.2000]
~ cmatrix=[2.85 | -0.92 3.05 | -0.35 -0.58 2.73]
New LineCode.m2 nphases=2 units=kft
~ rmatrix=[0.2650 | 0.0411 0.2660] xmatrix=[0.2700 | 0.0920 0.2690] cmatrix=[2.5 | -0.5 2.5]

New WireData.acsr336 diam=0.721 GMRac=0.0244 Rac=0.306 Runits=mi GMRunits=ft radunits=in
New WireData.acsr4 diam=0.257 GMRac=0.00452 Rac=1.12 Runits=mi GMRunits=ft radunits=in
New LineGeometry.oh3 nconds=4 nphases=3 units=ft reduce=yes
~ cond=1 wire=acsr336 x=-4 h=28
~ cond=2 wire=acsr336 x=-1.5 h=28
~ cond=3 wire=acsr336 x=3 h=28
~ cond=4 wire=acsr4 x=0 h=24

New Line.l1 phases=3 bus1=b1r.1.2.3 bus2=b2.1.2.3 linecode=m3 length=2 units=kft
New Line.l2 bus1=b2 bus2=b3 geometry=oh3 length=0.3 units=mi
New Line.l3 phases=2 bus1=b2.3.1 bus2=b4.3.1 linecode=m2 length=1.2 units=kft
New Line.l4 phases=1 bus1=b4.3 bus2=b5.3 r1=0.3 x1=0.25 r0=0.6 x0=0.9 c1=3 c0=1.5 length=1.5 units=kft
New Line.l5 phases=3 bus1=b3 bus2=b9 r1=0.12 x1=0.3 r0=0.4 x0=0.9 c1=3.2 c0=1.4 length=1 units=kft

! defined from its low-voltage side, with a fixed off-nominal tap that raises b6 by 2.5 %
New Transformer.t1 phases=3 windings=2 buses=[b6 b3] conns=[wye wye] kvs=[0.48 4.16] kvas=[300 300]
~ xhl=3.2 %rs=[0.6 0.6] taps=[1.025 1]

! a switch the script opens: b7 and b8 lose their supply and are dropped by the importer
New Line.sw1 phases=3 bus1=b9 bus2=b7 switch=yes r1=0.001 x1=0 r0=0.001 x0=0 c1=0 c0=0 length=1 units=none
New Line.l6 phases=3 bus1=b7 bus2=b8 linecode=m3 length=1 units=kft
! a tie switch that closes the loop b4 - b2 - b3 - b9 on phase a unless it is opened
New Line.tie phases=1 bus1=b9.1 bus2=b4.1 switch=yes r1=0.001 x1=0 r0=0.001 x0=0 c1=0 c0=0 length=1 units=none

New Load.ld3 bus1=b3 phases=3 conn=delta model=1 kV=4.16 kW=450 kvar=210
New Load.ld2a bus1=b2.1 phases=1 conn=wye model=2 kV=2.4 kW=120 kvar=60
New Load.ld2b bus1=b2.2 phases=1 conn=wye model=5 kV=2.4 kW=90 kvar=40
New Load.ld4 bus1=b4.3.1 phases=1 conn=delta model=2 kV=4.16 kW=80 kvar=35
New Load.ld5 bus1=b5.3 phases=1 conn=wye model=5 kV=2.4 kW=60 kvar=25
New Load.ld6 bus1=b6 phases=3 conn=wye model=2 kV=0.48 kW=150 kvar=60
New Load.ld9 bus1=b9 phases=3 conn=wye model=1 kV=4.16 kW=210 kvar=90
New Load.ld8 bus1=b8 phases=3 conn=wye model=1 kV=4.16 kW=90 kvar=30

New Capacitor.c3 bus1=b3 phases=3 kvar=300 kV=4.16
New Capacitor.c5 bus1=b5.3 phases=1 kvar=25 kV=2.4

New PVSystem.pv5 phases=1 bus1=b5.3 kV=2.4 kVA=60 Pmpp=50 irradiance=0.8 pf=1
New Generator.g6 phases=3 bus1=b6 kV=0.48 kW=40 kva=50 pf=1 model=1

Open Line.sw1 1

Set VoltageBases=[12.47, 4.16, 0.48]
CalcVoltageBases
"""


def write_small_feeder(folder: Path) -> Path:
    """The main test feeder (see the module docstring); radial once ``tie`` is opened."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "small.dss"
    path.write_text(_SMALL, encoding="utf-8")
    return path


def write_meshed_feeder(folder: Path) -> Path:
    """A four-bus ring 'm1 - m2 - m3 - m4 - m1' behind a radial line: the importer must name the loop."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "meshed.dss"
    lines = [
        "Clear",
        "New Circuit.meshed basekv=4.16 pu=1.0 phases=3 bus1=s R1=0 X1=0.0001 R0=0 X0=0.0001",
        "New Line.a phases=3 bus1=s bus2=m1 r1=0.2 x1=0.4 r0=0.5 x0=1 length=1 units=kft",
    ]
    ring = ["m1", "m2", "m3", "m4", "m1"]
    for i, (u, v) in enumerate(itertools.pairwise(ring)):
        lines.append(f"New Line.r{i} phases=3 bus1={u} bus2={v} r1=0.2 x1=0.4 r0=0.5 x0=1 length=1 units=kft")
    lines += [
        "New Load.l3 bus1=m3 phases=3 kV=4.16 kW=100 kvar=50",
        "Set VoltageBases=[4.16]",
        "CalcVoltageBases",
    ]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def write_with_extra(folder: Path, extra: str, name: str = "extra.dss") -> Path:
    """The small feeder with ``extra`` DSS lines inserted before the voltage bases (unsupported elements)."""
    folder.mkdir(parents=True, exist_ok=True)
    head, tail = _SMALL.split("Set VoltageBases", 1)
    path = folder / name
    path.write_text(head + extra.strip() + "\n\nSet VoltageBases" + tail, encoding="utf-8")
    return path
