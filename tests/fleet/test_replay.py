"""Tests of the replay core with a fake clock."""

from __future__ import annotations

import math
from pathlib import Path

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.logs.reader import LogMessage, iter_messages
from fleet.logs.record import McapRecorder, fleet_metadata
from fleet.logs.replay import MonotonicClock, replay, replay_log, rewrite_namespace


class FakeClock:
    """Time only moves when someone sleeps (or ``put`` costs something)."""

    def __init__(self, start_s: float = 1000.0, overshoot_s: float = 0.0) -> None:
        self.t = start_s
        self.overshoot_s = overshoot_s
        self.sleeps: list[float] = []

    def now_s(self) -> float:
        return self.t

    def sleep_s(self, dt_s: float) -> None:
        assert dt_s >= 0, "replay asked to sleep a negative time"
        self.sleeps.append(dt_s)
        self.t += dt_s + self.overshoot_s


def _msgs(log_times_s: list[float], key: str = "fleet/robot/1/rays") -> list[LogMessage]:
    return [LogMessage(key, round(t * 1e9), i, bytes([i % 256])) for i, t in enumerate(log_times_s)]


def _run(msgs: list[LogMessage], clock: FakeClock, put_cost_s: float = 0.0, **kw: object):
    puts: list[tuple[float, str, bytes]] = []

    def put(key: str, payload: bytes) -> None:
        puts.append((clock.now_s(), key, payload))
        clock.t += put_cost_s

    kw.setdefault("timing", "recorded")  # these tests check the log_time schedule
    stats = replay(msgs, put, clock, **kw)  # type: ignore[arg-type]
    return puts, stats


@pytest.mark.parametrize("speed", [1.0, 2.0, 0.5])
def test_real_time_schedule_is_scaled_by_speed(speed: float) -> None:
    log_s = [50.0, 50.1, 50.1, 50.35, 51.0, 53.0]
    clock = FakeClock()
    puts, stats = _run(_msgs(log_s), clock, speed=speed)
    assert [p for _, _, p in puts] == [m.payload for m in _msgs(log_s)]  # all, in order
    for (t, _, _), lt in zip(puts, log_s, strict=True):
        assert t == pytest.approx(1000.0 + (lt - 50.0) / speed, abs=1e-9)
    assert stats.messages == len(log_s)
    assert stats.log_span_s == pytest.approx(3.0)
    assert stats.wall_s == pytest.approx(3.0 / speed)
    assert stats.max_lag_s == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("speed", [0.0, -1.0, math.inf])
def test_as_fast_as_possible(speed: float) -> None:
    clock = FakeClock()
    puts, stats = _run(_msgs([0.0, 5.0, 10.0]), clock, speed=speed)
    assert clock.sleeps == [] and len(puts) == 3
    assert all(t == 1000.0 for t, _, _ in puts)
    assert stats.log_span_s == pytest.approx(10.0) and stats.wall_s == 0.0


def test_nan_speed_is_rejected() -> None:
    with pytest.raises(ValueError):
        replay([], lambda k, p: None, FakeClock(), speed=math.nan)


def test_slow_put_and_overshooting_sleep_do_not_accumulate_drift() -> None:
    log_s = [i * 0.1 for i in range(50)]
    clock = FakeClock(overshoot_s=0.01)
    puts, stats = _run(_msgs(log_s), clock, put_cost_s=0.03)
    for (t, _, _), lt in zip(puts, log_s, strict=True):
        due = 1000.0 + lt
        # never early, and late by at most one overshoot + one put, not by their sum over the run
        assert due - 1e-9 <= t <= due + 0.01 + 0.03 + 1e-9
    assert stats.max_lag_s <= 0.04 + 1e-9


def test_late_messages_go_out_at_once_and_lag_is_measured() -> None:
    clock = FakeClock()
    puts, stats = _run(_msgs([0.0, 0.1, 0.2, 5.0]), clock, put_cost_s=1.0)
    times = [t for t, _, _ in puts]
    assert times == pytest.approx([1000.0, 1001.0, 1002.0, 1005.0])
    assert stats.max_lag_s == pytest.approx(1.8)


def test_namespace_rewrite() -> None:
    msgs = _msgs([0, 0], key="fleet/robot/1/rays") + _msgs([0], key="elsewhere/x")
    puts, stats = _run(msgs, FakeClock(), namespace_map=rewrite_namespace("other", old="fleet"))
    assert [k for _, k, _ in puts] == ["other/robot/1/rays", "other/robot/1/rays", "elsewhere/x"]
    assert stats.per_key == {"other/robot/1/rays": 2, "elsewhere/x": 1}
    first = rewrite_namespace("/other/")
    assert first("fleet/robot/1/rays") == "other/robot/1/rays" and first("fleet") == "other"
    with pytest.raises(ValueError):
        rewrite_namespace("/")


def test_progress_and_stop() -> None:
    seen: list[int] = []
    clock = FakeClock()
    log_s = [float(i) for i in range(10)]
    puts, stats = _run(
        _msgs(log_s),
        clock,
        progress=lambda n, m: seen.append(n),
        stop=lambda: clock.t >= 1003.5,
        max_sleep_s=0.25,
    )
    # Messages due at 0..3 s went out; the wait for the one due at 4 s saw the stop.
    assert len(puts) == 4 and seen == [1, 2, 3, 4] and stats.stopped
    assert max(clock.sleeps) <= 0.25
    assert clock.t < 1004.0


