"""Wire messages of the fleet: frozen dataclasses with explicit msgpack encode and decode.

Every message is a msgpack map with ``schema`` (schema version), ``stamp`` (simulated time, s),
``seq`` (the publisher's sequence number) and its own fields. numpy arrays travel as
``{"dt": dtype, "sh": shape, "b": bytes}``. :meth:`Message.decode` validates type, shape,
finiteness and range of every field and raises :class:`~fleet.errors.DecodeError`; the
adapters count such rejections and drop the message. The key space and every field with
its unit are listed in ``docs/protocol.md``.
"""

from __future__ import annotations

import dataclasses
import math
import struct
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar
from collections.abc import Callable, Mapping, Sequence

import msgpack
import numpy as np

from fleet.errors import DecodeError

SCHEMA_VERSION = 1
#: Larger payloads are refused before they are parsed.
MAX_PAYLOAD_BYTES = 32 * 1024 * 1024
_BIG = 1e9  # metres, seconds: anything beyond is a corrupt value, not a plan


def _num(lo: float = -_BIG, hi: float = _BIG, default: Any = dataclasses.MISSING) -> Any:
    return field(default=default, metadata={"lo": lo, "hi": hi})


def _arr(dtype: str, shape: tuple[int, ...], allow_inf: bool = False, max_len: int = 1_000_000, default: Any = None) -> Any:
    meta = {"dtype": np.dtype(dtype), "shape": shape, "allow_inf": allow_inf, "max_len": max_len}
    if default is None:
        return field(metadata=meta)
    return field(default_factory=default, metadata=meta)


def _str(max_len: int = 256, default: str = "") -> Any:
    return field(default=default, metadata={"max_len": max_len})


@dataclass(frozen=True, kw_only=True)
class Message:
    """Envelope fields shared by every message."""

    KEY: ClassVar[str] = ""  # key pattern under the namespace, for docs and the registry

    stamp: float = field(metadata={"lo": 0.0, "hi": _BIG})
    seq: int = field(metadata={"lo": 0, "hi": 2**62})

    def encode(self) -> bytes:
        """The msgpack bytes of this message."""
        out: dict[str, Any] = {"schema": SCHEMA_VERSION}
        for name, want in _encoder(type(self)):
            value = getattr(self, name)
            if isinstance(value, np.ndarray):
                dt = value.dtype if want is None else want
                # ascontiguousarray costs ~0.3 us even when it has nothing to do; it also makes
                # 0-d arrays 1-d, so those still go through it.
                arr = value if value.dtype == dt and value.ndim and value.flags.c_contiguous \
                    else np.ascontiguousarray(value, dtype=dt)
                value = {"dt": arr.dtype.str, "sh": list(arr.shape), "b": arr.tobytes()}
            # Tuples need no list(): msgpack packs any tuple as an array, byte for byte as a list.
            out[name] = value
        packed: bytes = msgpack.packb(out, use_bin_type=True)
        return packed

    @classmethod
    def decode(cls, payload: bytes) -> typing.Self:
        """Parse and validate ``payload``; raise DecodeError saying which field is wrong."""
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise DecodeError(f"payload is {type(payload).__name__}, not bytes", field=cls.__name__)
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise DecodeError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}", field=cls.__name__)
        try:
            raw = msgpack.unpackb(payload, raw=False, strict_map_key=False, max_bin_len=MAX_PAYLOAD_BYTES)
        except Exception as exc:  # msgpack raises several unrelated types
            raise DecodeError(f"not msgpack: {type(exc).__name__}", field=cls.__name__) from None
        return cls.from_raw(raw)

    @classmethod
    def decode_fields(cls, payload: bytes, names: Sequence[str]) -> tuple[Any, ...]:
        """The fields ``names`` of the message in ``payload``, for readers of many messages that
        need a few fields of each (the run summary): what :meth:`decode` accepts and rejects,
        with each array field as a flat tuple of Python numbers in row-major order."""
        msg = cls.decode(payload)
        return tuple(_flat(getattr(msg, n)) for n in names)

    @classmethod
    def from_raw(cls, raw: Any) -> typing.Self:
        # type() first: isinstance against the Mapping ABC costs more than the rest of a small message.
        if type(raw) is not dict and not isinstance(raw, Mapping):
            raise DecodeError(f"expected a map, got {type(raw).__name__}", field=cls.__name__)
        version = raw.get("schema")
        if version != SCHEMA_VERSION:
            raise DecodeError(f"schema version {version!r}, expected {SCHEMA_VERSION}", field=f"{cls.__name__}.schema")
        values = {}
        get = raw.get
        for key, name, check, absent in _validators(cls):
            value = get(key, _ABSENT)
            values[key] = absent(name) if value is _ABSENT else check(value, name)
        # The dataclass __init__ would only store the checked values (in field order, as here)
        # and call __post_init__; doing that directly saves 1-3 us of keyword-argument passing.
        # eq, hash and repr read the fields, so the message is the one cls(**values) makes.
        msg = object.__new__(cls)
        msg.__dict__.update(values)
        if _has_post_init(cls):
            msg.__post_init__()  # type: ignore[attr-defined]
        return msg


