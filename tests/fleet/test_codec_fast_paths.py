"""The per-field fast paths of Message.decode/encode against the straightforward codec of
``codec_reference``: the same payloads are accepted (as equal messages: same field values and
types, same dtypes, shapes and array flags) and the same are rejected (the same DecodeError,
naming the same field). The edge cases are the ones the fast paths decide themselves: values
exactly at a bound, NaN, inf and -0.0 in tiny and in large float arrays, bools and floats
where ints go, shapes with bools or negatives, bytearray buffers, non-dict mappings."""

from __future__ import annotations

import dataclasses
import math
import types
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleet import messages as m
from fleet.errors import DecodeError
from tests.faults.garbage import example
from tests.fleet import codec_reference as ref

BIG = m._BIG
F32_ABOVE_BIG = float(np.nextafter(np.float32(BIG), np.float32(np.inf)))
F64_ABOVE_BIG = math.nextafter(BIG, math.inf)


def _outcome(decode: Any, cls: type[m.Message], payload: Any) -> Any:
    try:
        msg = decode(payload)
    except DecodeError as exc:
        return ("rejected", exc.field, exc.reason)
    out = [type(msg).__name__]
    for name, v in vars(msg).items():  # in the order __init__ stores them
        if isinstance(v, np.ndarray):
            flags = (v.flags.writeable, v.flags.c_contiguous, v.flags.aligned)
            out.append((name, "array", v.dtype.str, v.shape, flags, v.tobytes()))
        else:
            out.append((name, type(v).__name__, repr(v)))
    return out


def assert_same(cls: type[m.Message], payload: Any) -> Any:
    want = _outcome(lambda p: ref.decode(cls, p), cls, payload)
    got = _outcome(cls.decode, cls, payload)
    assert got == want
    return got


def _raw(msg: m.Message) -> dict[str, Any]:
    return msgpack.unpackb(msg.encode(), raw=False, strict_map_key=False)


def _pack(raw: Any) -> bytes:
    return msgpack.packb(raw, use_bin_type=True)


def _array(dt: str, values: list[float], shape: list[int] | None = None) -> dict[str, Any]:
    a = np.array(values, dtype=dt)
    return {"dt": a.dtype.str, "sh": shape if shape is not None else list(a.shape), "b": a.tobytes()}


@pytest.mark.parametrize("cls", m.ALL_MESSAGES, ids=lambda c: c.__name__)
def test_valid_messages_decode_and_encode_as_before(cls: type[m.Message]) -> None:
    for seed in range(5):
        msg = example(cls, np.random.default_rng(seed))
        payload = msg.encode()
        assert payload == ref.encode(msg)
        assert assert_same(cls, payload)[0] == cls.__name__
        back = cls.decode(payload)
        assert repr(back) == repr(msg)
        assert list(vars(back)) == list(vars(msg))