def test_empty_input() -> None:
    puts, stats = _run([], FakeClock())
    assert puts == [] and stats.messages == 0 and stats.wall_s == 0.0


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(0, 100, allow_nan=False), min_size=1, max_size=30),
    st.floats(0.1, 10.0),
    st.floats(0.0, 0.05),
)
def test_schedule_property(log_s: list[float], speed: float, overshoot: float) -> None:
    """Unsorted log times too: a message is never early, and late only by one overshoot
    unless an earlier message's due time was later."""
    clock = FakeClock(overshoot_s=overshoot)
    puts, _ = _run(_msgs(log_s), clock, speed=speed)
    assert len(puts) == len(log_s)
    base = round(log_s[0] * 1e9)
    latest_due = -math.inf
    for (t, _, _), lt in zip(puts, log_s, strict=True):
        due = 1000.0 + (round(lt * 1e9) - base) / 1e9 / speed
        latest_due = max(latest_due, due)
        assert t >= due - 1e-9
        assert t <= latest_due + overshoot + 1e-6


def test_replay_of_a_recorded_file_reproduces_it(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    with open(path, "wb") as fh:
        rec = McapRecorder(fh, fleet_metadata("", "", 0), chunk_size=512)
        for i in range(100):
            rec.log(f"fleet/robot/{i % 2}/state", msgpack.packb({"v": 1, "stamp": i * 0.1, "seq": i}), 7_000_000_000 + i * 50_000_000)
        rec.finish()
    clock = FakeClock()
    puts, stats = _run(list(iter_messages(path)), clock, speed=5.0, namespace_map=rewrite_namespace("b"))
    assert [(k, p) for _, k, p in puts] == [
        (m.key.replace("fleet/", "b/", 1), m.payload) for m in iter_messages(path)
    ]
    assert stats.wall_s == pytest.approx(99 * 0.05 / 5.0)


def test_replay_of_a_log_with_namespace_free_topics_into_a_new_namespace(tmp_path: Path) -> None:
    """The recorder keeps the namespace out of the topics (in the metadata instead); a replay
    still puts the full keys, rewritten into the namespace asked for."""
    path = tmp_path / "r.mcap"
    keys = ["fleet_9f/robot/1/state", "fleet_9f/world/clock", "fleet_9f/map/delta"]
    with open(path, "wb") as fh:
        rec = McapRecorder(fh, fleet_metadata("", "", 0, {"namespace": "fleet_9f"}), chunk_size=512, namespace="fleet_9f")
        for i in range(30):
            rec.log(keys[i % 3], msgpack.packb({"v": 1, "stamp": i * 0.1, "seq": i}), 7_000_000_000 + i * 50_000_000)
        rec.finish()
    puts: list[str] = []
    outcome = replay_log(path, lambda k, p: puts.append(k), FakeClock(), speed=0, namespace="replay1/b")
    assert outcome.error is None
    assert puts == [keys[i % 3].replace("fleet_9f/", "replay1/b/", 1) for i in range(30)]
    puts.clear()
    replay_log(path, lambda k, p: puts.append(k), FakeClock(), speed=0, topics=["*/map/delta"])
    assert puts == ["fleet_9f/map/delta"] * 10


def test_monotonic_clock_sleeps() -> None:
    clock = MonotonicClock()
    t = clock.now_s()
    clock.sleep_s(0.01)
    clock.sleep_s(-1.0)
    assert clock.now_s() - t >= 0.01


def _sim_msgs(stamps_s: list[float | None], log_step_s: float = 0.01) -> list[LogMessage]:
    """Messages recorded every ``log_step_s`` of wall time with these simulated stamps
    (``None``: no envelope, so the reader gives publish_time = log_time)."""
    out = []
    for i, s in enumerate(stamps_s):
        log_ns = 1_700_000_000_000_000_000 + round(i * log_step_s * 1e9)
        out.append(LogMessage("fleet/world/clock", log_ns, log_ns if s is None else round(s * 1e9), bytes([i])))
    return out


@pytest.mark.parametrize("rate", [1.0, 4.0])
def test_sim_timing_follows_the_stamps_not_the_recorders_clock(rate: float) -> None:
    # A lockstep run recorded at 20x: 0.1 s of simulated time per 5 ms of wall time. On
    # simulated time it plays at the simulated pace (x rate), not at the recorder's.
    stamps = [0.0, 0.1, 0.1, 0.2, 0.3, 0.3, 1.0]
    clock = FakeClock()
    puts, stats = _run(_sim_msgs(stamps, 0.005), clock, speed=rate, timing="sim")
    assert [p[0] - 1000.0 for p in puts] == pytest.approx([s / rate for s in stamps], abs=1e-9)
    assert stats.wall_s == pytest.approx(1.0 / rate)


def test_sim_timing_never_goes_back_and_sends_unstamped_messages_at_once() -> None:
    stamps = [0.0, 0.5, 0.3, None, 0.6]  # a late stamp of the previous tick, a message without a stamp
    clock = FakeClock()
    times: list[float] = []
    puts, _ = _run(_sim_msgs(stamps), clock, speed=1.0, timing="sim", on_time=times.append)
    assert [p[0] - 1000.0 for p in puts] == pytest.approx([0.0, 0.5, 0.5, 0.5, 0.6], abs=1e-9)
    assert times == pytest.approx([0.0, 0.5, 0.6])  # the clock publisher only moves forward


def test_unknown_timing_is_rejected() -> None:
    with pytest.raises(ValueError, match="timing"):
        replay([], lambda k, p: None, FakeClock(), timing="wall")
