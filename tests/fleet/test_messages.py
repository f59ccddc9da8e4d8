"""Round trips and rejections of every wire message."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet import messages as m
from fleet.errors import DecodeError


def _example(cls: type[m.Message]) -> m.Message:
    """A message of ``cls`` with every field set to a non-default value."""
    rng = np.random.default_rng(7)
    kw: dict = {"stamp": 12.5, "seq": 42}
    hints = m._hints(cls)
    n = 5
    for f in dataclasses.fields(cls):
        if f.name in kw:
            continue
        hint = hints[f.name]
        if f.name == "state_info":  # Clock: one row (robot id, watchdog, collisions) per robot, ids unique
            kw[f.name] = np.c_[np.arange(1, n + 1), np.arange(n) % 2, np.arange(n) * 7].astype(np.int64)
        elif hint is np.ndarray:
            shape = tuple(n if s < 0 else s for s in f.metadata["shape"])
            dt = f.metadata["dtype"]
            kw[f.name] = (rng.integers(0, 3, size=shape) if dt.kind in "iu" else rng.normal(size=shape)).astype(dt)
        elif hint is int:
            kw[f.name] = 3
        elif hint is float:
            kw[f.name] = 0.25
        elif hint is bool:
            kw[f.name] = True
        elif hint is str:
            kw[f.name] = "abc"
        elif hint is bytes:
            kw[f.name] = b"\x00\x01payload"
        elif f.name == "published":
            kw[f.name] = {"robot/1/cmd": 10}
        elif f.name == "rejected":
            kw[f.name] = {"robot/1/cmd": 1}
        elif f.name == "kinds":
            kw[f.name] = tuple("box" for _ in range(n))
        else:
            kw[f.name] = (1, 2, 3)
    return cls(**kw)


#: Every message on the wire, and those only older logs carry (read through LEGACY_KEYS).
EVERY_MESSAGE = (*m.ALL_MESSAGES, *(c for c in m.LEGACY_KEYS.values() if c not in m.ALL_MESSAGES))


@pytest.mark.parametrize("cls", EVERY_MESSAGE, ids=lambda c: c.__name__)
def test_round_trip(cls: type[m.Message]) -> None:
    msg = _example(cls)
    back = cls.decode(msg.encode())
    for f in dataclasses.fields(cls):
        a, b = getattr(msg, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), f.name
        else:
            assert a == b, f.name


@pytest.mark.parametrize("cls", EVERY_MESSAGE, ids=lambda c: c.__name__)
def test_each_field_is_validated(cls: type[m.Message]) -> None:
    """Replacing any field by a wrong-typed value is rejected, naming that field."""
    raw = msgpack.unpackb(_example(cls).encode(), raw=False, strict_map_key=False)
    for key in raw:
        if key == "schema":
            continue
        bad = dict(raw)
        bad[key] = [[["x"]]]
        with pytest.raises(DecodeError) as err:
            cls.decode(msgpack.packb(bad, use_bin_type=True))
        assert key in str(err.value)


def test_the_clock_carries_each_robots_state_as_a_row() -> None:
    states = [m.RobotState(stamp=1.5, seq=9, robot_id=rid, tick=15, x=0.5 * rid, y=-1.0, theta=0.1 * rid, v=0.2,
                           w=-0.3, scan=True, watchdog=rid == 2, collisions=rid - 1) for rid in (3, 2, 7)]
    rows, info = m.state_rows(states)
    clock = m.Clock.decode(m.Clock(stamp=1.5, seq=9, tick=15, dt_s=0.1, scan=True, map_version=0, states=rows,
                                   state_info=info).encode())
    assert clock.robot_states() == states  # every field, in the clock's order
    assert clock.robot_state(2) == states[1] and clock.robot_state(4) is None
    flat = m.Clock.decode_fields(clock.encode(), ["states", "state_info"])  # what readers of many clocks use
    assert m.state_positions(*flat) == [(s.robot_id, s.x, s.y) for s in states]
    assert m.Clock(stamp=0.0, seq=0, tick=0, dt_s=0.1, map_version=0).robot_states() == []


@pytest.mark.parametrize("rows, info, field", [
    (np.zeros((2, 5)), np.array([[1, 0, 0]]), "Clock.state_info"),  # a state without its id
    (np.zeros((2, 5)), np.array([[1, 0, 0], [1, 0, 0]]), "Clock.state_info"),  # one robot twice
    (np.zeros((1, 5)), np.array([[0, 0, 0]]), "Clock.state_info"),  # no robot 0
    (np.zeros((1, 5)), np.array([[1, 2, 0]]), "Clock.state_info"),  # watchdog is 0 or 1
    (np.zeros((1, 5)), np.array([[1, 0, -1]]), "Clock.state_info"),  # collisions >= 0
    (np.array([[0.0, 0.0, 0.0, 101.0, 0.0]]), np.array([[1, 0, 0]]), "Clock.states"),  # |v| <= 100
    (np.array([[0.0, 0.0, 2e3, 0.0, 0.0]]), np.array([[1, 0, 0]]), "Clock.states"),  # |theta| <= 1e3
    (np.array([[np.nan, 0.0, 0.0, 0.0, 0.0]]), np.array([[1, 0, 0]]), "states"),  # finite
])
def test_a_clock_with_a_bad_state_row_is_refused(rows: np.ndarray, info: np.ndarray, field: str) -> None:
    raw = msgpack.unpackb(m.Clock(stamp=0.0, seq=0, tick=0, dt_s=0.1, map_version=0).encode(), raw=False)
    raw["states"] = {"dt": "<f8", "sh": list(rows.shape), "b": rows.astype("<f8").tobytes()}
    raw["state_info"] = {"dt": "<i8", "sh": list(info.shape), "b": info.astype("<i8").tobytes()}
    with pytest.raises(DecodeError) as err:
        m.Clock.decode(msgpack.packb(raw, use_bin_type=True))
    assert field in str(err.value)


def test_rejects_nan_inf_shape_and_version() -> None:
    ok = m.Command(stamp=0.0, seq=0, robot_id=1, tick=0, v=0.1, w=0.0)
    for v in (float("nan"), float("inf"), 1e12):
        with pytest.raises(DecodeError, match="Command.v"):
            m.Command.decode(dataclasses.replace(ok, v=v).encode())
    raw = msgpack.unpackb(ok.encode())
    raw["schema"] = 99
    with pytest.raises(DecodeError, match="schema"):
        m.Command.decode(msgpack.packb(raw))
    scan = _example(m.Scan)
    inf_ok = dataclasses.replace(scan, ranges=np.array([1.0, np.inf], np.float32))
    assert np.isinf(m.Scan.decode(inf_ok.encode()).ranges[1])
    with pytest.raises(DecodeError, match="NaN"):
        m.Scan.decode(dataclasses.replace(scan, ranges=np.array([np.nan], np.float32)).encode())
    rays = _example(m.RayBatch)
    raw = msgpack.unpackb(rays.encode())
    raw["ends"]["sh"] = [5, 3]
    with pytest.raises(DecodeError, match="RayBatch.ends"):
        m.RayBatch.decode(msgpack.packb(raw))
    raw = msgpack.unpackb(rays.encode())
    raw["hit"] = {"dt": "|u1", "sh": [4], "b": b"\x00" * 4}
    with pytest.raises(DecodeError, match="hit"):
        m.RayBatch.decode(msgpack.packb(raw))


def test_keys_map_to_types() -> None:
    assert m.message_type_for_key("robot/7/cmd") is m.Command
    assert m.message_type_for_key("world/robot/7/scan") is m.Scan
    assert m.message_type_for_key("map/delta") is m.MapDelta
    assert m.message_type_for_key("no/such/key") is None
    assert m.key_of(m.Task, id=4) == "scheduler/task/4"
    # A status is published under its floor tile; logs from before that are still read.
    assert m.status_key(3, (-1, 2)) == "robot/3/status/-1/2"
    assert m.message_type_for_key("robot/3/status/-1/2") is m.RobotStatus
    assert m.message_type_for_key("robot/3/status") is m.RobotStatus
    assert m.status_key_parts("robot/3/status/-1/2") == (3, (-1, 2))
    for bad in ("robot/3/status", "robot/x/status/0/0", "robot/3/status/a/0", "robot/3/path/0/0"):
        assert m.status_key_parts(bad) is None, bad
    assert m.statuses_on((4, -5)) == "robot/*/status/4/-5" and m.EVERY_STATUS == "robot/*/status/*/*"


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300), st.sampled_from(m.ALL_MESSAGES))
def test_random_bytes_never_crash(payload: bytes, cls: type[m.Message]) -> None:
    try:
        cls.decode(payload)
    except DecodeError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(m.ALL_MESSAGES), st.data())
def test_truncated_and_mutated_never_crash(cls: type[m.Message], data: st.DataObject) -> None:
    good = _example(cls).encode()
    cut = data.draw(st.integers(0, len(good)))
    flips = data.draw(st.lists(st.tuples(st.integers(0, len(good) - 1), st.integers(0, 255)), max_size=4))
    buf = bytearray(good[:cut] if data.draw(st.booleans()) else good)
    for i, b in flips:
        if i < len(buf):
            buf[i] = b
    try:
        cls.decode(bytes(buf))
    except DecodeError:
        pass


def _decoded_fields(cls: type[m.Message], payload: bytes, names: list[str]) -> object:
    """What decode gives for ``names`` (arrays flattened as decode_fields gives them), or "rejected"."""
    try:
        msg = cls.decode(payload)
    except DecodeError:
        return "rejected"
    return tuple(tuple(v.ravel().tolist()) if isinstance(v, np.ndarray) else v for v in (getattr(msg, n) for n in names))


def _light_fields(cls: type[m.Message], payload: bytes, names: list[str]) -> object:
    try:
        return cls.decode_fields(payload, names)
    except DecodeError:
        return "rejected"


@pytest.mark.parametrize("cls", m.ALL_MESSAGES, ids=lambda c: c.__name__)
def test_decode_fields_agrees_with_decode_on_good_and_bad_payloads(cls: type[m.Message]) -> None:
    """decode_fields accepts and rejects what decode does, with the same values (repr: 1 vs 1.0, NaN)."""
    from tests.faults.garbage import example, garbage_for

    rng = np.random.default_rng(11)
    names = [f.name for f in dataclasses.fields(cls)]
    cases = [("good", example(cls, rng).encode()) for _ in range(20)] + garbage_for(cls, rng, 800)
    outcomes = set()
    for family, payload in cases:
        want = _decoded_fields(cls, payload, names)
        assert repr(_light_fields(cls, payload, names)) == repr(want), family
        outcomes.add(want == "rejected")
    assert outcomes == {True, False}  # both kinds were exercised


def test_decode_fields_array_edge_values() -> None:
    """The numpy-free array check decides like numpy's at the bounds (float32 and float64)."""
    base = msgpack.unpackb(_example(m.RobotStatus).encode(), raw=False)
    f4 = np.float32
    for field, dtype, values in (
        ("goal", "<f8", [1e9, -1e9, np.nextafter(1e9, 2e9), np.inf, -np.inf, np.nan, -0.0, 5e-324]),
        ("holds", "<f4", [f4(1e9), np.nextafter(f4(1e9), f4(2e9)), f4(np.inf), f4(np.nan), f4(-3.5)]),
    ):
        for v in values:
            arr = np.zeros((1, 3) if field == "holds" else 2, dtype=dtype)
            arr.flat[0] = v
            raw = dict(base, **{field: {"dt": dtype, "sh": list(arr.shape), "b": arr.tobytes()}})
            payload = msgpack.packb(raw, use_bin_type=True)
            want = _decoded_fields(m.RobotStatus, payload, [field, "x"])
            assert repr(_light_fields(m.RobotStatus, payload, [field, "x"])) == repr(want), (field, v)
    # Scan.ranges allows infinity but not NaN or finite values beyond the bound
    scan = msgpack.unpackb(_example(m.Scan).encode(), raw=False)
    for v, ok in ((np.inf, True), (-np.inf, True), (np.nan, False), (2e9, False), (3.0, True)):
        arr = np.array([1.0, v], dtype="<f4")
        raw = dict(scan, ranges={"dt": "<f4", "sh": [2], "b": arr.tobytes()})
        payload = msgpack.packb(raw, use_bin_type=True)
        assert (_light_fields(m.Scan, payload, ["ranges"]) != "rejected") is ok
        assert repr(_light_fields(m.Scan, payload, ["ranges"])) == repr(_decoded_fields(m.Scan, payload, ["ranges"]))