def test_decoded_message_is_a_real_frozen_dataclass() -> None:
    cmd = m.Command(stamp=1.5, seq=3, robot_id=2, tick=4, v=0.5, w=-0.25, reason="go")
    back = m.Command.decode(cmd.encode())
    assert back == cmd and hash(back) == hash(cmd) and repr(back) == repr(cmd)
    assert dataclasses.replace(back, v=0.0) == dataclasses.replace(cmd, v=0.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        back.v = 1.0  # type: ignore[misc]
    # Defaults of fields the payload leaves out, including fresh default_factory values.
    raw = _raw(example(m.RobotStatus))
    del raw["blocked_by"], raw["holds"]
    st_ = m.RobotStatus.decode(_pack(raw))
    assert st_.blocked_by == -1 and st_.holds.shape == (0, 3) and st_.holds.dtype == np.float32
    assert st_.holds is not m.RobotStatus.decode(_pack(raw)).holds
    assert_same(m.RobotStatus, _pack(raw))


def test_post_init_still_rejects() -> None:
    raw = _raw(example(m.RayBatch))
    raw["hit"] = _array("|u1", [1, 0])
    with pytest.raises(DecodeError, match="RayBatch.hit"):
        m.RayBatch.decode(_pack(raw))
    assert_same(m.RayBatch, _pack(raw))
    raw = _raw(example(m.MapDelta))
    raw["values"] = _array("|u1", [1])
    with pytest.raises(DecodeError, match="MapDelta.values"):
        m.MapDelta.decode(_pack(raw))


SCALARS = [0, 1, -1, 2**31, 2**31 + 1, -(2**31), 2**62, 2**62 + 1, 2**63, 2**63 + 1, -(2**63), 2**64 - 1,
           True, False, None, 0.0, -0.0, 0.5, 1.0, BIG, -BIG, F64_ABOVE_BIG, 1e-4, 9.999e-5, 10.0, 1e3, -1e3, 100.0,
           -100.0, 100.00000000000001, math.nan, math.inf, -math.inf, "", "x", "x" * 32, "x" * 33, "x" * 64, "x" * 65,
           "x" * 128, "x" * 129, "x" * 256, "x" * 257, b"", b"x", [], [1], [True], [1.0], [2**63], [2**63 + 1],
           [-(2**63)], ["box"], ["x" * 257], [[1]], {}, {"a": 1}]


@pytest.mark.parametrize("cls", m.ALL_MESSAGES, ids=lambda c: c.__name__)
def test_every_field_with_edge_values(cls: type[m.Message]) -> None:
    raw = _raw(example(cls))
    for key in raw:
        for v in SCALARS:
            bad = dict(raw)
            bad[key] = v
            assert_same(cls, _pack(bad))
        bad = dict(raw)
        del bad[key]
        assert_same(cls, _pack(bad))


FLOAT_EDGES = [0.0, -0.0, 1.0, BIG, -BIG, F32_ABOVE_BIG, -F32_ABOVE_BIG, F64_ABOVE_BIG, 1e30, math.nan, -math.nan,
               math.inf, -math.inf, 5e-324]


@pytest.mark.parametrize("cls", [c for c in m.ALL_MESSAGES if any(h is np.ndarray for h in m._hints(c).values())],
                         ids=lambda c: c.__name__)
@pytest.mark.parametrize("rows", [0, 1, 2, 5, 8, 40])  # below and above the small-array path
def test_float_arrays_with_edge_values(cls: type[m.Message], rows: int) -> None:
    raw = _raw(example(cls))
    for f in dataclasses.fields(cls):
        meta = f.metadata
        if m._hints(cls)[f.name] is not np.ndarray or meta["dtype"].kind != "f":
            continue
        shape = [rows if s < 0 else s for s in meta["shape"]]
        n = math.prod(shape)
        cases = [[math.inf] * n, [-math.inf] * n, [math.inf] + [F32_ABOVE_BIG] * (n - 1)]  # all infinite, or next to
        for edge in FLOAT_EDGES:  # out of range: allowed or not
            for where in {0, n // 2, n - 1} if n else ():
                cases.append([0.25] * n)
                cases[-1][where] = edge
        for values in cases:
            bad = dict(raw)
            bad[f.name] = {"dt": meta["dtype"].str, "sh": shape, "b": np.array(values[:n], meta["dtype"]).tobytes()}
            assert_same(cls, _pack(bad))


def test_small_array_nan_inf_are_rejected() -> None:
    """The small-array path on its own (this fails if it accepts what it must not)."""
    base = _raw(example(m.RobotStatus))
    for bad_value, above in ((math.nan, math.nan), (math.inf, math.inf), (-math.inf, -math.inf),
                             (F64_ABOVE_BIG, F32_ABOVE_BIG), (-F64_ABOVE_BIG, -F32_ABOVE_BIG)):
        raw = dict(base, goal=_array("<f8", [1.0, bad_value]))
        with pytest.raises(DecodeError, match="RobotStatus.goal"):
            m.RobotStatus.decode(_pack(raw))
        raw = dict(base, holds=_array("<f4", [[0.0, 0.0, 0.5], [above, 1.0, 0.5]]))
        with pytest.raises(DecodeError, match="RobotStatus.holds"):
            m.RobotStatus.decode(_pack(raw))
    ok = m.RobotStatus.decode(_pack(dict(base, goal=_array("<f8", [-0.0, BIG]), waypoint=_array("<f8", [-BIG, 0.0]))))
    assert math.copysign(1.0, ok.goal[0]) == -1.0 and ok.goal[1] == BIG and ok.waypoint[0] == -BIG
    assert not ok.goal.flags.writeable
    scan = _raw(example(m.Scan))
    for n in (3, 300):
        ranges = [1.0] * n
        ranges[-1] = math.inf
        assert np.isinf(m.Scan.decode(_pack(dict(scan, ranges=_array("<f4", ranges)))).ranges[-1])
        for bad_value, match in ((math.nan, "NaN"), (F32_ABOVE_BIG, "out of range")):
            ranges[0] = bad_value
            with pytest.raises(DecodeError, match=match):
                m.Scan.decode(_pack(dict(scan, ranges=_array("<f4", ranges))))
            ranges[0] = 1.0


def test_array_headers_and_buffers() -> None:
    raw = _raw(example(m.RobotStatus))
    holds = raw["holds"]
    variants = [
        dict(holds, sh=[True, 3]), dict(holds, sh=[3, True]), dict(holds, sh=[-3, 3]), dict(holds, sh=[3.0, 3]),
        dict(holds, sh=(3, 3)), dict(holds, sh=[3]), dict(holds, sh=[3, 3, 1]), dict(holds, sh=[1001, 3]),
        dict(holds, sh=[3, 2]), dict(holds, dt="<f8"), dict(holds, dt=b"<f4"), dict(holds, b=holds["b"][:-1]),
        dict(holds, b=holds["b"] + b"\x00"), dict(holds, b=list(holds["b"])), dict(holds, b="text"),
        dict(holds, extra=1), {"dt": holds["dt"], "sh": holds["sh"]}, {"dt": holds["dt"], "sh": holds["sh"], "x": 1},
        dict(holds, sh=[0, 3], b=b""), dict(holds, sh=[1000, 3], b=bytes(12000)), [holds["dt"], holds["sh"], holds["b"]],
    ]
    for v in variants:
        assert_same(m.RobotStatus, _pack(dict(raw, holds=v)))
    for v in variants:
        assert_same(m.RobotStatus, _pack(dict(raw, goal=v)))


def test_payload_kinds_and_mappings() -> None:
    msg = example(m.RobotStatus)
    payload = msg.encode()
    for p in (bytearray(payload), memoryview(payload), payload[:-3], b"", b"\xc1", "text", None, 3):
        assert_same(m.RobotStatus, p)
    raw = msgpack.unpackb(payload, raw=False)
    proxy = types.MappingProxyType(raw)
    assert repr(m.RobotStatus.from_raw(proxy)) == repr(ref.from_raw(m.RobotStatus, proxy))
    # bytearray buffers (possible through from_raw) are copied into read-only bytes, as before.
    raw["goal"] = dict(raw["goal"], b=bytearray(raw["goal"]["b"]))
    a, b = m.RobotStatus.from_raw(raw).goal, ref.from_raw(m.RobotStatus, raw).goal
    assert a.tobytes() == b.tobytes() and a.flags.writeable == b.flags.writeable
    for schema in (None, 0, 2, "1", 1.0, True):
        assert_same(m.RobotStatus, _pack(dict(msgpack.unpackb(payload), schema=schema)))


def test_encode_odd_values_as_before() -> None:
    msg = example(m.RobotStatus)
    for changes in ({"goal": np.arange(4.0)[::2]},  # not contiguous
                    {"goal": np.array([1, 2], np.int32)},  # another dtype: sent as the field's
                    {"holds": np.asfortranarray(np.arange(6.0, dtype=np.float32).reshape(2, 3))},
                    {"goal": np.float64(3.0) * np.ones(())}):  # 0-d
        odd = dataclasses.replace(msg, **changes)
        assert odd.encode() == ref.encode(odd)
    clock = dataclasses.replace(example(m.Clock), robots=(1, 2, 3))
    assert clock.encode() == ref.encode(clock)


_leaf = st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(allow_nan=True),
                  st.text(max_size=40), st.binary(max_size=64))
_value = st.recursive(_leaf, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                    st.dictionaries(st.text(max_size=4), kids, max_size=4)),
                      max_leaves=12)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(m.ALL_MESSAGES), st.data())