def _flat(value: Any) -> Any:
    """An array as :meth:`Message.decode_fields` gives it (a flat tuple of Python numbers)."""
    return tuple(value.ravel().tolist()) if isinstance(value, np.ndarray) else value


#: ``raw.get(key, _ABSENT)``: a field the payload does not have (None is a value).
_ABSENT: Any = object()
#: A checker: the checked value of a field (qualified name given for the error), or DecodeError.
_Check = Callable[[Any, str], Any]


def _validators(cls: type) -> tuple[tuple[str, str, _Check, Callable[[str], Any]], ...]:
    """Per field: (key, qualified name, check(value, name), absent(name)), built once per class.

    ``absent`` gives the value of a field the payload lacks: its default, a fresh
    default_factory value, or DecodeError("missing") for a required field.
    """
    cache = cls.__dict__.get("_validators_cache")
    if cache is None:
        hints = _hints(cls)
        cache = tuple((f.name, f"{cls.__name__}.{f.name}", _checker(hints[f.name], f.metadata), _absent(f))
                      for f in dataclasses.fields(cls))
        type.__setattr__(cls, "_validators_cache", cache)
    return cache


def _absent(f: dataclasses.Field) -> Callable[[str], Any]:  # type: ignore[type-arg]
    if f.default is not dataclasses.MISSING:
        default = f.default
        return lambda name: default
    if f.default_factory is not dataclasses.MISSING:
        return lambda name: f.default_factory()  # type: ignore[misc, operator]

    def missing(name: str) -> Any:
        raise DecodeError("missing", field=name)

    return missing


def _has_post_init(cls: type) -> bool:
    cache = cls.__dict__.get("_post_init_cache")
    if cache is None:
        cache = hasattr(cls, "__post_init__")
        type.__setattr__(cls, "_post_init_cache", cache)
    return cache


def _encoder(cls: type) -> tuple[tuple[str, np.dtype | None], ...]:
    """Per field: (name, the dtype an array in it is sent as, None: its own), built once per class."""
    cache = cls.__dict__.get("_encoder_cache")
    if cache is None:
        cache = tuple((f.name, f.metadata.get("dtype")) for f in dataclasses.fields(cls))
        type.__setattr__(cls, "_encoder_cache", cache)
    return cache


def _checker(hint: Any, meta: Mapping[str, Any]) -> _Check:
    """A check specialised to one field, built once.

    Each recognises the common valid value with a few exact-type tests and returns it; any
    other value goes to the general :func:`_check`, which accepts or rejects it as it always
    has (and says why). So a fast path can only ever accept what :func:`_check` accepts.
    """
    if hint is float:
        lo, hi = meta.get("lo", -_BIG), meta.get("hi", _BIG)

        def check_float(value: object, name: str) -> float:
            if type(value) is float and lo <= value <= hi:  # NaN fails the comparison
                return value
            checked: float = _check(float, meta, value, name)
            return checked

        return check_float
    if hint is int:
        lo_i, hi_i = meta.get("lo", -(2**63)), meta.get("hi", 2**63)

        def check_int(value: object, name: str) -> int:
            if type(value) is int and lo_i <= value <= hi_i:  # type(True) is bool, not int
                return value
            checked: int = _check(int, meta, value, name)
            return checked

        return check_int
    if hint is bool:

        def check_bool(value: object, name: str) -> bool:
            if value is True or value is False:
                return value
            checked: bool = _check(bool, meta, value, name)
            return checked

        return check_bool
    if hint is str:
        max_len = meta.get("max_len", 256)

        def check_str(value: object, name: str) -> str:
            if type(value) is str and len(value) <= max_len:
                return value
            checked: str = _check(str, meta, value, name)
            return checked

        return check_str
    if hint is np.ndarray:
        return _array_checker(meta)
    if typing.get_origin(hint) is tuple:
        return _tuple_checker(hint, meta)
    return lambda value, name: _check(hint, meta, value, name)


def _tuple_checker(hint: Any, meta: Mapping[str, Any]) -> _Check:
    """tuple[int, ...] and tuple[str, ...] without a _check call per item (items have no metadata:
    ints in [-2**63, 2**63], strings of at most 256 characters)."""
    (item,) = {a for a in typing.get_args(hint) if a is not Ellipsis}
    max_len = meta.get("max_len", 10_000)
    if item is int:
        def item_ok(v: Any) -> bool:
            return type(v) is int and -(2**63) <= v <= 2**63
    elif item is str:
        def item_ok(v: Any) -> bool:
            return type(v) is str and len(v) <= 256
    else:
        return lambda value, name: _check(hint, meta, value, name)

    def check_tuple(value: object, name: str) -> tuple[Any, ...]:
        if type(value) is list and len(value) <= max_len:
            for v in value:
                if not item_ok(v):
                    break
            else:
                return tuple(value)
        checked: tuple[Any, ...] = _check(hint, meta, value, name)
        return checked

    return check_tuple


#: Float arrays of at most this many items are checked in Python: a numpy reduction costs
#: ~1 us whatever the size, a Python comparison ~35 ns per item (break-even near 30).
_SMALL_ARRAY = 16


