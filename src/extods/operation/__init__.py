"""Continuous operation (``extods operate``): one DOPF per period over a day of load and PV, warm-started,
checked in OpenDSS, against the inverters' own Volt-VAR (docs/operation.md)."""