def test_structured_garbage_same_outcome(cls: type[m.Message], data: st.DataObject) -> None:
    raw = _raw(example(cls))
    for k in data.draw(st.lists(st.sampled_from(sorted(raw)), unique=True, max_size=3)):
        raw[k] = data.draw(_value)
    assert_same(cls, _pack(raw))


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from([c for c in m.ALL_MESSAGES if any(h is np.ndarray for h in m._hints(c).values())]), st.data())
def test_array_garbage_same_outcome(cls: type[m.Message], data: st.DataObject) -> None:
    raw = _raw(example(cls))
    k = data.draw(st.sampled_from([k for k, v in raw.items() if isinstance(v, dict) and "dt" in v]))
    dt = data.draw(st.sampled_from(["<f4", "<f8", "<i4", "<i8", "|u1", ">f8", raw[k]["dt"]]))
    sh = data.draw(st.lists(st.one_of(st.integers(-2, 40), st.booleans()), max_size=3))
    n = math.prod(sh) if all(isinstance(s, int) and s >= 0 for s in sh) else 0
    itemsize = np.dtype(dt).itemsize
    if data.draw(st.booleans()) and n <= 100_000:  # the right size, values of any kind (a few, repeated)
        some = data.draw(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=1, max_size=20))
        body = np.resize(np.array(some, "f8"), n).astype(dt).tobytes() if dt[1] == "f" else bytes(n * itemsize)
    else:
        body = data.draw(st.binary(max_size=64))
    raw[k] = {"dt": dt, "sh": sh, "b": body}
    assert_same(cls, _pack(raw))