def _array_checker(meta: Mapping[str, Any]) -> _Check:
    """The common valid array, ``{"dt": dtype, "sh": [ints], "b": bytes}`` with the field's
    dtype, a matching shape and exactly the bytes it needs, viewed without a copy; anything
    else goes to :func:`_check_array`, which accepts or rejects it as it always has."""
    want: np.dtype = meta["dtype"]
    want_str, itemsize, pattern, max_rows = want.str, want.itemsize, meta["shape"], meta["max_len"]
    allow_inf: bool = meta["allow_inf"]
    floats = want.kind == "f"
    # struct reads the small float arrays in the dtype's byte order ("<f4", n = 3 -> "<3f"),
    # one compiled format per item count.
    char = {4: "f", 8: "d"}.get(itemsize) if floats and want_str[0] in "<>" else None
    unpack_small = tuple(struct.Struct(f"{want_str[0]}{n}{char}").unpack for n in range(_SMALL_ARRAY + 1)) \
        if char else ()

    def check_array(value: Any, name: str) -> np.ndarray:
        if type(value) is dict and len(value) == 3 and value.get("dt") == want_str:
            sh, buf = value.get("sh"), value.get("b")
            if type(sh) is list and len(sh) == len(pattern) and type(buf) is bytes:
                n = 1
                for p, s in zip(pattern, sh):
                    if type(s) is not int or s < 0 or (p >= 0 and p != s):
                        break
                    n *= s
                else:
                    if (not sh or sh[0] <= max_rows) and len(buf) == n * itemsize:
                        # A view of the (immutable) bytes: read-only, like frombuffer(bytes(buf)).
                        arr = np.ndarray(sh, want, buf)
                        if not floats or not n:
                            return arr
                        if n < len(unpack_small):
                            if _small_floats_ok(unpack_small[n](buf), allow_inf):
                                return arr
                        elif _floats_ok(arr, allow_inf):
                            return arr
        return _check_array(meta, value, name)

    return check_array


def _small_floats_ok(values: tuple[float, ...], allow_inf: bool) -> bool:
    """Every value finite and within +-_BIG (or infinite, when allowed); NaN fails every comparison."""
    for v in values:
        if not -_BIG <= v <= _BIG and not (allow_inf and (v == math.inf or v == -math.inf)):
            return False
    return True


def _floats_ok(arr: np.ndarray, allow_inf: bool) -> bool:
    """:func:`_small_floats_ok` with numpy reductions, for larger arrays."""
    mag = np.abs(arr)
    if not allow_inf:
        return float(mag.max()) <= _BIG  # NaN propagates into the max, and inf exceeds the bound
    # One reduction over the non-infinite magnitudes instead of isnan, isfinite, a boolean
    # index and a max: a NaN is not inf, so it is taken and makes the max fail the test.
    return float(mag.max(where=mag != np.inf, initial=0.0)) <= _BIG


def _hints(cls: type) -> dict[str, Any]:
    cache = cls.__dict__.get("_hints_cache")
    if cache is None:
        cache = typing.get_type_hints(cls)
        type.__setattr__(cls, "_hints_cache", cache)
    return cache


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
            # One reduction: NaN propagates into the max, and inf exceeds the bound.
            if not float(np.abs(arr).max()) <= _BIG:
                raise DecodeError("contains NaN or infinity, or a value out of range", field=name)
        else:
            if np.isnan(arr).any():
                raise DecodeError("contains NaN", field=name)
            finite = arr[np.isfinite(arr)]
            if finite.size and np.abs(finite).max() > _BIG:
                raise DecodeError("value out of range", field=name)
    return arr


# --------------------------------------------------------------------------- world


