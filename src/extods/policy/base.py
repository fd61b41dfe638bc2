"""The threshold-policy interface, the registry of policies by name, and policy spec strings.

A policy's parameters are the keyword arguments of its ``__init__``: the registry reads their names,
type hints and defaults to check a spec, convert its values and list what is accepted in errors, so a
plug-in declares nothing beyond a normal constructor.
"""

from __future__ import annotations

import abc
import inspect
import math
import numbers
import types
import typing
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

from extods.errors import InputError

__all__ = [
    "DelaySample",
    "ThresholdPolicy",
    "available_policies",
    "check_threshold",
    "get_policy_class",
    "make_policy",
    "parse_policy_spec",
    "policy_from_spec",
    "register_policy",
]


@dataclass(frozen=True, slots=True)
class DelaySample:
    """The measured timing of one area's update for one iteration (DESIGN.md section 3).

    ``rtt_s`` = dD + dU (no clock sync needed), ``t_lo_s`` the local optimisation time the agent
    reported, ``d_s`` = RTT + Tlo, ``dd_s``/``du_s`` the downlink/uplink split when a clock offset
    estimate exists, ``on_time`` whether the update arrived inside the iteration's window.

    ``rtt_s``, ``t_lo_s`` and ``d_s`` are exact on any clocks. ``dd_s``/``du_s`` are as good as the case's
    ``[clock] source``: one way on trusted clocks (``system``), or split with the offset estimate
    (``estimated``), which two-way stamps give only up to the path asymmetry; the built-in policies use
    only the exact three.
    """

    area: int
    iteration: int
    rtt_s: float
    t_lo_s: float
    d_s: float
    dd_s: float | None
    du_s: float | None
    on_time: bool

    def __post_init__(self) -> None:
        for field in ("rtt_s", "t_lo_s", "d_s"):
            value = getattr(self, field)
            try:
                finite = not isinstance(value, bool) and math.isfinite(value)
            except TypeError:
                finite = False
            if not finite:
                raise PolicyError(f"DelaySample area {self.area} iteration {self.iteration}: {field}={value!r}")


class PolicyError(InputError):
    """A policy name, spec or parameter that cannot be used, or a window a policy returned; one line."""


class ThresholdPolicy(abc.ABC):
    """How long the coordinator waits for local updates in each iteration.

    Call order per iteration ``k``: :meth:`threshold_s` at broadcast time (the window, seconds after the
    broadcast; the coordinator ends the wait early once every update for ``k`` is in), then
    :meth:`observe` for every measured update (on time or late) and :meth:`observe_lost` for every
    update known lost, then :meth:`iteration_ended` after consensus. Only :meth:`threshold_s` is
    required; the hooks default to doing nothing. Implementations are pure: no I/O, no clocks.
    """

    name: ClassVar[str]
    #: the policy waits for every area's update (its window is only a deadlock guard): under
    #: ``[protocol] rebroadcast = "wait-all"`` the coordinator then re-sends an overdue area's broadcast
    waits_for_all: ClassVar[bool] = False

    @abc.abstractmethod
    def threshold_s(self, k: int) -> float:
        """The wait window for iteration ``k``, seconds after the broadcast."""

    def observe(self, sample: DelaySample) -> None:  # noqa: B027 - optional hook
        """One measured update (also late ones, so an adaptive policy sees what it cuts off)."""

    def observe_lost(self, area: int, k: int) -> None:  # noqa: B027 - optional hook
        """Area ``area``'s update for iteration ``k`` is counted as lost."""

    def iteration_ended(self, k: int) -> None:  # noqa: B027 - optional hook
        """Consensus for iteration ``k`` is done; the next call is ``threshold_s(k + 1)``."""

    def describe(self) -> dict[str, Any]:
        """``{"name": ..., <parameter>: <value>, ...}`` for summary.json (JSON-serialisable).

        The default reads an attribute named like each constructor parameter; override it when the
        policy stores its parameters differently.
        """
        out: dict[str, Any] = {"name": self.name}
        for param in _parameters(type(self)):
            if hasattr(self, param.name):
                out[param.name] = getattr(self, param.name)
        return out