def test_decode_fields_gives_defaults_and_runs_cross_field_checks() -> None:
    raw = msgpack.unpackb(_example(m.Clock).encode(), raw=False)
    del raw["lockstep"], raw["tasks"]
    assert m.Clock.decode_fields(msgpack.packb(raw), ["lockstep", "tasks", "tick"]) == (True, (), 3)
    # RayBatch checks that ends and hit agree in __post_init__: decode_fields must too
    ray = msgpack.unpackb(_example(m.RayBatch).encode(), raw=False)
    ray["hit"] = {"dt": "|u1", "sh": [1], "b": b"\x01"}
    with pytest.raises(DecodeError):
        m.RayBatch.decode_fields(msgpack.packb(ray), ["tick"])


def test_path_ticks_round_trip_and_an_untimed_path_stays_untimed() -> None:
    pts = np.array([[0.0, 0.0], [0.05, 0.0], [0.1, 0.0]], np.float32)
    timed = m.Path(stamp=1.0, seq=1, robot_id=2, tick=7, points=pts, ticks=np.array([7, 9, 30]))
    back = m.Path.decode(timed.encode())
    assert back.ticks.dtype == np.int64 and back.ticks.tolist() == [7, 9, 30]
    # A sender that does not know the field: an untimed path.
    raw = msgpack.unpackb(timed.encode(), raw=False, strict_map_key=False)
    del raw["ticks"]
    assert m.Path.decode(msgpack.packb(raw, use_bin_type=True)).ticks.size == 0
    with pytest.raises(DecodeError, match="ticks"):
        m.Path(stamp=1.0, seq=1, robot_id=2, tick=7, points=pts, ticks=np.array([7, 9]))