@dataclass(frozen=True, kw_only=True)
class Clock(Message):
    """The world's tick, with every robot's ground-truth state at its start. Sent after the tick's scans.

    ``states`` rows (x, y, theta, v, w) and ``state_info`` rows (robot id, watchdog 0 | 1,
    collisions so far), one row per robot in the world, in the same order: each robot's
    :class:`RobotState` of tick k (:meth:`robot_state`; its ``scan`` flag is the clock's).
    One clock instead of a message per robot per tick (issue 17 item 2).
    ``robots`` are the robots whose tick k-1 the world saw (their statuses of k-1 exist);
    ``tiles`` rows (robot id, tx, ty): the floor tile of each robot's pose of tick k-1, the
    tile its status of k-1 is published under (fleet.tiles; a robot waits only for the
    statuses on the tiles it hears); ``map_version`` is the map version after the merge of
    tick k-1; ``tasks`` pairs (robot id, latest task id) that the scheduler had issued by
    tick k-1 (lockstep inputs).
    """

    KEY: ClassVar[str] = "world/clock"
    tick: int = _num(0, 2**62)
    dt_s: float = _num(1e-4, 10.0)
    lockstep: bool = True
    scan: bool = False
    map_version: int = _num(0, 2**62)
    robots: tuple[int, ...] = ()
    tasks: np.ndarray = _arr("<i8", (-1, 2), default=lambda: np.zeros((0, 2), np.int64))
    tiles: np.ndarray = _arr("<i8", (-1, 3), default=lambda: np.zeros((0, 3), np.int64))
    states: np.ndarray = _arr("<f8", (-1, 5), max_len=100_000, default=lambda: np.zeros((0, 5)))
    state_info: np.ndarray = _arr("<i8", (-1, 3), max_len=100_000, default=lambda: np.zeros((0, 3), np.int64))

    def __post_init__(self) -> None:
        states, info = self.states, self.state_info
        if len(states) != len(info):
            raise DecodeError(f"{len(states)} state rows but {len(info)} state_info rows", field="Clock.state_info")
        if not len(info):
            return
        # Every robot's clock decodes these: one reduction per array, the rest on a few Python
        # numbers (numpy's per-call cost dominates arrays of a few dozen rows).
        lo_id, lo_watchdog, lo_collisions = info.min(axis=0).tolist()
        hi_id, hi_watchdog, _ = info.max(axis=0).tolist()
        if lo_id < 1 or hi_id > 2**31 or len(set(info[:, 0].tolist())) != len(info):
            raise DecodeError("robot ids must be unique and in [1, 2^31]", field="Clock.state_info")
        if lo_watchdog < 0 or hi_watchdog > 1 or lo_collisions < 0:
            raise DecodeError("watchdog must be 0 or 1 and collisions >= 0", field="Clock.state_info")
        # The bounds of RobotState's own fields.
        x, y, theta, v, w = np.abs(states).max(axis=0).tolist()
        if max(x, y) > _BIG or theta > 1e3 or max(v, w) > 100.0:
            raise DecodeError("a state is out of range (|x|, |y| <= 1e9 m, |theta| <= 1e3 rad, |v|, |w| <= 100)",
                              field="Clock.states")

    def robot_state(self, robot_id: int) -> RobotState | None:
        """The state of robot ``robot_id`` at the start of this tick, None if the clock has none."""
        ids = self.state_info[:, 0].tolist()
        return self._state(ids.index(robot_id)) if robot_id in ids else None

    def robot_states(self) -> list[RobotState]:
        """Every robot's state at the start of this tick, in the clock's order."""
        return [self._state(i) for i in range(len(self.state_info))]

    def _state(self, i: int) -> RobotState:
        x, y, theta, v, w = self.states[i].tolist()
        rid, watchdog, collisions = self.state_info[i].tolist()
        return RobotState(stamp=self.stamp, seq=self.seq, robot_id=rid, tick=self.tick, x=x, y=y, theta=theta, v=v,
                          w=w, scan=self.scan, watchdog=bool(watchdog), collisions=collisions)


