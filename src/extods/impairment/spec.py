"""The impairment file format (TOML a person writes), validated by pydantic, and its conversion to models.

docs/impairments.md documents every key. Every problem becomes one :class:`ImpairmentError` line naming
the file, the field and the value.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator

from extods.errors import ExtodsError
from extods.impairment.distributions import Constant, Distribution, Empirical, LogNormal, Normal, Uniform
from extods.impairment.links import AreaSettings, BurstyLoss, LossModel, NoLoss, RandomLoss, Schedule

__all__ = ["ImpairmentError", "ImpairmentFile", "build_parts", "describe_validation_error"]


class ImpairmentError(ExtodsError, ValueError):
    """An impairment description that cannot be used; the message is one line naming file, field and value."""


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


# strict: a number must be written as a number (no true/false, no quoted strings); integers are fine
Real = Annotated[float, Field(strict=True)]
NonNeg = Annotated[float, Field(strict=True, ge=0)]
Positive = Annotated[float, Field(strict=True, gt=0)]
Prob = Annotated[float, Field(strict=True, ge=0, le=1)]


def _at_least(other: str, value: float | None, info: ValidationInfo, default: float | None = None) -> None:
    """Field-level order check, so the error names the field and its value."""
    bound = info.data.get(other, default)
    if value is not None and bound is not None and value < bound:
        raise ValueError(f"must be >= {other}={bound}")


class _DistSpec(_Spec):
    min_s: NonNeg = 0.0
    max_s: NonNeg | None = None

    @field_validator("max_s")
    @classmethod
    def _bounds(cls, value: float | None, info: ValidationInfo) -> float | None:
        _at_least("min_s", value, info, 0.0)
        return value


class ConstantSpec(_DistSpec):
    dist: Literal["constant"]
    value_s: NonNeg


class UniformSpec(_DistSpec):
    dist: Literal["uniform"]
    low_s: NonNeg
    high_s: NonNeg

    @field_validator("high_s")
    @classmethod
    def _order(cls, value: float, info: ValidationInfo) -> float:
        _at_least("low_s", value, info)
        return value


class NormalSpec(_DistSpec):
    dist: Literal["normal"]
    mean_s: NonNeg
    std_s: NonNeg


class LognormalSpec(_DistSpec):
    dist: Literal["lognormal"]
    median_s: Positive | None = None
    mean_s: Positive | None = None
    sigma: NonNeg

    @model_validator(mode="after")
    def _one_location(self) -> LognormalSpec:
        if (self.median_s is None) == (self.mean_s is None):
            raise ValueError("give exactly one of median_s and mean_s")
        return self


class EmpiricalSpec(_DistSpec):
    dist: Literal["empirical"]
    samples_s: Annotated[list[NonNeg], Field(min_length=1)] | None = None
    file: str | None = None

    @model_validator(mode="after")
    def _one_source(self) -> EmpiricalSpec:
        if (self.samples_s is None) == (self.file is None):
            raise ValueError("give exactly one of samples_s and file")
        return self


DistSpec = Annotated[
    ConstantSpec | UniformSpec | NormalSpec | LognormalSpec | EmpiricalSpec, Field(discriminator="dist")
]
_DIST_TAGS = ("constant", "uniform", "normal", "lognormal", "empirical")


class NoLossSpec(_Spec):
    kind: Literal["none"]


class RandomLossSpec(_Spec):
    kind: Literal["random"]
    p: Prob


class BurstyLossSpec(_Spec):
    kind: Literal["bursty"]
    p_enter: Prob
    p_exit: Annotated[float, Field(strict=True, gt=0, le=1)]
    p_loss_bad: Prob = 1.0
    p_loss_good: Prob = 0.0


LossSpec = Annotated[NoLossSpec | RandomLossSpec | BurstyLossSpec, Field(discriminator="kind")]
_LOSS_TAGS = ("none", "random", "bursty")


class ReorderSpec(_Spec):
    p: Prob = 0.0
    extra_s: NonNeg = 0.0


class SettingsSpec(_Spec):
    """The per-link keys; in ``[defaults]`` a missing key means ideal, in ``[areas.N]`` 'as the defaults'."""

    downlink: DistSpec | None = None
    uplink: DistSpec | None = None
    loss: LossSpec | None = None
    duplicate_p: Prob | None = None
    reorder: ReorderSpec | None = None
    compute: DistSpec | None = None
    clock_offset_s: Real | None = None


class ScheduleSpec(_Spec):
    name: str | None = None
    period_s: Positive | None = None
    start_s: NonNeg = 0.0
    duration_s: Positive
    areas: Annotated[list[Annotated[int, Field(strict=True, ge=1)]], Field(min_length=1)] | None = None
    links: Annotated[list[Literal["downlink", "uplink"]], Field(min_length=1)] | None = None
    delay_scale: Positive = 1.0
    extra_delay_s: NonNeg = 0.0
    loss_p: Prob = 0.0

    @field_validator("duration_s")
    @classmethod
    def _window(cls, value: float, info: ValidationInfo) -> float:
        period_s = info.data.get("period_s")
        if period_s is not None and value > period_s:
            raise ValueError(f"must be <= period_s={period_s}")
        return value


class ImpairmentFile(_Spec):
    description: str | None = None
    defaults: SettingsSpec = SettingsSpec()
    areas: dict[Annotated[int, Field(ge=1)], SettingsSpec] = {}
    schedule: list[ScheduleSpec] = []


_TAGS = frozenset(_DIST_TAGS + _LOSS_TAGS)


def describe_validation_error(err: ValidationError) -> str:
    """The first pydantic error as ``field: message (value ...)``, with union tags left out of the path."""
    first = err.errors()[0]
    loc_parts = [str(p) for p in first["loc"]]
    # a discriminated union puts the chosen member's tag in the path (defaults.downlink.normal.std_s)
    loc_parts = [p for i, p in enumerate(loc_parts) if not (p in _TAGS and i > 0)]
    loc = ".".join(loc_parts) or "<root>"
    kind = first["type"]
    ctx = first.get("ctx") or {}
    value = first.get("input")
    if kind == "union_tag_invalid":
        key = str(ctx.get("discriminator", "")).strip("'")
        what = "distribution" if key == "dist" else "loss kind"
        return f"{loc}.{key}: unknown {what} {ctx.get('tag')!r} (expected one of {ctx.get('expected_tags')})"
    if kind == "union_tag_not_found":
        key = str(ctx.get("discriminator", "")).strip("'")
        return f"{loc}: missing key {key!r}"
    if kind == "extra_forbidden":
        return f"{loc}: unknown key (value {_short(value)})"
    if "[key]" in loc_parts:  # a table name under [areas] is not an area number
        loc = ".".join(p for p in loc_parts if p != "[key]")
        return f"{loc}: area numbers are integers >= 1 (value {_short(value)})"
    msg = first["msg"].removeprefix("Value error, ")
    if kind == "value_error" and isinstance(value, dict):  # a check over a whole table
        return f"{loc}: {msg}"
    return f"{loc}: {msg} (value {_short(value)})"


def _short(value: Any) -> str:
    shown = repr(value)
    return shown if len(shown) <= 60 else shown[:57] + "..."


def read_trace(path: Path) -> list[float]:
    """One column of seconds, an optional header line, blank lines and ``#`` comments skipped."""
    text = path.read_text(encoding="utf-8")
    values: list[float] = []
    first = True
    for lineno, row in enumerate(csv.reader(io.StringIO(text)), start=1):
        cells = [c.strip() for c in row]
        if not cells or all(not c for c in cells) or cells[0].startswith("#"):
            continue
        if len(cells) != 1:
            raise ValueError(f"line {lineno}: expected one column of seconds, found {len(cells)}")
        try:
            value = float(cells[0])
        except ValueError:
            if first:  # a header
                first = False
                continue
            raise ValueError(f"line {lineno}: not a number (value {cells[0]!r})") from None
        first = False
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"line {lineno}: delay must be finite and >= 0 (value {value!r})")
        values.append(value)
    if not values:
        raise ValueError("no samples")
    return values