def test_the_key_table() -> None:
    assert m.key_of(m.Command, id=3) == "robot/3/cmd" and m.key_of(m.Command, id=m.ANY) == "robot/*/cmd"
    assert m.alive_key(m.robot_token(3)) == "alive/robot/3" and m.robot_of_token("robot/3") == 3
    assert m.robot_of_token("map_server") is None and m.robot_of_token("robot/x") is None
    assert m.stats_key("robot3") == "stats/robot3" and m.is_stats_key("stats/world")
    assert not m.is_stats_key("world/clock")
    assert m.key_head(m.Command, id=3) == "robot/3" and m.under("world") == "world/**"
    assert m.role_keys(m.SUBSCRIBES, m.ROBOT, 4)[0] == "world/robot/4/scan"
    assert m.role_keys(m.OWNS, m.ROBOT, 4) == ("robot/4",)
    # No message's key lies below the keys of two roles (the ACL would let both put it).
    for cls in m.ALL_MESSAGES:
        owners = [role for role, head in m.OWNS.items() if cls.KEY.startswith(head + "/")]
        assert len(owners) <= 1, cls
    assert all(any(cls.KEY.startswith(head + "/") for head in m.OWNS.values())
               for cls in (m.Clock, m.Command, m.MapDelta, m.Task))
