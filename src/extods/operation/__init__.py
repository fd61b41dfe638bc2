"""Continuous operation: one DOPF per period over a day of load and PV, AC-checked (docs/operation.md)."""