def _dist(spec: Any, where: str, source: str, base_dir: Path | None) -> Distribution:
    bounds = {"min_s": spec.min_s, "max_s": spec.max_s}
    match spec:
        case ConstantSpec():
            return Constant(spec.value_s, **bounds)
        case UniformSpec():
            return Uniform(spec.low_s, spec.high_s, **bounds)
        case NormalSpec():
            return Normal(spec.mean_s, spec.std_s, **bounds)
        case LognormalSpec():
            if spec.median_s is not None:
                return LogNormal(spec.median_s, spec.sigma, **bounds)
            return LogNormal.from_mean(spec.mean_s, spec.sigma, **bounds)
        case EmpiricalSpec():
            if spec.samples_s is not None:
                return Empirical(spec.samples_s, None, **bounds)
            assert spec.file is not None
            path = Path(spec.file)
            if not path.is_absolute():
                path = (base_dir or Path(".")) / path
            try:
                values = read_trace(path)
            except OSError as exc:
                raise ImpairmentError(f"{source}: {where}.file: cannot read {str(path)!r} ({exc.strerror})") from None
            except (ValueError, UnicodeDecodeError) as exc:
                raise ImpairmentError(f"{source}: {where}.file: {str(path)!r} {exc}") from None
            return Empirical(values, spec.file, **bounds)
    raise AssertionError(f"unhandled distribution spec {spec!r}")


