"""Issue 6, item 5: the recorder killed with SIGKILL, and stopped with SIGINT.

Two recorders run from the start of one lockstep fleet. Recorder A is SIGKILLed mid-run:
its file must read back, without a summary, up to the last complete chunk, which holds
every message it had for longer than the chunk age (1 s) before the kill. Recorder B is
stopped with SIGINT after every other process has sent its final counts: its file has the
summary and the per-key counts, and what the processes say they published equals what is
in the file.
"""

from __future__ import annotations

import time

import pytest

from fleet.errors import LogError
from fleet.logs.reader import iter_messages, read_metadata, recorded_counts
from fleet.messages import Clock
from fleet.logs.summary import summarize
from tests.faults.harness import decode_all, wait_for

pytestmark = [pytest.mark.process, pytest.mark.timeout(150)]

#: What the recorder may hold in memory at a SIGKILL: its chunk age (1 s) plus its poll and
#: scheduling slack.
CHUNK_AGE_S = 1.0
SLACK_S = 0.5


def test_recorder_killed_and_interrupted(make_rig) -> None:  # type: ignore[no-untyped-def]
    rig = make_rig("record", max_wall_s=140)
    a, b = rig.root / "a.mcap", rig.root / "b.mcap"
    rig.router()
    tap = rig.tap("world/clock")
    rig.recorder(a, name="recorder_a")
    rig.recorder(b, name="recorder_b")
    time.sleep(1.0)
    rig.wait_alive(["recorder"], 30)
    rig.fleet(duration_s=150.0, timeout_s=60)  # lockstep: about 10 s of wall time
    world = rig.proc("world")

    wait_for(lambda: len(tap.items()) > 300, 60, what="300 ticks")
    t_kill = rig.kill("recorder_a")
    assert world.alive(), "the run ended before the recorder was killed: make it longer"
    world.popen.wait(90)
    assert world.popen.returncode == 0, world.tail()
    codes = rig.stop(["robot1", "robot2", "robot3", "scheduler", "map_server"])
    assert all(c == 0 for c in codes.values()), codes
    time.sleep(0.5)  # the final counts reach recorder B
    assert rig.stop(["recorder_b"], timeout_s=30) == {"recorder_b": 0}

    # --- A: read back up to the damage, which is the end of its last complete chunk.
    got: list[int] = []
    with pytest.raises(LogError) as err:
        for m in iter_messages(a):
            if m.key.endswith("/world/clock"):
                got.append(Clock.decode(m.payload).tick)
    assert str(a) in str(err.value) and "truncated" in str(err.value), err.value
    assert "fleet" in read_metadata(a) and recorded_counts(a) is None  # metadata first, no summary
    seen_before = [c.tick for w, c in decode_all(Clock, tap.items()) if w < t_kill - CHUNK_AGE_S - SLACK_S]
    assert seen_before and set(seen_before) <= set(got), (
        f"ticks the recorder had for over {CHUNK_AGE_S + SLACK_S} s before the kill are missing: "
        f"{sorted(set(seen_before) - set(got))[:10]}")
    assert got == sorted(got) and got == list(range(got[0], got[0] + len(got)))  # nothing lost before the damage

    # --- B: the summary is there and published equals logged.
    counts = recorded_counts(b)
    assert counts is not None
    read = {}
    for m in iter_messages(b):  # no LogError: header to footer
        read[m.key] = read.get(m.key, 0) + 1
    assert read == counts
    s = summarize(iter_messages(b), read_metadata(b))
    assert s["messages_published"] == s["messages_logged"] > 1000, (s["messages_published"], s["messages_logged"])
    assert len(got) < read[f"{rig.namespace}/world/clock"]
    print(f"measured: killed recorder kept {len(got)} of {read[f'{rig.namespace}/world/clock']} ticks; "
          f"published {s['messages_published']} = logged {s['messages_logged']}")
