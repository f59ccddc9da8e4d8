"""Bad payloads for every wire message: random, truncated, oversized, wrong-typed, NaN,
infinite, missing fields, wrong schema, broken arrays.

:func:`example` builds a valid message of any class from its field metadata (so it follows
fields added later); :func:`garbage_for` derives bad payloads from it with a seeded RNG.
Whether a payload is bad is decided by the caller with the decoder itself, and the fuzz
tests only send what the decoder refuses (the oracle of "every rejection counted").
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any

import msgpack
import numpy as np

from fleet import messages as m


def example(cls: type[m.Message], rng: np.random.Generator | None = None, **override: Any) -> m.Message:
    """A valid ``cls`` with every field set inside its range (arrays of 3 rows)."""
    rng = rng or np.random.default_rng(0)
    hints = typing.get_type_hints(cls)
    kw: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name in override:
            kw[f.name] = override[f.name]
            continue
        hint, meta = hints[f.name], f.metadata
        if f.name == "state_info":  # Clock: (robot id, watchdog, collisions), ids unique
            kw[f.name] = np.c_[np.arange(1, 4), rng.integers(0, 2, size=3), rng.integers(0, 5, size=3)].astype(np.int64)
        elif hint is np.ndarray:
            shape = tuple(3 if s < 0 else s for s in meta["shape"])
            dt = meta["dtype"]
            kw[f.name] = (rng.integers(0, 3, size=shape) if dt.kind in "iu" else rng.normal(size=shape)).astype(dt)
        elif hint is bool:
            kw[f.name] = bool(rng.integers(0, 2))
        elif hint is int:
            lo, hi = meta.get("lo", 0), meta.get("hi", 100)
            kw[f.name] = int(max(lo, min(hi, 1 + int(rng.integers(0, 5)))))
        elif hint is float:
            lo, hi = meta.get("lo", -1.0), meta.get("hi", 1.0)
            kw[f.name] = float(max(lo, min(hi, lo + (min(hi, lo + 2.0) - lo) * rng.random())))
        elif hint is str:
            kw[f.name] = "ok"
        elif hint is bytes:
            kw[f.name] = b"blob"
        elif typing.get_origin(hint) is dict:
            kw[f.name] = {"robot/1/cmd": 1}
        elif typing.get_origin(hint) is tuple:
            (item,) = {a for a in typing.get_args(hint) if a is not Ellipsis}
            kw[f.name] = ("box",) * 3 if item is str else (1, 2, 3)
        else:
            raise TypeError(f"no example for {cls.__name__}.{f.name}: {hint!r}")
    return cls(**kw)


#: Values that no field of any message accepts where it expects another type or range.
WRONG_VALUES: tuple[Any, ...] = (float("nan"), float("inf"), float("-inf"), 1e300, -1e300, 2**64 - 1, -(2**63), None,
                                 "x" * 300, [[["x"]]], {"dt": "<f8"}, b"\xff" * 8, True)


def _raw(msg: m.Message) -> dict[str, Any]:
    return msgpack.unpackb(msg.encode(), raw=False, strict_map_key=False)


def _pack(raw: Any) -> bytes:
    return msgpack.packb(raw, use_bin_type=True)


def garbage_for(cls: type[m.Message], rng: np.random.Generator, n: int) -> list[tuple[str, bytes]]:
    """``n`` (family, payload) pairs of bad-looking payloads for ``cls`` (some may still decode:
    filter with the decoder)."""
    good = example(cls, rng)
    enc = good.encode()
    raw = _raw(good)
    fields = [k for k in raw if k != "schema"]
    arrays = [k for k, v in raw.items() if isinstance(v, dict) and set(v) == {"dt", "sh", "b"}]
    out: list[tuple[str, bytes]] = []
    families = ["random", "not a map", "truncated", "wrong value", "missing field", "schema", "array", "flipped"]
    for i in range(n):
        fam = families[i % len(families)]
        if fam == "random":
            p = rng.bytes(int(rng.integers(0, 300)))
        elif fam == "not a map":
            p = _pack([[1, 2, 3], "text", 12, None, 1.5][int(rng.integers(0, 5))])
        elif fam == "truncated":
            p = enc[: int(rng.integers(0, len(enc)))]
        elif fam == "wrong value":
            bad = dict(raw)
            bad[fields[int(rng.integers(0, len(fields)))]] = WRONG_VALUES[int(rng.integers(0, len(WRONG_VALUES)))]
            p = _pack(bad)
        elif fam == "missing field":
            bad = dict(raw)
            required = [f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING
                        and f.default_factory is dataclasses.MISSING]  # type: ignore[misc]
            del bad[required[int(rng.integers(0, len(required)))]]
            p = _pack(bad)
        elif fam == "schema":
            bad = dict(raw)
            bad["schema"] = [0, 2, 99, "1", None][int(rng.integers(0, 5))]
            p = _pack(bad)
        elif fam == "array" and arrays:
            bad = dict(raw)
            k = arrays[int(rng.integers(0, len(arrays)))]
            a = dict(bad[k])
            how = int(rng.integers(0, 5))
            if how == 0:
                a["dt"] = "<f2" if a["dt"] != "<f2" else "<i8"
            elif how == 1:
                a["sh"] = [a["sh"][0] + 1, *a["sh"][1:]] if a["sh"] else [7]
            elif how == 2:
                a["b"] = a["b"][:-1]
            elif how == 3:
                a["sh"] = [10**12, *a["sh"][1:]] if a["sh"] else [10**12]
            else:  # NaN in a float array, or a negative shape
                if a["dt"][1] == "f":
                    arr = np.frombuffer(a["b"], dtype=a["dt"]).copy()
                    arr.flat[0] = np.nan
                    a["b"] = arr.tobytes()
                else:
                    a["sh"] = [-1, *a["sh"][1:]]
            bad[k] = a
            p = _pack(bad)
        else:  # flipped bytes in a valid message
            buf = bytearray(enc)
            for _ in range(int(rng.integers(1, 5))):
                buf[int(rng.integers(0, len(buf)))] = int(rng.integers(0, 256))
            p = bytes(buf)
        out.append((fam, p))
    return out


def oversized() -> bytes:
    """One byte more than any decoder accepts."""
    return b"\x00" * (m.MAX_PAYLOAD_BYTES + 1)


def rejected(cls: type[m.Message], payload: bytes) -> bool:
    """Whether ``cls``'s decoder refuses ``payload`` (the oracle the fleet must agree with)."""
    from fleet.errors import DecodeError

    try:
        cls.decode(payload)
    except DecodeError:
        return True
    return False


def broken_fields(msg: m.Message) -> list[str]:
    """Fields of a decoded message that break their declared constraints (should be none)."""
    hints = typing.get_type_hints(type(msg))
    bad = []
    for f in dataclasses.fields(msg):
        v, meta, hint = getattr(msg, f.name), f.metadata, hints[f.name]
        if hint is float and not (math.isfinite(v) and meta.get("lo", -1e9) <= v <= meta.get("hi", 1e9)):
            bad.append(f.name)
        elif hint is int and (isinstance(v, bool) or not meta.get("lo", -(2**63)) <= v <= meta.get("hi", 2**63)):
            bad.append(f.name)
        elif hint is np.ndarray:
            if v.dtype != meta["dtype"] or len(v.shape) != len(meta["shape"]):
                bad.append(f.name)
            elif v.dtype.kind == "f" and (np.isnan(v).any() or (not meta["allow_inf"] and np.isinf(v).any())):
                bad.append(f.name)
        elif hint is str and len(v) > meta.get("max_len", 256):
            bad.append(f.name)
    return bad
