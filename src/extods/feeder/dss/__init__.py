"""OpenDSS and the extods feeder format: import, export, and OpenDSS's power flow as the reference.

Layout (a new element kind is one reader function and one row of ``readers.READERS``, and one writer
function and one entry of ``export.WRITERS``):

- ``engine.py``: the private OpenDSS engine, one-line errors, the reads every reader shares;
- ``script.py``: a master run headless up to its snapshot;
- ``importer.py``: ``import_dss``, the pipeline solve -> read buses -> read elements -> assemble;
- ``readers.py``: the table OpenDSS class -> reader; ``read_*.py``: one reader per element kind
  (source, lines and series reactors, transformers, loads, shunts, generation, load shapes);
  ``coupled.py``: transformers held as a nodal admittance; ``raw.py``: what the readers produce;
- ``assemble.py``: merging, orientation away from the source, validation into a Feeder;
- ``export.py``: ``export_dss``, one writer per element kind; ``setpoints.py``: PV setpoint files;
- ``solve.py``: ``solve_dss`` and ``dss_solution_of`` (node voltages of a model or a feeder).

Everything here needs the server side (``extods[server]``: OpenDSSDirect.py, networkx).
"""

from extods.feeder.dss.export import DssExportError, export_dss, ungrounded_delta_buses
from extods.feeder.dss.importer import import_dss
from extods.feeder.dss.raw import DssImportError, DssImportWarning
from extods.feeder.dss.setpoints import read_setpoints_csv
from extods.feeder.dss.solve import DssSolveError, dss_solution_of, solve_dss

__all__ = [
    "DssExportError",
    "DssImportError",
    "DssImportWarning",
    "DssSolveError",
    "dss_solution_of",
    "export_dss",
    "import_dss",
    "read_setpoints_csv",
    "solve_dss",
    "ungrounded_delta_buses",
]
