"""Export a feeder as OpenDSS (the code lives in ``extods.feeder.dss``; this name is kept for callers)."""

from extods.feeder.dss.export import (
    BASE_FREQUENCY_HZ,
    MASTER_NAME,
    MIN_IMPEDANCE_OHM,
    DssExportError,
    export_dss,
    ungrounded_delta_buses,
)
from extods.feeder.dss.setpoints import SETPOINT_COLUMNS, Setpoints, read_setpoints_csv

__all__ = [
    "BASE_FREQUENCY_HZ",
    "MASTER_NAME",
    "MIN_IMPEDANCE_OHM",
    "SETPOINT_COLUMNS",
    "DssExportError",
    "Setpoints",
    "export_dss",
    "read_setpoints_csv",
    "ungrounded_delta_buses",
]