def check_threshold(policy: ThresholdPolicy, k: int, value: object) -> float:
    """A window a policy returned, as a float; a one-line ValueError unless it is finite and > 0.

    (NaN would never close the window, inf neither, and <= 0 closes it before anyone can answer.)
    """
    number = isinstance(value, numbers.Real) and not isinstance(value, bool)
    out = float(value) if number else math.nan  # type: ignore[arg-type]
    if not (math.isfinite(out) and out > 0.0):
        name = getattr(policy, "name", type(policy).__name__)
        raise PolicyError(f"policy {name!r} returned threshold {value!r} s for iteration {k}: "
                         "a threshold must be a finite number of seconds > 0")
    return out


_REGISTRY: dict[str, type[ThresholdPolicy]] = {}
P = TypeVar("P", bound=type[ThresholdPolicy])


def register_policy(cls: P) -> P:
    """Class decorator: make ``cls`` available by ``cls.name`` to :func:`make_policy` and spec strings."""
    if not (isinstance(cls, type) and issubclass(cls, ThresholdPolicy)):
        raise PolicyError(f"policy class {cls!r} is not a ThresholdPolicy")
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name or any(c in name for c in ":,= ") or name != name.lower():
        raise PolicyError(f"policy class {cls.__qualname__}: name must be lower case without ':,= ', got {name!r}")
    known = _REGISTRY.get(name)
    # the same class registered again (its module re-imported) replaces itself; another class may not
    if known is not None and (known.__module__, known.__qualname__) != (cls.__module__, cls.__qualname__):
        raise PolicyError(f"policy name {name!r} is already registered by {known.__module__}.{known.__qualname__}")
    _REGISTRY[name] = cls
    return cls


def available_policies() -> list[str]:
    """Registered policy names, sorted."""
    return sorted(_REGISTRY)


def get_policy_class(name: str) -> type[ThresholdPolicy]:
    """The class registered as ``name``; ValueError listing the registered names otherwise."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise PolicyError(f"unknown threshold policy {name!r}; available: {', '.join(available_policies())}") from None


@dataclass(frozen=True, slots=True)
class _Param:
    name: str
    conv: type | None  # float, int, str, bool, or None when unannotated
    default: Any  # inspect.Parameter.empty when required


def _unwrap(hint: Any) -> type | None:
    """``float | None`` -> float; plain classes pass through; anything else -> None (no conversion)."""
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        hint = args[0] if len(args) == 1 else None
    return hint if hint in (float, int, str, bool) else None


def _parameters(cls: type[ThresholdPolicy]) -> list[_Param]:
    sig = inspect.signature(cls.__init__)
    try:
        hints = typing.get_type_hints(cls.__init__)
    except Exception:  # unresolvable annotations: fall back to no conversion
        hints = {}
    out = []
    for p in list(sig.parameters.values())[1:]:
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            continue
        out.append(_Param(p.name, _unwrap(hints.get(p.name)), p.default))
    return out


def _accepted(name: str, params: list[_Param]) -> str:
    """The one-line tail of every parameter error: what ``name`` accepts, with defaults."""
    if not params:
        return f"{name} takes no parameters"
    items = [p.name + (" (required)" if p.default is inspect.Parameter.empty else f"={p.default}") for p in params]
    return f"accepted: {', '.join(items)}"


def _resolve_key(key: str, by_name: dict[str, _Param]) -> str | None:
    """Exact parameter name, or the name with the unit suffix left off (``thr0`` for ``thr0_s``)."""
    if key in by_name:
        return key
    return key + "_s" if key + "_s" in by_name else None


def _convert(policy: str, param: _Param, text: str, params: list[_Param]) -> Any:
    """Convert one spec value to the parameter's annotated type; ValueError naming it otherwise."""
    kind = param.conv
    try:
        if param.default is None and text.lower() in ("none", ""):
            return None
        if kind is bool:
            low = text.lower()
            if low in ("true", "yes", "1", "on"):
                return True
            if low in ("false", "no", "0", "off"):
                return False
            raise PolicyError
        if kind is int:
            return int(text)
        if kind is float:
            return float(text)
        if kind is str:
            return text
        for conv in (int, float):  # unannotated: the most specific number, else the text
            try:
                return conv(text)
            except ValueError:
                pass
        return text
    except ValueError:
        expected = {bool: "true/false", int: "an integer", float: "a number"}.get(kind, "a value")
        raise PolicyError(
            f"policy {policy!r}: {param.name}={text!r} is not {expected}; {_accepted(policy, params)}"
        ) from None