def state_positions(states: Sequence[float], state_info: Sequence[int]) -> list[tuple[int, float, float]]:
    """(robot id, x, y) of each row, from ``Clock.states`` and ``Clock.state_info`` as
    :meth:`Message.decode_fields` gives them (flat, row-major): for readers of many clocks."""
    return [(state_info[3 * i], states[5 * i], states[5 * i + 1]) for i in range(len(state_info) // 3)]


def state_rows(states: Sequence[RobotState]) -> tuple[np.ndarray, np.ndarray]:
    """The (states, state_info) arrays of :class:`Clock` that carry ``states``."""
    rows = np.array([(s.x, s.y, s.theta, s.v, s.w) for s in states], np.float64).reshape(-1, 5)
    info = np.array([(s.robot_id, int(s.watchdog), s.collisions) for s in states], np.int64).reshape(-1, 3)
    return rows, info


@dataclass(frozen=True, kw_only=True)
class Reports(Message):
    """Lockstep: the robots whose commands of tick ``tick`` said they sent the scheduler a
    report of that tick. Sent before clock ``tick`` + 1, and only when there are some: the
    scheduler decides those ticks only, and the world waits for it then."""

    KEY: ClassVar[str] = "world/reports"
    tick: int = _num(0, 2**62)
    robots: tuple[int, ...] = ()


@dataclass(frozen=True, kw_only=True)
class MapVersion(Message):
    """The reply to a query on ``world/map_version``: the highest map version the world has
    seen in a delta, and the tick it is on. A restarted map server asks for it when it starts,
    to continue past that version at once instead of waiting for the next clock."""

    KEY: ClassVar[str] = "world/map_version"
    tick: int = _num(0, 2**62)
    version: int = _num(0, 2**62)


@dataclass(frozen=True, kw_only=True)
class RobotState(Message):
    """Ground-truth state of one robot at the start of tick ``tick`` (the paper assumes it known).

    On the wire it is a row of the tick's :class:`Clock`; logs recorded before that carry it
    as a message of its own on ``world/robot/N/state`` (read through :data:`LEGACY_KEYS`)."""

    KEY: ClassVar[str] = "world/robot/{id}/state"
    robot_id: int = _num(1, 2**31)
    tick: int = _num(0, 2**62)
    x: float = _num()
    y: float = _num()
    theta: float = _num(-1e3, 1e3)
    v: float = _num(-100.0, 100.0)  # actual linear velocity, m/s
    w: float = _num(-100.0, 100.0)  # actual angular velocity, rad/s
    scan: bool = False  # a Scan of this tick precedes the clock
    watchdog: bool = False  # the onboard watchdog holds the robot stopped
    collisions: int = _num(0, 2**62)  # contacts so far


@dataclass(frozen=True, kw_only=True)
class Scan(Message):
    """One LiDAR scan; bearing of ray l is angle_min + l * angle_increment in the robot frame."""

    KEY: ClassVar[str] = "world/robot/{id}/scan"
    robot_id: int = _num(1, 2**31)
    tick: int = _num(0, 2**62)
    x: float = _num()
    y: float = _num()
    theta: float = _num(-1e3, 1e3)
    angle_min: float = _num(-10.0, 10.0)
    angle_increment: float = _num(1e-6, 10.0)
    range_min: float = _num(0.0, 1e3)
    range_max: float = _num(0.0, 1e3)
    ranges: np.ndarray = _arr("<f4", (-1,), allow_inf=True, max_len=100_000)  # m, inf = no return


@dataclass(frozen=True, kw_only=True)
class Collision(Message):
    """A contact of a robot with anything, as the physics saw it begin."""

    KEY: ClassVar[str] = "world/collision"
    tick: int = _num(0, 2**62)
    kind: str = _str(64)  # robot_robot | robot_obstacle | walker_into_stopped_robot
    robot_id: int = _num(1, 2**31)
    other: str = _str(64)
    x: float = _num()
    y: float = _num()


@dataclass(frozen=True, kw_only=True)
class Obstacles(Message):
    """The ground-truth extra obstacles at a tick, sent at the LiDAR rate and when one appears or
    vanishes (for figures and checks, not for robots)."""

    KEY: ClassVar[str] = "world/obstacles"
    tick: int = _num(0, 2**62)
    kinds: tuple[str, ...] = ()
    xy: np.ndarray = _arr("<f4", (-1, 2), default=lambda: np.zeros((0, 2), np.float32))
    size: np.ndarray = _arr("<f4", (-1, 2), default=lambda: np.zeros((0, 2), np.float32))  # box sides or (r, r)
    present: np.ndarray = _arr("|u1", (-1,), default=lambda: np.zeros(0, np.uint8))


# --------------------------------------------------------------------------- robots


@dataclass(frozen=True, kw_only=True)
class Command(Message):
    """The robot's command (v, w) for tick ``tick``, held over T_s. ``report``: the robot
    sent the scheduler a report of this tick (lockstep waits for the scheduler only then)."""

    KEY: ClassVar[str] = "robot/{id}/cmd"
    robot_id: int = _num(1, 2**31)
    tick: int = _num(0, 2**62)
    v: float = _num(-10.0, 10.0)  # m/s
    w: float = _num(-100.0, 100.0)  # rad/s
    reason: str = _str(128)
    report: bool = False


@dataclass(frozen=True, kw_only=True)
class RayBatch(Message):
    """World-frame rays of one scan (6), neighbour hits already dropped (15).

    ``hit[l]`` is 1 when ray l ends on an obstacle within rho_max; a dropped neighbour hit
    or a no-return ray is 0 with its end where the free part stops. Empty on ticks without
    a scan: it doubles as "this robot is done with tick ``tick``".
    """

    KEY: ClassVar[str] = "robot/{id}/rays"
    robot_id: int = _num(1, 2**31)
    tick: int = _num(0, 2**62)
    origin: np.ndarray = _arr("<f8", (2,), default=lambda: np.zeros(2))
    ends: np.ndarray = _arr("<f4", (-1, 2), max_len=100_000, default=lambda: np.zeros((0, 2), np.float32))
    hit: np.ndarray = _arr("|u1", (-1,), max_len=100_000, default=lambda: np.zeros(0, np.uint8))

    def __post_init__(self) -> None:
        if len(self.ends) != len(self.hit):
            raise DecodeError(f"{len(self.ends)} ends but {len(self.hit)} hit flags", field="RayBatch.hit")


@dataclass(frozen=True, kw_only=True)
class RobotStatus(Message):
    """What a robot tells the other robots at each tick (the scheduler gets :class:`Report`).

    ``holds`` are disks (x, y, radius) in metres that the robot occupies or has reserved
    (traffic rule): the first is the current way-point, the second (if any) the claimed next
    one; ``phase`` is idle | moving | arrived | unreachable | yielding | waiting | blocked | trapped.
    Published under the floor tile (``tx``, ``ty``) of the pose (x, y) (:mod:`fleet.tiles`),
    so that a robot subscribes to the tiles around it only.
    """

    KEY: ClassVar[str] = "robot/{id}/status/{tx}/{ty}"
    robot_id: int = _num(1, 2**31)
    tick: int = _num(0, 2**62)
    x: float = _num()
    y: float = _num()
    theta: float = _num(-1e3, 1e3)
    v: float = _num(-10.0, 10.0)
    w: float = _num(-100.0, 100.0)
    phase: str = _str(32)
    task_id: int = _num(-1, 2**62)
    goal: np.ndarray = _arr("<f8", (2,), default=lambda: np.zeros(2))
    waypoint: np.ndarray = _arr("<f8", (2,), default=lambda: np.zeros(2))
    set_index: int = _num(-1, 2**31)
    map_version: int = _num(0, 2**62)
    holds: np.ndarray = _arr("<f4", (-1, 3), max_len=1000, default=lambda: np.zeros((0, 3), np.float32))
    priority: int = _num(-(2**31), 2**31)
    rejected: int = _num(0, 2**62)  # messages this robot refused so far
    blocked_by: int = _num(-1, 2**31, default=-1)  # the robot that has kept this one from advancing past the deadlock timeout
    yielding_to: int = _num(-1, 2**31, default=-1)  # the robot this one makes way for (deadlock resolution)
    path_tick: int = _num(-1, 2**62, default=-1)  # the tick of the robot/N/path this robot follows (-1: none yet)
    # |p - goal| (m) by the robot's own reckoning when its task ended (phase arrived or
    # unreachable), -1 otherwise. The summary measures the same from the world's RobotState.
    arrival_distance_m: float = _num(-1.0, 1e9, default=-1.0)


@dataclass(frozen=True, kw_only=True)
class Report(RobotStatus):
    """A robot's status for the scheduler: at the robot's first tick, whenever its task id
    or its arrival changes, and at least every second (so a lost task is sent again and an
    idle robot is seen). The scheduler needs nothing in between, and reading every status
    of every robot was most of its work. ``lockstep``: the robot runs on a lockstep clock
    (the scheduler then decides the tick when the world's :class:`Reports` says so).
    ``latest_task_id``: the highest task id the robot has received, in effect or not (a
    lockstep task waits for the clock that names it): a restarted scheduler never issues it
    again, even when the scheduler that issued it died before any clock named it."""

    KEY: ClassVar[str] = "robot/{id}/report"
    lockstep: bool = True
    latest_task_id: int = _num(-1, 2**62, default=-1)


@dataclass(frozen=True, kw_only=True)
class Path(Message):
    """The robot's current global path, way-points at cell centres (m). ``ticks``, when not
    empty, is a space-time plan's timing: the earliest tick at which the robot makes each
    way-point its own (one per point; a wait is a jump); robots of lower
    priority plan against it (docs/traffic.md). Empty: an untimed path."""

    KEY: ClassVar[str] = "robot/{id}/path"
    robot_id: int = _num(1, 2**31)
    tick: int = _num(0, 2**62)
    goal: np.ndarray = _arr("<f8", (2,), default=lambda: np.zeros(2))
    points: np.ndarray = _arr("<f4", (-1, 2), max_len=200_000, default=lambda: np.zeros((0, 2), np.float32))
    ticks: np.ndarray = _arr("<i8", (-1,), max_len=200_000, default=lambda: np.zeros(0, np.int64))

    def __post_init__(self) -> None:
        if len(self.ticks) and len(self.ticks) != len(self.points):
            raise DecodeError(f"{len(self.points)} points but {len(self.ticks)} ticks", field="Path.ticks")


# --------------------------------------------------------------------------- map


@dataclass(frozen=True, kw_only=True)
class MapDelta(Message):
    """One merge of the map server: cells whose state changed, and the state after.

    ``cells`` are flat indices into the (rows, cols) grid; ``values`` the new state byte of
    each (see ``fleet.grid``); ``version`` grows by one per merge; ``hash`` is the content
    hash after the merge on every tenth version (empty in between: a full hash is a pass over
    the whole grid), which replicas check their own against. ``batches``: the (robot id, tick)
    of every ray batch the merge took, in merge order (lockstep: the batches of ``tick``;
    realtime: every batch that came since the last merge, ``tick`` the newest of them).
    """

    KEY: ClassVar[str] = "map/delta"
    version: int = _num(0, 2**62)
    tick: int = _num(0, 2**62)
    cells: np.ndarray = _arr("<i4", (-1,), max_len=10_000_000, default=lambda: np.zeros(0, np.int32))
    values: np.ndarray = _arr("|u1", (-1,), max_len=10_000_000, default=lambda: np.zeros(0, np.uint8))
    hash: str = _str(128)
    rays: int = _num(0, 2**62)  # rays merged
    batches: np.ndarray = _arr("<i8", (-1, 2), max_len=100_000, default=lambda: np.zeros((0, 2), np.int64))

    def __post_init__(self) -> None:
        if len(self.cells) != len(self.values):
            raise DecodeError(f"{len(self.cells)} cells but {len(self.values)} values", field="MapDelta.values")


@dataclass(frozen=True, kw_only=True)
class MapSnapshot(Message):
    """The whole grid state, the reply to a query on ``map/snapshot``."""

    KEY: ClassVar[str] = "map/snapshot"
    version: int = _num(0, 2**62)
    tick: int = _num(0, 2**62)
    hash: str = _str(128)
    blob: bytes = b""  # fleet.grid's snapshot encoding


# --------------------------------------------------------------------------- scheduler


@dataclass(frozen=True, kw_only=True)
class Task(Message):
    """A logistic task: robot ``robot_id`` goes to ``zone`` at ``goal`` (m)."""

    KEY: ClassVar[str] = "scheduler/task/{id}"
    robot_id: int = _num(1, 2**31)
    task_id: int = _num(0, 2**62)
    tick: int = _num(0, 2**62)
    zone: str = _str(64)
    goal: np.ndarray = _arr("<f8", (2,), default=lambda: np.zeros(2))


@dataclass(frozen=True, kw_only=True)
class SchedulerTick(Message):
    """The scheduler is done with tick ``tick``; ``tasks`` pairs (robot id, latest task id)."""

    KEY: ClassVar[str] = "scheduler/tick"
    tick: int = _num(0, 2**62)
    tasks: np.ndarray = _arr("<i8", (-1, 2), default=lambda: np.zeros((0, 2), np.int64))


@dataclass(frozen=True, kw_only=True)
class ReplayClock(Message):
    """A replay's simulated time (``stamp``, s), at a fixed wall rate while it plays (``fleet
    replay --clock HZ``, as ``ros2 bag play --clock``): tools that follow simulated time read
    it instead of the recorded clocks, which pause between ticks."""

    KEY: ClassVar[str] = "replay/clock"
    rate: float = _num(0.0, 1e6)


# --------------------------------------------------------------------------- bookkeeping


@dataclass(frozen=True, kw_only=True)
class ProcessStats(Message):
    """What a process has published and rejected, per key suffix, so far; a robot adds its map lags since its last stats."""

    KEY: ClassVar[str] = "stats/{process}"
    process: str = _str(64)
    published: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    final: bool = False
    #: A robot's map lag since its last stats: for each scan whose rays a map delta merged,
    #: the wall seconds from the scan reaching the robot to that delta reaching it (s).
    map_lag_s: np.ndarray = _arr("<f8", (-1,), max_len=100_000, default=lambda: np.zeros(0, np.float64))
    #: Scans since its last stats whose rays no delta named in time (robot_agent.node.MapLag).
    map_lag_missed: int = _num(0, 2**62, default=0)


ALL_MESSAGES: tuple[type[Message], ...] = (
    Clock, Reports, MapVersion, Scan, Collision, Obstacles, Command, RayBatch, RobotStatus, Report, Path, MapDelta,
    MapSnapshot,
    Task, SchedulerTick, ReplayClock, ProcessStats,
)


#: Keys logs recorded before a message moved to its present key: read as that message
#: (a status was ``robot/N/status`` before it carried its floor tile; a robot's state was a
#: message of its own before it became a row of the clock), never published.
LEGACY_KEYS: dict[str, type[Message]] = {"robot/{id}/status": RobotStatus, RobotState.KEY: RobotState}


def message_type_for_key(suffix: str) -> type[Message] | None:
    """The message class for a key suffix under the namespace (``robot/3/cmd`` -> Command),
    also for the :data:`LEGACY_KEYS` of older logs."""
    parts = suffix.split("/")
    for key, cls in (*((c.KEY, c) for c in ALL_MESSAGES), *LEGACY_KEYS.items()):
        pattern = key.split("/")
        if len(pattern) == len(parts) and all(p.startswith("{") or p == q for p, q in zip(pattern, parts)):
            return cls
    return None


def key_suffix(key: str, namespace: str | None = None) -> str | None:
    """The suffix of a full key (``fleet/robot/3/cmd`` -> ``robot/3/cmd``): without the
    namespace when given, else the first tail that names a message type; None if none does."""
    if namespace and key.startswith(namespace + "/"):
        return key[len(namespace) + 1:]
    parts = key.split("/")
    for i in range(len(parts)):
        rest = "/".join(parts[i:])
        if message_type_for_key(rest) is not None:
            return rest
    return None


def key_of(cls: type[Message], **ids: Any) -> str:
    """The key suffix of ``cls`` with its placeholders filled (``key_of(Command, id=3)``)."""
    return cls.KEY.format(**ids)


# --------------------------------------------------------------------------- the key table
# Every key a process puts, subscribes to, queries or holds a token on is made here: from the
# KEY of its message (key_of) or from the names below. The processes' routing tables, the
# access-control policy (fleet/access/policy.py) and docs/protocol.md come from this table,
# and tests/test_layering.py fails on a key spelled by hand anywhere else.

#: One chunk of a key expression: ``key_of(Command, id=ANY)`` is every robot's commands.
ANY = "*"
#: Any number of chunks: ``under("world")`` is every key of the world.
EVERYTHING = "**"
#: Liveliness tokens live under ``alive/``: ``alive_key(robot_token(3))`` is ``alive/robot/3``.
ALIVE = "alive"
#: The services' names: their liveliness tokens, their stats keys and their identities.
WORLD = "world"
MAP_SERVER = "map_server"
SCHEDULER = "scheduler"
RECORDER = "recorder"
#: A robot answers queries here with msgpack ``{"version": int, "hash": str}``: its replica.
REPLICA_KEY = "robot/{id}/replica"


def robot_token(robot_id: int | str) -> str:
    """The liveliness token name of robot ``robot_id`` (``robot/3``; ``ANY``: every robot)."""
    return f"robot/{robot_id}"


def robot_of_token(token: str) -> int | None:
    """The robot id of a token name ``robot/N``, else None."""
    head, _, tail = token.partition("/")
    return int(tail) if head == "robot" and tail.isdigit() else None


def alive_key(token: str) -> str:
    """The liveliness key of ``token`` under the namespace (``alive/map_server``)."""
    return f"{ALIVE}/{token}"


def stats_key(process: str) -> str:
    """Where process ``process`` (``world``, ``robot3``) publishes its :class:`ProcessStats`."""
    return key_of(ProcessStats, process=process)


def is_stats_key(suffix: str) -> bool:
    """Whether a key suffix is under the :class:`ProcessStats` keys (``stats/...``)."""
    return suffix.startswith(_STATS_HEAD)


_STATS_HEAD = ProcessStats.KEY.split("/", 1)[0] + "/"


def replica_key(robot_id: int | str) -> str:
    """The key robot ``robot_id`` answers replica queries on."""
    return REPLICA_KEY.format(id=robot_id)


def status_key(robot_id: int | str, tile: tuple[int, int] | tuple[str, str]) -> str:
    """The key robot ``robot_id`` publishes its status of a pose in ``tile`` under."""
    return key_of(RobotStatus, id=robot_id, tx=tile[0], ty=tile[1])


def statuses_on(tile: tuple[int, int]) -> str:
    """Every robot's statuses published under ``tile``."""
    return key_of(RobotStatus, id=ANY, tx=tile[0], ty=tile[1])


#: Every robot's statuses, on every tile.
EVERY_STATUS = key_of(RobotStatus, id=ANY, tx=ANY, ty=ANY)


def status_key_parts(key: str) -> tuple[int, tuple[int, int]] | None:
    """(robot id, tile) of a status key suffix (``robot/3/status/-1/2``), else None."""
    pattern, parts = RobotStatus.KEY.split("/"), key.split("/")
    if len(parts) != len(pattern) or any(not p.startswith("{") and p != q for p, q in zip(pattern, parts)):
        return None
    try:
        return (int(parts[pattern.index("{id}")]),
                (int(parts[pattern.index("{tx}")]), int(parts[pattern.index("{ty}")])))
    except ValueError:
        return None


def under(key: str) -> str:
    """Every key below ``key`` (``world/**``)."""
    return f"{key}/{EVERYTHING}"


def key_head(cls: type[Message], **ids: Any) -> str:
    """The key of ``cls`` without its last chunk (``robot/3`` for Command, ``world`` for Clock)."""
    return key_of(cls, **ids).rsplit("/", 1)[0]


#: The role of every robot in the tables below; ``{id}`` in a key stands for its own id.
ROBOT = "robot"
_OWN = "{id}"

#: Per role, the key its process owns: it alone puts below it (and its own stats key).
OWNS: dict[str, str] = {
    WORLD: key_head(Clock),
    MAP_SERVER: key_head(MapDelta),
    SCHEDULER: key_head(SchedulerTick),
    ROBOT: key_head(Command, id=_OWN),
}
#: Per role, the keys its process subscribes to.
SUBSCRIBES: dict[str, tuple[str, ...]] = {
    WORLD: (key_of(Command, id=ANY), key_of(MapDelta), key_of(SchedulerTick)),
    MAP_SERVER: (key_of(RayBatch, id=ANY), key_of(Clock), EVERY_STATUS),
    SCHEDULER: (key_of(Report, id=ANY), key_of(Reports)),
    ROBOT: (key_of(Scan, id=_OWN), key_of(Clock), key_of(MapDelta),
            EVERY_STATUS, key_of(Path, id=ANY), key_of(Task, id=_OWN)),
}
#: Per role, the keys its process answers queries on (a queryable).
SERVES: dict[str, tuple[str, ...]] = {MAP_SERVER: (key_of(MapSnapshot),), WORLD: (key_of(MapVersion),)}
#: Per role, the keys its process sends queries to.
QUERIES: dict[str, tuple[str, ...]] = {ROBOT: (key_of(MapSnapshot),), MAP_SERVER: (key_of(MapVersion),)}


def role_keys(table: Mapping[str, Any], role: str, robot_id: int | str | None = None) -> tuple[str, ...]:
    """The keys of ``role`` in one of the tables above, ``{id}`` filled with ``robot_id``."""
    entry = table.get(role, ())
    keys = (entry,) if isinstance(entry, str) else tuple(entry)
    return tuple(k.replace(_OWN, str(robot_id)) for k in keys)


def protocol_markdown() -> str:
    """The key space and every field of every message, as the tables of ``docs/protocol.md``."""
    lines = []
    for cls in ALL_MESSAGES:
        doc = " ".join((cls.__doc__ or "").split())
        lines += [f"### `{cls.KEY}`: {cls.__name__}", "", doc, "", "| field | type | constraint |", "|---|---|---|"]
        hints = _hints(cls)
        for f in dataclasses.fields(cls):
            hint = hints[f.name]
            meta = f.metadata
            if hint is np.ndarray:
                shape = "(" + ", ".join("n" if s < 0 else str(s) for s in meta["shape"]) + ("," if len(meta["shape"]) == 1 else "") + ")"
                kind = f"array {np.dtype(meta['dtype']).name} {shape}"
                cons = "finite" + (" or +-inf" if meta["allow_inf"] else "")
            else:
                kind = getattr(hint, "__name__", str(hint)).replace("typing.", "")
                if "lo" in meta:
                    cons = f"[{meta['lo']:g}, {meta['hi']:g}]" if isinstance(meta["lo"], float) else f"[{meta['lo']}, {meta['hi']}]"
                elif "max_len" in meta:
                    cons = f"at most {meta['max_len']} characters"
                else:
                    cons = ""
            lines.append(f"| `{f.name}` | {kind} | {cons} |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    print(protocol_markdown())