def _loss(spec: Any) -> LossModel:
    match spec:
        case RandomLossSpec():
            return RandomLoss(spec.p)
        case BurstyLossSpec():
            return BurstyLoss(spec.p_enter, spec.p_exit, spec.p_loss_bad, spec.p_loss_good)
    return NoLoss()


def _settings_values(spec: SettingsSpec, where: str, source: str, base_dir: Path | None) -> dict[str, Any]:
    """The keys a section sets, as :class:`AreaSettings` field values."""
    out: dict[str, Any] = {}
    for key in spec.model_fields_set:
        value = getattr(spec, key)
        if value is None:
            continue
        if key in ("downlink", "uplink", "compute"):
            out[key] = _dist(value, f"{where}.{key}", source, base_dir)
        elif key == "loss":
            out["loss"] = _loss(value)
        elif key == "reorder":
            out["reorder_p"], out["reorder_extra_s"] = value.p, value.extra_s
        else:
            out[key] = value
    return out


def build_parts(
    data: dict[str, Any], source: str, base_dir: Path | None
) -> tuple[AreaSettings, dict[int, dict[str, Any]], tuple[Schedule, ...], str | None]:
    """Validate ``data`` and turn it into (default settings, per-area overrides, schedules, description)."""
    try:
        spec = ImpairmentFile.model_validate(data)
    except ValidationError as exc:
        raise ImpairmentError(f"{source}: {describe_validation_error(exc)}") from None
    try:
        defaults = AreaSettings(**_settings_values(spec.defaults, "defaults", source, base_dir))
        overrides = {
            area: _settings_values(section, f"areas.{area}", source, base_dir)
            for area, section in sorted(spec.areas.items())
        }
        schedules = tuple(
            Schedule(
                duration_s=s.duration_s,
                period_s=s.period_s,
                start_s=s.start_s,
                delay_scale=s.delay_scale,
                extra_delay_s=s.extra_delay_s,
                loss_p=s.loss_p,
                areas=None if s.areas is None else frozenset(s.areas),
                links=None if s.links is None else frozenset(s.links),
                name=s.name if s.name is not None else f"schedule {i}",
            )
            for i, s in enumerate(spec.schedule)
        )
    except ImpairmentError:
        raise
    except ValueError as exc:  # a model-level check the schema did not already make
        raise ImpairmentError(f"{source}: {exc}") from None
    return defaults, overrides, schedules, spec.description
