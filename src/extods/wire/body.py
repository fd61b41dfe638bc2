"""Message types and their msgpack bodies: message <-> plain msgpack array, validated both ways.

Every body is a msgpack array with the message's fields in declaration order; the iteration of
Broadcast/LocalUpdate travels in the datagram header instead of the body. Float arrays are msgpack
bin holding little-endian float64 values. Decoding is strict (exact types, ranges, no extra
elements) so that anything a peer did not mean to send is dropped as malformed, never half-used.
See docs/protocol.md for the same rules in prose.
"""

from __future__ import annotations

import itertools
import operator
from enum import IntEnum
from typing import Any

import numpy as np

from extods.errors import ExtodsError
from extods.wire.messages import (
    RADIO_KPI_FIELDS,
    Broadcast,
    Challenge,
    ClockProbe,
    ClockReply,
    ConfigAck,
    ConfigChunk,
    FinalSetpoints,
    Fragment,
    Hello,
    Hello2,
    LocalUpdate,
    Measurement,
    MeasureRequest,
    Message,
    PeriodAck,
    PeriodChunk,
    SetpointsAck,
    Shutdown,
)

U16 = 1 << 16
U32 = 1 << 32
U64 = 1 << 64
MAX_DROP_REASONS = 32  # drop counters an agent may report in its SetpointsAck
MAX_DROP_REASON_CHARS = 32  # and the length of each reason's name
MAX_SELECTIVE_ACKS = 64  # indices above the cumulative point a ConfigAck / PeriodAck may list
FRESH_BYTES = 16  # the coordinator's freshness token (Challenge; echoed in Hello)
BROADCAST_CURVATURE = 1  # Broadcast flags bit 0: answer with ALADIN's gradient, curvature and active-set digest


class MsgType(IntEnum):
    """The header's msg_type byte."""

    HELLO = 1
    CONFIG_CHUNK = 2
    CONFIG_ACK = 3
    CLOCK_PROBE = 4
    CLOCK_REPLY = 5
    BROADCAST = 6
    LOCAL_UPDATE = 7
    FINAL_SETPOINTS = 8
    SETPOINTS_ACK = 9
    SHUTDOWN = 10
    CHALLENGE = 11
    HELLO2 = 12
    PERIOD_CHUNK = 13
    PERIOD_ACK = 14
    MEASURE_REQUEST = 15
    MEASUREMENT = 16
    FRAGMENT = 17


MESSAGE_CLASSES: dict[MsgType, type] = {
    MsgType.HELLO: Hello,
    MsgType.CONFIG_CHUNK: ConfigChunk,
    MsgType.CONFIG_ACK: ConfigAck,
    MsgType.CLOCK_PROBE: ClockProbe,
    MsgType.CLOCK_REPLY: ClockReply,
    MsgType.BROADCAST: Broadcast,
    MsgType.LOCAL_UPDATE: LocalUpdate,
    MsgType.FINAL_SETPOINTS: FinalSetpoints,
    MsgType.SETPOINTS_ACK: SetpointsAck,
    MsgType.SHUTDOWN: Shutdown,
    MsgType.CHALLENGE: Challenge,
    MsgType.HELLO2: Hello2,
    MsgType.PERIOD_CHUNK: PeriodChunk,
    MsgType.PERIOD_ACK: PeriodAck,
    MsgType.MEASURE_REQUEST: MeasureRequest,
    MsgType.MEASUREMENT: Measurement,
    MsgType.FRAGMENT: Fragment,
}
MSG_TYPE_OF: dict[type, MsgType] = {cls: t for t, cls in MESSAGE_CLASSES.items()}

# Who may send what: coordinator -> agent, agent -> coordinator (Shutdown goes both ways).
DOWNLINK: frozenset[type] = frozenset({Challenge, ConfigChunk, ClockProbe, Broadcast, FinalSetpoints, Shutdown,
                                      PeriodChunk, MeasureRequest, Fragment})
UPLINK: frozenset[type] = frozenset({Hello, Hello2, ConfigAck, ClockReply, LocalUpdate, SetpointsAck, Shutdown,
                                    PeriodAck, Measurement, Fragment})

# The handshake: session_id 0, tagged with the link key, no replay window (docs/protocol.md section 7).
HANDSHAKE: frozenset[type] = frozenset({Hello, Challenge, Hello2})
NONCE_BYTES = 16
COOKIE_BYTES = 16