def parse_policy_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """Parse ``NAME[:VALUE][,KEY=VALUE...]`` into ``(name, params)`` with typed values.

    Forms: ``wait-all``, ``static:0.20``, ``dynamic``, ``dynamic:thr0=0.2,batch=5,alpha=1.27``. A bare
    first value sets the policy's first constructor parameter (``static:0.2`` is ``threshold_s=0.2``,
    ``wait-all:60`` is ``ceiling_s=60``); a key may leave off the ``_s`` unit suffix (``thr0``). Values
    are converted by the parameter's type hint. Required parameters are checked by :func:`make_policy`.
    Raises ValueError (one line, listing what is accepted) on an unknown name, key or bad value.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise PolicyError(f"empty threshold policy spec; available: {', '.join(available_policies())}")
    name, sep, rest = spec.strip().partition(":")
    name = name.strip()
    cls = get_policy_class(name)
    params = _parameters(cls)
    by_name = {p.name: p for p in params}
    out: dict[str, Any] = {}
    if sep and not rest.strip():
        raise PolicyError(f"policy spec {spec!r} has nothing after ':'; {_accepted(name, params)}")
    items = [item.strip() for item in rest.split(",")] if sep else []
    for i, item in enumerate(items):
        key_text, eq, value = item.partition("=")
        if not eq:
            if i != 0 or not params:
                raise PolicyError(f"policy spec {spec!r}: {item!r} needs KEY=VALUE; {_accepted(name, params)}")
            key: str | None = params[0].name
            value = item
        else:
            key = _resolve_key(key_text.strip(), by_name)
            if key is None:
                raise PolicyError(f"policy {name!r}: unknown parameter {key_text.strip()!r}; {_accepted(name, params)}")
        if key in out:
            raise PolicyError(f"policy spec {spec!r} sets {key} twice; {_accepted(name, params)}")
        out[key] = _convert(name, by_name[key], value.strip(), params)
    return name, out


def make_policy(name: str, **params: Any) -> ThresholdPolicy:
    """A fresh policy ``name`` built with ``params`` (exact names or without the ``_s`` suffix).

    String values are converted as in a spec string. ValueError (one line, listing what is accepted)
    on an unknown name, an unknown or missing parameter, or a value the policy refuses.
    """
    cls = get_policy_class(name)
    declared = _parameters(cls)
    by_name = {p.name: p for p in declared}
    takes_extra = any(p.kind is p.VAR_KEYWORD for p in inspect.signature(cls.__init__).parameters.values())
    kwargs: dict[str, Any] = {}
    for key, value in params.items():
        resolved = _resolve_key(key, by_name)
        if resolved is None:
            if not takes_extra:
                raise PolicyError(f"policy {name!r}: unknown parameter {key!r}; {_accepted(name, declared)}")
            resolved = key
        if resolved in kwargs:
            raise PolicyError(f"policy {name!r}: {resolved} given twice; {_accepted(name, declared)}")
        if isinstance(value, str) and resolved in by_name:
            value = _convert(name, by_name[resolved], value, declared)
        kwargs[resolved] = value
    missing = [p.name for p in declared if p.default is inspect.Parameter.empty and p.name not in kwargs]
    if missing:
        raise PolicyError(f"policy {name!r} needs {', '.join(missing)}; {_accepted(name, declared)}")
    return cls(**kwargs)


def policy_from_spec(spec: str) -> ThresholdPolicy:
    """``make_policy(*parse_policy_spec(spec))``: a fresh policy from a spec string."""
    name, params = parse_policy_spec(spec)
    return make_policy(name, **params)
