"""How the payload wire forms (``area_config``, ``area_qp``, ``period_data``) pack their maps and arrays.

A payload is a msgpack map with a version key; an array travels as msgpack bin of little-endian float64
(``<f8``) or uint32 (``<u4``) values, so that no msgpack extension type is needed (docs/protocol.md
section 9). Decoding errors are one-line ValueErrors naming the field.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

F8 = np.dtype("<f8")
U4 = np.dtype("<u4")


def unpack_versioned_map(payload: bytes, what: str, version_key: str, version: int) -> dict[Any, Any]:
    """The msgpack map of a payload whose ``version_key`` is ``version``; ValueError (one line naming ``what``)
    if it is not msgpack, not a map, or of another version."""
    try:
        body = msgpack.unpackb(payload, raw=False)
    except Exception as exc:
        raise ValueError(f"{what} is not msgpack: {exc}") from None
    if not isinstance(body, dict):
        raise ValueError(f"{what} is not a map")
    if body.get(version_key) != version:
        raise ValueError(f"{what} {version_key} {body.get(version_key)!r} is not {version}")
    return body


def pack_f8(a: np.ndarray) -> bytes:
    """An array as the bin of its ``<f8`` values."""
    return np.ascontiguousarray(a, dtype=F8).tobytes()


def pack_u4(a: np.ndarray) -> bytes:
    """An index array as the bin of its ``<u4`` values."""
    return np.ascontiguousarray(a, dtype=U4).tobytes()


def unpack_array(value: Any, dtype: np.dtype, field: str, length: int | None = None) -> np.ndarray:
    """A bin of ``dtype`` values as float64 (``<f8``) or int64 (``<u4``); ValueError naming ``field`` if it is
    not such a bin, or (``length`` given) holds another number of values."""
    if type(value) is not bytes or len(value) % dtype.itemsize:
        raise ValueError(f"{field} must be bin of {dtype.str} values")
    out = np.frombuffer(value, dtype=dtype).astype(np.float64 if dtype.kind == "f" else np.int64)
    if length is not None and len(out) != length:
        raise ValueError(f"{field} has {len(out)} values, expected {length}")
    return out
