"""Whole runs on top of the drivers: a live single run (``live_run``), a day of continuous operation over a
small driver interface (``day``) with a simulated (``sim_day``) and a live (``live_day``) implementation.

The drivers below (``extods.sim``, ``extods.net``) only adapt the sans-IO machines to virtual time or to
a socket; this package composes them with the case, the results writers and the operation day, and is
what the command line calls (docs/architecture.md).
"""
