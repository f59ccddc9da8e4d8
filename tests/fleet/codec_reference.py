"""The straightforward msgpack codec of :mod:`fleet.messages` as it was before the per-class
fast paths: field by field through generic checkers, then the dataclass ``__init__``.

Kept only as an oracle: the differential tests check that :meth:`Message.decode` accepts
exactly what this accepts (equal messages, same dtypes and flags) and rejects exactly what
this rejects (naming the same field), and ``benchmarks/bench_codec.py`` times it as the
baseline. It reads the field metadata of the real classes, so it follows their fields.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any, Mapping

import msgpack
import numpy as np

from fleet.errors import DecodeError
from fleet.messages import _BIG, MAX_PAYLOAD_BYTES, SCHEMA_VERSION, Message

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


def _check(hint: Any, meta: Mapping[str, Any], value: Any, name: str) -> Any:
    if hint is np.ndarray:
        return _check_array(meta, value, name)
    if hint is bool:
        if not isinstance(value, bool):
            raise DecodeError(f"expected bool, got {type(value).__name__}", field=name)
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise DecodeError(f"expected int, got {type(value).__name__}", field=name)
        if not meta.get("lo", -(2**63)) <= value <= meta.get("hi", 2**63):
            raise DecodeError(f"{value} out of range [{meta.get('lo')}, {meta.get('hi')}]", field=name)
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise DecodeError(f"expected float, got {type(value).__name__}", field=name)
        value = float(value)
        if not math.isfinite(value):
            raise DecodeError(f"{value} is not finite", field=name)
        if not meta.get("lo", -_BIG) <= value <= meta.get("hi", _BIG):
            raise DecodeError(f"{value} out of range [{meta.get('lo')}, {meta.get('hi')}]", field=name)
        return value
    if hint is str:
        if not isinstance(value, str):
            raise DecodeError(f"expected str, got {type(value).__name__}", field=name)
        if len(value) > meta.get("max_len", 256):
            raise DecodeError(f"string of {len(value)} characters is too long", field=name)
        return value
    if hint is bytes:
        if not isinstance(value, (bytes, bytearray)):
            raise DecodeError(f"expected bytes, got {type(value).__name__}", field=name)
        return bytes(value)
    origin = typing.get_origin(hint)
    if origin is tuple:
        (item,) = {a for a in typing.get_args(hint) if a is not Ellipsis}
        if not isinstance(value, (list, tuple)) or len(value) > meta.get("max_len", 10_000):
            raise DecodeError("expected a list", field=name)
        return tuple(_check(item, {}, v, f"{name}[{i}]") for i, v in enumerate(value))
    if origin is dict:
        key_t, val_t = typing.get_args(hint)
        if not isinstance(value, Mapping) or len(value) > 10_000:
            raise DecodeError("expected a map", field=name)
        return {_check(key_t, {}, k, f"{name} key"): _check(val_t, {"lo": 0, "hi": 2**62}, v, f"{name}[{k}]")
                for k, v in value.items()}
    raise DecodeError(f"unsupported field type {hint!r}", field=name)


def _check_array(meta: Mapping[str, Any], value: Any, name: str) -> np.ndarray:
    if not isinstance(value, dict) or len(value) != 3 or "dt" not in value or "sh" not in value or "b" not in value:
        raise DecodeError("expected an array {dt, sh, b}", field=name)
    want: np.dtype = meta["dtype"]
    dt, sh, buf = value["dt"], value["sh"], value["b"]
    if dt != want.str:
        raise DecodeError(f"dtype {dt!r}, expected {want.str!r}", field=name)
    if not isinstance(sh, list) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in sh):
        raise DecodeError(f"bad shape {sh!r}", field=name)
    pattern: tuple[int, ...] = meta["shape"]
    if len(sh) != len(pattern) or any(p >= 0 and p != s for p, s in zip(pattern, sh)):
        raise DecodeError(f"shape {tuple(sh)}, expected {pattern} (-1: any)", field=name)
    if sh and sh[0] > meta["max_len"]:
        raise DecodeError(f"{sh[0]} rows exceed {meta['max_len']}", field=name)
    if not isinstance(buf, (bytes, bytearray)) or len(buf) != want.itemsize * math.prod(sh):
        raise DecodeError(f"{len(buf) if isinstance(buf, (bytes, bytearray)) else '?'} bytes do not fill shape {sh}",
                          field=name)
    arr = np.frombuffer(bytes(buf), dtype=want).reshape(sh)
    if arr.dtype.kind == "f" and arr.size:
        if not meta["allow_inf"]:
            if not float(np.abs(arr).max()) <= _BIG:
                raise DecodeError("contains NaN or infinity, or a value out of range", field=name)
        else:
            if np.isnan(arr).any():
                raise DecodeError("contains NaN", field=name)
            finite = arr[np.isfinite(arr)]
            if finite.size and np.abs(finite).max() > _BIG:
                raise DecodeError("value out of range", field=name)
    return arr
