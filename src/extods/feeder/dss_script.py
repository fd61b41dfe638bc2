"""Run an OpenDSS master headless to its snapshot (the code lives in ``extods.feeder.dss.script``; this
name is kept for callers)."""

from extods.feeder.dss.script import SKIPPED_VERBS, SnapshotScript, run_snapshot, snapshot_script

__all__ = [
    "SKIPPED_VERBS",
    "SnapshotScript",
    "run_snapshot",
    "snapshot_script",
]
