"""The ``[operation]`` table of a case config: how ``extods operate`` runs a day, and where its profiles come from
(``[operation.profiles]``; docs/config.md)."""

from __future__ import annotations

import math
import re
from datetime import datetime
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from extods.errors import InputError

SourceName = Literal["agent", "csv", "loadshapes"]
#: the baselines a day can compare with (the inverters' own behaviour, solved in OpenDSS: docs/operation.md)
BaselineName = Literal["no-control", "volt-var", "volt-watt", "pf-0.95-absorbing"]
BASELINE_NAMES: tuple[str, ...] = ("no-control", "volt-var", "volt-watt", "pf-0.95-absorbing")
_UNITS_S = {"s": 1.0, "sec": 1.0, "min": 60.0, "m": 60.0, "h": 3600.0}
_DURATION = re.compile(r"^\s*([0-9]*\.?[0-9]+)\s*([a-z]*)\s*$")


def parse_period_s(value: object) -> float:
    """Seconds of a period given as a number of seconds or a string ``15min``, ``900s``, ``1h``; ValueError else."""
    if isinstance(value, bool):
        raise InputError(f"period {value!r}: expected seconds or a duration such as 15min")
    if isinstance(value, int | float):
        seconds = float(value)
    else:
        m = _DURATION.match(str(value).lower())
        if m is None or m.group(2) not in ("", *_UNITS_S):
            raise InputError(f"period {value!r}: expected seconds or a duration such as 15min, 900s, 1h")
        seconds = float(m.group(1)) * _UNITS_S.get(m.group(2) or "s", 1.0)
    if not (seconds > 0 and math.isfinite(seconds)):
        raise InputError(f"period {value!r}: must be positive and finite")
    return seconds


class ProfileConfig(BaseModel):
    """The ``[operation.profiles]`` table of a case config (docs/config.md)."""

    model_config = ConfigDict(extra="forbid")

    precedence: list[SourceName] = Field(
        default_factory=lambda: ["loadshapes", "csv"],
        description="sources tried per load / PV unit, first first; the feeder's own value when none has one",
    )
    csv: Path | None = Field(None, description="CSV profile file, relative to the config file")
    loadshape_mode: Literal["yearly", "daily", "duty"] = Field(
        "yearly",
        description="which of a load's shapes apply: yearly (else daily, as OpenDSS), daily, or duty (else daily)",
    )

    @field_validator("precedence")
    @classmethod
    def _no_repeats(cls, value: list[str]) -> list[str]:
        if len(set(value)) != len(value):
            raise ValueError(f"names a source twice: {value}")
        return value


class OperationSection(BaseModel):
    """``[operation]``: continuous operation, one DOPF per period (``extods operate``, ``--serve``)."""

    model_config = ConfigDict(extra="forbid")

    period: str | float = Field("15min", description="period length: seconds, or 15min / 900s / 1h")
    start: datetime = Field(datetime(2024, 6, 21), description="the first period's start (profile time)")
    periods: int = Field(96, ge=1, description="periods of `extods operate` when --periods is not given")
    deadline_s: float | None = Field(
        None, gt=0, description="a period not converged this long after it began falls back (default 0.8 x period)")
    fallback: Literal["hold", "volt-var"] = Field(
        "hold", description="setpoints of a late period: the last converged ones, or the inverters' own Volt-VAR")
    warm_start: bool = Field(True, description="start each period's ADMM at the previous period's tau and lambda")
    ac_correction: bool = Field(
        False, description="re-anchor the next period's linear model at the OpenDSS voltages of this one")
    devices: Literal["fixed", "own-controls"] = Field(
        "fixed", description="regulators and capacitors: held as the feeder file states them, or left to their own "
        "controls in the AC check (taps move between periods; the next period's model is built at the new taps)")
    ready_timeout_s: float = Field(10.0, gt=0, description="how long a period waits for areas to apply its data")
    realtime: bool = Field(
        False, description="live: start each period at its wall-clock slot (default: back to back, a replay)")
    measure_timeout_s: float = Field(
        2.0, gt=0, description="how long a period waits for the agents' measurements ('agent' in precedence)")
    agent_profile: Path | None = Field(
        None, description="sim: the local profile file every simulated agent's measurement hook reads")
    baselines: list[BaselineName] = Field(
        default_factory=lambda: list(BASELINE_NAMES),
        description="the baselines solved in OpenDSS every period beside the DOPF: no-control, volt-var (IEEE 1547 "
                    "Volt-VAR), volt-watt (Volt-VAR with Volt-Watt), pf-0.95-absorbing; [] for none")
    profiles: ProfileConfig = Field(default_factory=ProfileConfig)

    @field_validator("baselines")
    @classmethod
    def _baselines_once(cls, value: list[str]) -> list[str]:
        if len(set(value)) != len(value):
            raise ValueError(f"names a baseline twice: {value}")
        return value

    @field_validator("period")
    @classmethod
    def _period(cls, value: str | float) -> str | float:
        parse_period_s(value)
        return value

    @property
    def period_s(self) -> float:
        return parse_period_s(self.period)

    def deadline_for(self, period_s: float) -> float:
        """The deadline of a period of ``period_s`` seconds: ``deadline_s``, or 0.8 x the period."""
        return float(self.deadline_s) if self.deadline_s is not None else 0.8 * period_s
