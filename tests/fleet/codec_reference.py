"""The straightforward msgpack codec of :mod:`fleet.messages` as it was before the per-class
fast paths: field by field through generic checkers, then the dataclass ``__init__``.

Kept only as an oracle: the differential tests check that :meth:`Message.decode` accepts
exactly what this accepts (equal messages, same dtypes and flags) and rejects exactly what
this rejects (naming the same field), and ``benchmarks/bench_codec.py`` times it as the
baseline. It reads the field metadata of the real classes, so it follows their fields, and
it checks every field with the general :func:`fleet.messages._check`, which the fast paths
fall back to (its own cases are tested in ``test_messages.py``): so the differential tests
show that each fast path accepts and rejects exactly what the general check does.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any
from collections.abc import Mapping

import msgpack
import numpy as np

from fleet.errors import DecodeError
from fleet.messages import _BIG, MAX_PAYLOAD_BYTES, SCHEMA_VERSION, Message, _check

M = typing.TypeVar("M", bound=Message)


def encode(msg: Message) -> bytes:
    out: dict[str, Any] = {"schema": SCHEMA_VERSION}
    for f in dataclasses.fields(msg):
        value = getattr(msg, f.name)
        if isinstance(value, np.ndarray):
            dt = f.metadata.get("dtype", value.dtype)
            arr = np.ascontiguousarray(value, dtype=dt)
            value = {"dt": arr.dtype.str, "sh": list(arr.shape), "b": arr.tobytes()}
        elif isinstance(value, tuple):
            value = list(value)
        out[f.name] = value
    return msgpack.packb(out, use_bin_type=True)


def decode(cls: type[M], payload: Any) -> M:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise DecodeError(f"payload is {type(payload).__name__}, not bytes", field=cls.__name__)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}", field=cls.__name__)
    try:
        raw = msgpack.unpackb(payload, raw=False, strict_map_key=False, max_bin_len=MAX_PAYLOAD_BYTES)
    except Exception as exc:
        raise DecodeError(f"not msgpack: {type(exc).__name__}", field=cls.__name__) from None
    return from_raw(cls, raw)


def from_raw(cls: type[M], raw: Any) -> M:
    if not isinstance(raw, Mapping):
        raise DecodeError(f"expected a map, got {type(raw).__name__}", field=cls.__name__)
    version = raw.get("schema")
    if version != SCHEMA_VERSION:
        raise DecodeError(f"schema version {version!r}, expected {SCHEMA_VERSION}", field=f"{cls.__name__}.schema")
    kwargs = {}
    for key, name, required, check in _validators(cls):
        if key not in raw:
            if required:
                raise DecodeError("missing", field=name)
            continue
        kwargs[key] = check(raw[key], name)
    return cls(**kwargs)


_CACHE: dict[type, list[tuple[str, str, bool, Any]]] = {}


def _validators(cls: type) -> list[tuple[str, str, bool, Any]]:
    """Per field: (key, qualified name, required, check(value, name)), built once per class."""
    cache = _CACHE.get(cls)
    if cache is None:
        hints = typing.get_type_hints(cls)
        cache = []
        for f in dataclasses.fields(cls):
            required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
            cache.append((f.name, f"{cls.__name__}.{f.name}", required, _checker(hints[f.name], f.metadata)))
        _CACHE[cls] = cache
    return cache


def _checker(hint: Any, meta: Mapping[str, Any]) -> Any:
    if hint is float:
        lo, hi = meta.get("lo", -_BIG), meta.get("hi", _BIG)

        def check_float(value: Any, name: str) -> float:
            if type(value) is float and lo <= value <= hi:
                return value
            return _check(float, meta, value, name)

        return check_float
    if hint is int:
        lo_i, hi_i = meta.get("lo", -(2**63)), meta.get("hi", 2**63)

        def check_int(value: Any, name: str) -> int:
            if type(value) is int and lo_i <= value <= hi_i:
                return value
            return _check(int, meta, value, name)

        return check_int
    return lambda value, name: _check(hint, meta, value, name)
