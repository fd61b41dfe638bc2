"""Feeder data: the JSON format, OpenDSS import and export, per-unit bases."""

from extods.feeder.model import (
    PHASE_INDEX,
    PHASES,
    Branch,
    Bus,
    Capacitor,
    Feeder,
    FeederFormatError,
    Load,
    PVUnit,
    Reactor,
    Source,
    TransformerData,
    load_feeder,
    save_feeder,
)

__all__ = [
    "PHASES",
    "PHASE_INDEX",
    "Branch",
    "Bus",
    "Capacitor",
    "Feeder",
    "FeederFormatError",
    "Load",
    "PVUnit",
    "Reactor",
    "Source",
    "TransformerData",
    "load_feeder",
    "save_feeder",
]