# Messages whose iteration lives in the header (and not in the body).
ITERATION_IN_HEADER: frozenset[type] = frozenset({Broadcast, LocalUpdate})


# ---------------------------------------------------------------- encoding (trusted input, loud errors)


def _enc_uint(value: Any, limit: int, name: str) -> int:
    try:
        number = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an integer, got {value!r}") from None
    if not 0 <= number < limit:
        raise ValueError(f"{name} = {number} is outside 0..{limit - 1}")
    return number


def _enc_float(value: Any, name: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None


def _enc_str(value: Any, name: str) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{name} must be a str, got {value!r}")
    return value


def _enc_bytes(value: Any, name: str, size: int | None = None) -> bytes:
    if not isinstance(value, bytes | bytearray | memoryview):
        raise ValueError(f"{name} must be bytes, got {type(value).__name__}")
    value = bytes(value)
    if size is not None and len(value) != size:
        raise ValueError(f"{name} must be {size} bytes, got {len(value)}")
    return value


def _enc_array(value: np.ndarray) -> bytes:
    return np.ascontiguousarray(value, dtype="<f8").tobytes()


def _enc_chunk(name: str, id_name: str, id_value: Any, id_limit: int, index: Any, count: Any,
               data: Any) -> list[Any]:
    """A ConfigChunk or PeriodChunk: [id, index, count, data]."""
    count = _enc_uint(count, U32, f"{name}.count")
    index = _enc_uint(index, U32, f"{name}.index")
    if not index < count:
        raise ValueError(f"{name}.index = {index} is not below count = {count}")
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ValueError(f"{name}.data must be bytes, got {type(data).__name__}")
    return [_enc_uint(id_value, id_limit, f"{name}.{id_name}"), index, count, bytes(data)]


def _enc_ack(name: str, id_name: str, id_value: Any, id_limit: int, below: Any, selective: Any,
             ready: Any) -> list[Any]:
    """A ConfigAck or PeriodAck: [id, below, selective, ready]."""
    if not isinstance(ready, bool | np.bool_):
        raise ValueError(f"{name}.ready must be a bool, got {ready!r}")
    below = _enc_uint(below, U32, f"{name}.below")
    listed = [_enc_uint(i, U32, f"{name}.selective[]") for i in selective]
    if len(listed) > MAX_SELECTIVE_ACKS:
        raise ValueError(f"{name}.selective: {len(listed)} indices, at most {MAX_SELECTIVE_ACKS}")
    if any(i < below for i in listed) or any(b <= a for a, b in itertools.pairwise(listed)):
        raise ValueError(f"{name}.selective must be ascending indices at or above below = {below}")
    return [_enc_uint(id_value, id_limit, f"{name}.{id_name}"), below, listed, bool(ready)]


def encode_body(msg: Message) -> list[Any]:
    """The msgpack array for ``msg`` (without the header-borne iteration); ValueError if out of range."""
    match msg:
        case Hello():
            fresh = _enc_bytes(msg.fresh, "Hello.fresh")
            if len(fresh) not in (0, FRESH_BYTES):
                raise ValueError(f"Hello.fresh must be empty or {FRESH_BYTES} bytes, got {len(fresh)}")
            return [
                _enc_uint(msg.area, U16, "Hello.area"),
                _enc_bytes(msg.nonce, "Hello.nonce", NONCE_BYTES),
                _enc_str(msg.agent_version, "Hello.agent_version"),
                fresh,
                _enc_bytes(msg.padding, "Hello.padding"),
            ]
        case Challenge() | Hello2():
            name = type(msg).__name__
            body = [
                _enc_bytes(msg.nonce_a, f"{name}.nonce_a", NONCE_BYTES),
                _enc_bytes(msg.nonce_c, f"{name}.nonce_c", NONCE_BYTES),
                _enc_bytes(msg.cookie, f"{name}.cookie", COOKIE_BYTES),
            ]
            if isinstance(msg, Challenge):
                body.append(_enc_bytes(msg.fresh, "Challenge.fresh", FRESH_BYTES))
            return body
        case ConfigChunk():
            return _enc_chunk("ConfigChunk", "config_id", msg.config_id, U64, msg.index, msg.count, msg.data)
        case ConfigAck():
            return _enc_ack("ConfigAck", "config_id", msg.config_id, U64, msg.below, msg.selective, msg.ready)
        case PeriodChunk():
            return _enc_chunk("PeriodChunk", "period", msg.period, U32, msg.index, msg.count, msg.data)
        case PeriodAck():
            return _enc_ack("PeriodAck", "period", msg.period, U32, msg.below, msg.selective, msg.ready)
        case MeasureRequest():
            return [_enc_uint(msg.period, U32, "MeasureRequest.period"),
                    _enc_float(msg.t_start, "MeasureRequest.t_start"),
                    _enc_float(msg.period_s, "MeasureRequest.period_s")]
        case Measurement():
            return [_enc_uint(msg.period, U32, "Measurement.period"), _enc_bytes(msg.data, "Measurement.data")]
        case ClockProbe():
            return [_enc_float(msg.t1, "ClockProbe.t1")]
        case ClockReply():
            return [
                _enc_float(msg.t1, "ClockReply.t1"),
                _enc_float(msg.t2, "ClockReply.t2"),
                _enc_float(msg.t3, "ClockReply.t3"),
            ]
        case Broadcast():
            return _enc_broadcast(msg)
        case LocalUpdate():
            return _enc_local_update(msg)
        case FinalSetpoints():
            if not isinstance(msg.converged, bool | np.bool_):
                raise ValueError(f"FinalSetpoints.converged must be a bool, got {msg.converged!r}")
            rows = []
            for n, row in enumerate(msg.setpoints):
                if len(row) != 4:
                    raise ValueError(f"FinalSetpoints.setpoints[{n}] must be (pv, phase, p_kw, q_kvar)")
                pv, phase, p_kw, q_kvar = row
                where = f"FinalSetpoints.setpoints[{n}]"
                rows.append(
                    [
                        _enc_str(pv, f"{where}.pv"),
                        _enc_str(phase, f"{where}.phase"),
                        _enc_float(p_kw, f"{where}.p_kw"),
                        _enc_float(q_kvar, f"{where}.q_kvar"),
                    ]
                )
            return [bool(msg.converged), rows, _enc_uint(msg.period, U32, "FinalSetpoints.period")]
        case SetpointsAck():
            count = _enc_uint(msg.count, U32, "SetpointsAck.count")
            if not msg.drops:
                return [count]
            if len(msg.drops) > MAX_DROP_REASONS:
                raise ValueError(f"SetpointsAck.drops: {len(msg.drops)} reasons, at most {MAX_DROP_REASONS}")
            if any(not 0 < len(r) <= MAX_DROP_REASON_CHARS for r, _ in msg.drops):
                raise ValueError(f"SetpointsAck.drops: a reason must have 1..{MAX_DROP_REASON_CHARS} characters")
            return [count, [[_enc_str(r, "SetpointsAck.drops[].reason"), _enc_uint(n, U32, "SetpointsAck.drops[]")]
                            for r, n in msg.drops]]
        case Shutdown():
            return [_enc_str(msg.reason, "Shutdown.reason")]
        case Fragment():
            count = _enc_uint(msg.count, U16, "Fragment.count")
            index = _enc_uint(msg.index, U16, "Fragment.index")
            if not index < count:
                raise ValueError(f"Fragment.index = {index} is not below count = {count}")
            return [_enc_uint(msg.msg_type, 256, "Fragment.msg_type"), index, count,
                    _enc_bytes(msg.data, "Fragment.data")]
    raise TypeError(f"not a wire message: {type(msg).__name__}")


# ---------------------------------------------------------------- decoding (untrusted input, strict)


class MalformedBody(ExtodsError, ValueError):
    """The body does not match its message type's schema."""


def _fields(obj: Any, n: int) -> list[Any]:
    if type(obj) is not list or len(obj) != n:
        raise MalformedBody(f"body must be an array of {n} elements")
    return obj


MAX_KPI_KEYS = 16
MAX_KPI_TEXT = 32


def _enc_kpi(kpi: tuple[tuple[str, float | str], ...]) -> dict[str, float | str]:
    out: dict[str, float | str] = {}
    for name, value in kpi:
        kind = RADIO_KPI_FIELDS.get(name)
        if kind is None:
            raise ValueError(f"LocalUpdate.kpi: unknown KPI {name!r}")
        out[name] = _enc_float(value, f"LocalUpdate.kpi.{name}") if kind is float else \
            _enc_str(str(value)[:MAX_KPI_TEXT], f"LocalUpdate.kpi.{name}")
    return out


def _kpi(value: Any) -> tuple[tuple[str, float | str], ...]:
    """LocalUpdate's optional KPI map: known names of the right kind kept in RADIO_KPI_FIELDS order, other
    names ignored (a newer agent may send more), a known name of the wrong kind malformed."""
    if type(value) is not dict or len(value) > MAX_KPI_KEYS or not all(type(k) is str for k in value):
        raise MalformedBody(f"LocalUpdate kpi must be a map of at most {MAX_KPI_KEYS} string keys")
    out: list[tuple[str, float | str]] = []
    for name, kind in RADIO_KPI_FIELDS.items():
        if name not in value:
            continue
        if kind is float:
            x = _float(value[name])
            if x != x or x in (float("inf"), float("-inf")):
                raise MalformedBody(f"LocalUpdate kpi {name} must be finite")
            out.append((name, x))
        else:
            text = _str(value[name])
            if len(text) > MAX_KPI_TEXT:
                raise MalformedBody(f"LocalUpdate kpi {name} longer than {MAX_KPI_TEXT} characters")
            out.append((name, text))
    return tuple(out)


def _enc_broadcast(msg: Broadcast) -> list[Any]:
    """Broadcast's body: rho and flags only when set."""
    body = [_enc_array(msg.tau), _enc_array(msg.lam), _enc_float(msg.t1, "Broadcast.t1")]
    if len(msg.rho) or msg.curvature:  # optional 4th element: per-entry rho set by the coordinator
        body.append(_enc_array(msg.rho))
    if msg.curvature:  # optional 5th element: flags (bit 0: answer with ALADIN's curvature)
        body.append(BROADCAST_CURVATURE)
    return body


def _enc_local_update(msg: LocalUpdate) -> list[Any]:
    """LocalUpdate's body: kpi and ALADIN's answer only when set."""
    return [
        _enc_array(msg.gamma),
        _enc_float(msg.t2, "LocalUpdate.t2"),
        _enc_float(msg.t3, "LocalUpdate.t3"),
        _enc_float(msg.t_lo_s, "LocalUpdate.t_lo_s"),
        _enc_str(msg.status, "LocalUpdate.status"),
        _enc_float(msg.objective, "LocalUpdate.objective"),
        _enc_array(msg.pv),
        # optional 8th element: the radio KPIs; 9th: ALADIN's answer (the KPIs then an empty map at least)
        *([_enc_kpi(msg.kpi)] if msg.kpi or msg.has_curvature else []),
        *([[_enc_array(msg.gradient), _enc_array(msg.curvature),
            _enc_uint(msg.active_set, U64, "LocalUpdate.active_set")]] if msg.has_curvature else []),
    ]


def _dec_broadcast(obj: Any, iteration: int) -> Broadcast:
    """Broadcast from its body (3, 4 or 5 elements)."""
    curvature = False
    if type(obj) is list and len(obj) == 5:
        if _uint(obj[4], U32) != BROADCAST_CURVATURE:
            raise MalformedBody(f"Broadcast flags must be {BROADCAST_CURVATURE}")
        curvature = True
        obj = obj[:4]
        if obj[3] == b"":  # no rho, but flags
            obj = obj[:3]
    if type(obj) is list and len(obj) == 4:
        tau, lam, t1, rho = obj
        rho_arr = _array(rho)
        if not len(rho_arr) or not np.all(np.isfinite(rho_arr) & (rho_arr > 0)):
            raise MalformedBody("Broadcast rho must be positive finite values")
    else:
        tau, lam, t1 = _fields(obj, 3)
        rho_arr = np.zeros(0)
    tau_arr, lam_arr = _array(tau), _array(lam)
    if len(rho_arr) and len(rho_arr) != len(tau_arr):
        raise MalformedBody("Broadcast rho and tau differ in length")
    return Broadcast(iteration=iteration, tau=tau_arr, lam=lam_arr, t1=_float(t1), rho=rho_arr,
                     curvature=curvature)


def _dec_local_update(obj: Any, iteration: int) -> LocalUpdate:
    """LocalUpdate from its body (7, 8 or 9 elements)."""
    kpi: tuple[tuple[str, float | str], ...] = ()
    answer: dict[str, Any] = {}
    if type(obj) is list and len(obj) == 9:
        answer = _aladin_answer(obj[8])
        obj = obj[:8]
    if type(obj) is list and len(obj) == 8:
        kpi = _kpi(obj[7])
        obj = obj[:7]
    gamma, t2, t3, t_lo_s, status, objective, pv = _fields(obj, 7)
    return LocalUpdate(
        kpi=kpi,
        iteration=iteration,
        gamma=_array(gamma),
        t2=_float(t2),
        t3=_float(t3),
        t_lo_s=_float(t_lo_s),
        status=_str(status),
        objective=_float(objective),
        pv=_array(pv),
        **answer,
    )


def _aladin_answer(value: Any) -> dict[str, Any]:
    """LocalUpdate's optional 9th element [gradient, curvature, active_set]: shapes are the coordinator's to
    check (it knows the area's shared entries); here only the types and that the curvature is a triangle."""
    gradient, curvature, digest = _fields(value, 3)
    g, w = _array(gradient), _array(curvature)
    n = len(g)
    if not n or len(w) != n * (n + 1) // 2:
        raise MalformedBody("LocalUpdate ALADIN answer: curvature must hold n (n + 1) / 2 values for n gradients")
    return {"gradient": g, "curvature": w, "active_set": _uint(digest, U64)}


def _uint(value: Any, limit: int) -> int:
    if type(value) is not int or not 0 <= value < limit:
        raise MalformedBody(f"expected an unsigned integer below {limit}, got {value!r}")
    return value


def _float(value: Any) -> float:
    # Accept msgpack integers too: another implementation may pack 0.0 as the integer 0.
    if type(value) is float or type(value) is int:
        return float(value)
    raise MalformedBody(f"expected a number, got {value!r}")


def _str(value: Any) -> str:
    if type(value) is not str:
        raise MalformedBody(f"expected a string, got {value!r}")
    return value


def _bin(value: Any, size: int | None = None) -> bytes:
    if type(value) is not bytes or (size is not None and len(value) != size):
        raise MalformedBody(f"expected bin{'' if size is None else f' of {size} bytes'}")
    return value


def _array(value: Any) -> np.ndarray:
    if type(value) is not bytes or len(value) % 8:
        raise MalformedBody("expected bin of little-endian float64 values")
    return np.frombuffer(value, dtype="<f8").astype(np.float64)


def _chunk(obj: Any, id_limit: int) -> tuple[int, int, int, bytes]:
    """(id, index, count, data) of a ConfigChunk or PeriodChunk body."""
    id_value, index, count, data = _fields(obj, 4)
    index, count = _uint(index, U32), _uint(count, U32)
    if not index < count:
        raise MalformedBody(f"chunk index {index} is not below count {count}")
    if type(data) is not bytes:
        raise MalformedBody("chunk data must be bin")
    return _uint(id_value, id_limit), index, count, data


def _ack(obj: Any, id_limit: int, name: str) -> tuple[int, int, tuple[int, ...], bool]:
    """(id, below, selective, ready) of a ConfigAck or PeriodAck body."""
    id_value, below, selective, ready = _fields(obj, 4)
    if type(selective) is not list or type(ready) is not bool:
        raise MalformedBody(f"{name} must be [uint, uint, array, bool]")
    if len(selective) > MAX_SELECTIVE_ACKS:
        raise MalformedBody(f"{name}.selective lists more than {MAX_SELECTIVE_ACKS} indices")
    below = _uint(below, U32)
    listed = tuple(_uint(i, U32) for i in selective)
    if any(i < below for i in listed) or any(b <= a for a, b in itertools.pairwise(listed)):
        raise MalformedBody(f"{name}.selective must be ascending indices at or above below")
    return _uint(id_value, id_limit), below, listed, ready


def decode_body(msg_type: MsgType, obj: Any, *, iteration: int) -> Message:
    """The message of type ``msg_type`` from the unpacked body ``obj``; MalformedBody if it does not fit."""
    match msg_type:
        case MsgType.HELLO:
            area, nonce, version, fresh, padding = _fields(obj, 5)
            fresh = _bin(fresh)
            if len(fresh) not in (0, FRESH_BYTES):
                raise MalformedBody(f"Hello.fresh must be empty or {FRESH_BYTES} bytes")
            return Hello(area=_uint(area, U16), nonce=_bin(nonce, NONCE_BYTES), agent_version=_str(version),
                         fresh=fresh, padding=_bin(padding))
        case MsgType.CHALLENGE:
            nonce_a, nonce_c, cookie, fresh = _fields(obj, 4)
            return Challenge(nonce_a=_bin(nonce_a, NONCE_BYTES), nonce_c=_bin(nonce_c, NONCE_BYTES),
                             cookie=_bin(cookie, COOKIE_BYTES), fresh=_bin(fresh, FRESH_BYTES))
        case MsgType.HELLO2:
            nonce_a, nonce_c, cookie = _fields(obj, 3)
            return Hello2(nonce_a=_bin(nonce_a, NONCE_BYTES), nonce_c=_bin(nonce_c, NONCE_BYTES),
                          cookie=_bin(cookie, COOKIE_BYTES))
        case MsgType.CONFIG_CHUNK:
            config_id, index, count, data = _chunk(obj, U64)
            return ConfigChunk(config_id=config_id, index=index, count=count, data=data)
        case MsgType.CONFIG_ACK:
            config_id, below, selective, ready = _ack(obj, U64, "ConfigAck")
            return ConfigAck(config_id=config_id, below=below, selective=selective, ready=ready)
        case MsgType.PERIOD_CHUNK:
            period, index, count, data = _chunk(obj, U32)
            return PeriodChunk(period=period, index=index, count=count, data=data)
        case MsgType.PERIOD_ACK:
            period, below, selective, ready = _ack(obj, U32, "PeriodAck")
            return PeriodAck(period=period, below=below, selective=selective, ready=ready)
        case MsgType.MEASURE_REQUEST:
            period, t_start, period_s = _fields(obj, 3)
            return MeasureRequest(period=_uint(period, U32), t_start=_float(t_start), period_s=_float(period_s))
        case MsgType.MEASUREMENT:
            period, data = _fields(obj, 2)
            return Measurement(period=_uint(period, U32), data=_bin(data))
        case MsgType.CLOCK_PROBE:
            (t1,) = _fields(obj, 1)
            return ClockProbe(t1=_float(t1))
        case MsgType.CLOCK_REPLY:
            t1, t2, t3 = _fields(obj, 3)
            return ClockReply(t1=_float(t1), t2=_float(t2), t3=_float(t3))
        case MsgType.BROADCAST:
            return _dec_broadcast(obj, iteration)
        case MsgType.LOCAL_UPDATE:
            return _dec_local_update(obj, iteration)
        case MsgType.FINAL_SETPOINTS:
            converged, rows, period = _fields(obj, 3)
            if type(converged) is not bool or type(rows) is not list:
                raise MalformedBody("FinalSetpoints must be [bool, array, uint]")
            setpoints = []
            for row in rows:
                pv, phase, p_kw, q_kvar = _fields(row, 4)
                setpoints.append((_str(pv), _str(phase), _float(p_kw), _float(q_kvar)))
            return FinalSetpoints(period=_uint(period, U32), converged=converged, setpoints=tuple(setpoints))
        case MsgType.SETPOINTS_ACK:
            if type(obj) is list and len(obj) == 1:  # no drop counters
                return SetpointsAck(count=_uint(obj[0], U32))
            count, pairs = _fields(obj, 2)
            if type(pairs) is not list or not 0 < len(pairs) <= MAX_DROP_REASONS:
                raise MalformedBody(f"SetpointsAck.drops must be an array of 1..{MAX_DROP_REASONS} pairs")
            drops = []
            for pair in pairs:
                reason, n = _fields(pair, 2)
                if not 0 < len(_str(reason)) <= MAX_DROP_REASON_CHARS:
                    raise MalformedBody(f"SetpointsAck.drops: a reason must have 1..{MAX_DROP_REASON_CHARS} characters")
                drops.append((reason, _uint(n, U32)))
            return SetpointsAck(count=_uint(count, U32), drops=tuple(drops))
        case MsgType.SHUTDOWN:
            (reason,) = _fields(obj, 1)
            return Shutdown(reason=_str(reason))
        case MsgType.FRAGMENT:
            inner, index, count, data = _fields(obj, 4)
            return Fragment(msg_type=_uint(inner, 256), index=_uint(index, U16), count=_uint(count, U16),
                            data=_bin(data))
    raise MalformedBody(f"no schema for message type {msg_type!r}")
