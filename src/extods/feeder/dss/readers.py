"""The table of element readers: OpenDSS class -> the function that reads one enabled element of it.

A reader gets the :class:`ReadContext` (the element already active in the engine) and the element's
name, and adds what it reads to ``ctx.raw``. A new element kind is one function (in a ``read_*`` module)
and one row of ``READERS``; the exporter (``export.py``) has the matching writer. Classes that do not
change a solved snapshot are skipped; controls whose effect the format cannot carry are announced.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

from extods.feeder.dss.raw import DssImportWarning, ReadContext
from extods.feeder.dss.read_branches import read_line
from extods.feeder.dss.read_generation import read_generator, read_pvsystem, read_storage
from extods.feeder.dss.read_loads import read_load
from extods.feeder.dss.read_shunts import read_capacitor, read_reactor
from extods.feeder.dss.read_source import read_vsource
from extods.feeder.dss.read_transformers import read_transformer

Reader = Callable[[ReadContext, str], None]


def skip(ctx: ReadContext, elem: str) -> None:
    """Meters, protection, and controls whose effect (a capacitor's switched state) the solved engine shows."""


def _dropped(cls: str) -> Reader:
    def announce(ctx: ReadContext, elem: str) -> None:
        warnings.warn(f"{ctx.raw.master}: {cls}.{elem} ignored: exported PV units run at fixed setpoints",
                      DssImportWarning, stacklevel=5)

    announce.__doc__ = f"A {cls} is not carried over: the exported PV units run at fixed setpoints."
    return announce


#: element classes that do not change a snapshot power flow once it is solved
PASSIVE_CLASSES = ("energymeter", "monitor", "sensor", "fuse", "recloser", "relay", "swtcontrol", "capcontrol")
#: controls of PV units and storage: their effect is not carried over (exported PVs run at fixed setpoints)
DROPPED_CONTROLS = ("invcontrol", "expcontrol", "storagecontroller", "gendispatcher", "upfccontrol")

READERS: dict[str, Reader] = {
    "vsource": read_vsource,
    "line": read_line,
    "transformer": read_transformer,
    "load": read_load,
    "capacitor": read_capacitor,
    "reactor": read_reactor,
    "pvsystem": read_pvsystem,
    "generator": read_generator,
    "storage": read_storage,
    **{cls: skip for cls in PASSIVE_CLASSES},
    **{cls: _dropped(cls) for cls in DROPPED_CONTROLS},
}
