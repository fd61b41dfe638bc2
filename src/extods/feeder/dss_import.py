"""Import an OpenDSS model (the code lives in ``extods.feeder.dss``; this name is kept for callers)."""

from extods.feeder.dss.importer import import_dss
from extods.feeder.dss.raw import DssImportError, DssImportWarning
from extods.feeder.dss.read_generation import DISPATCHABLE_GENERATOR_MODELS

__all__ = [
    "DISPATCHABLE_GENERATOR_MODELS",
    "DssImportError",
    "DssImportWarning",
    "import_dss",
]
