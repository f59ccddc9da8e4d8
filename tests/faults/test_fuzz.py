"""Issue 6, item 9: fuzz every decoder, then throw garbage at every key of a running fleet.

Pure part: hypothesis (structured and byte-level garbage for every message class) and, when
it is installed, atheris (coverage-guided, in a subprocess): a decoder either raises
DecodeError or returns a message whose every field keeps its declared constraint.

Fleet part: the same lockstep scenario and seed twice, once quiet and once with bad payloads
(random, truncated, oversized, wrong-typed, NaN, infinite, missing fields, wrong schema,
broken arrays) put on every key the fleet listens to while it runs. Criteria: nothing
crashes (every process exits 0), nothing moves (every robot state of every tick equals the
quiet run's, bit for bit: lockstep is deterministic), and every rejection is counted: each
process's final ProcessStats ``rejected`` count per key is the quiet run's plus exactly the
number of bad payloads put on that key, for every process that subscribes to it.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleet import messages as m
from fleet.errors import DecodeError
from tests.faults.garbage import broken_fields, example, garbage_for, oversized, rejected
from tests.faults.harness import REPO, decode_all, robot_states, wait_for

# ------------------------------------------------------------------------------ pure decoders

_leaf = st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(allow_nan=True),
                  st.text(max_size=40), st.binary(max_size=64))
_value = st.recursive(_leaf, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                    st.dictionaries(st.text(max_size=4), kids, max_size=4)),
                      max_leaves=12)


def _assert_decodes_or_rejects(cls: type[m.Message], payload: bytes) -> None:
    try:
        msg = cls.decode(payload)
    except DecodeError:
        return
    assert isinstance(msg, cls)
    assert not broken_fields(msg), (cls.__name__, broken_fields(msg))
    again = cls.decode(msg.encode())  # what was accepted is stable under a round trip
    assert again.encode() == msg.encode()


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(m.ALL_MESSAGES), st.data())
def test_structured_garbage_is_rejected_or_valid(cls: type[m.Message], data: st.DataObject) -> None:
    """A map with the message's own field names and values of any type."""
    raw = msgpack.unpackb(example(cls).encode(), raw=False, strict_map_key=False)
    keys = data.draw(st.lists(st.sampled_from(sorted(raw)), unique=True, max_size=len(raw)))
    for k in keys:
        raw[k] = data.draw(_value)
    if data.draw(st.booleans()):
        raw.pop(data.draw(st.sampled_from(sorted(raw))), None)
    _assert_decodes_or_rejects(cls, msgpack.packb(raw, use_bin_type=True))


@settings(max_examples=250, deadline=None)
@given(st.sampled_from(m.ALL_MESSAGES), st.data())
def test_arrays_with_any_header_are_rejected_or_valid(cls: type[m.Message], data: st.DataObject) -> None:
    raw = msgpack.unpackb(example(cls).encode(), raw=False, strict_map_key=False)
    arrays = [k for k, v in raw.items() if isinstance(v, dict) and set(v) == {"dt", "sh", "b"}]
    if not arrays:
        return
    k = data.draw(st.sampled_from(arrays))
    dt = data.draw(st.sampled_from(["<f4", "<f8", "<i4", "<i8", "|u1", "<f2", ">f8", "x"]))
    sh = data.draw(st.lists(st.integers(-3, 2**40), max_size=3))
    n_items = max(0, int(np.prod([s for s in sh if s >= 0] or [0]))) if sh else 1
    size = min(n_items * 8, 4096) if data.draw(st.booleans()) else data.draw(st.integers(0, 512))
    body = data.draw(st.sampled_from([b"\x00", b"\xff", b"\x7f\xc0"])) * size
    raw[k] = {"dt": dt, "sh": sh, "b": body[:size]}
    _assert_decodes_or_rejects(cls, msgpack.packb(raw, use_bin_type=True))


@pytest.mark.parametrize("cls", m.ALL_MESSAGES, ids=lambda c: c.__name__)
def test_every_garbage_family_is_rejected_or_valid(cls: type[m.Message]) -> None:
    """The payloads the fleet test sends: each is refused or (rarely, a flipped byte in a
    float) still a valid message; most of each family is refused."""
    rng = np.random.default_rng(11)
    by_family: dict[str, list[bool]] = {}
    for fam, p in garbage_for(cls, rng, 160):
        _assert_decodes_or_rejects(cls, p)
        by_family.setdefault(fam, []).append(rejected(cls, p))
    for fam, got in by_family.items():
        share = sum(got) / len(got)
        assert share >= (0.4 if fam in ("flipped", "wrong value", "array") else 1.0), (fam, share)


def test_oversized_payload_is_refused_before_parsing() -> None:
    big = oversized()
    for cls in m.ALL_MESSAGES:
        t = time.perf_counter()
        with pytest.raises(DecodeError, match="exceeds"):
            cls.decode(big)
        assert time.perf_counter() - t < 0.05


@pytest.mark.timeout(120)
@pytest.mark.skipif(importlib.util.find_spec("atheris") is None, reason="atheris is not installed (pip install atheris)")
def test_atheris_finds_no_crash(tmp_path: Path) -> None:
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    for i, cls in enumerate(m.ALL_MESSAGES):
        (corpus / cls.__name__).write_bytes(bytes([i]) + example(cls).encode())
    runs = int(os.environ.get("FLEET_FUZZ_RUNS", "60000"))
    res = subprocess.run([sys.executable, "-m", "tests.faults.atheris_fuzz", f"-runs={runs}", "-max_len=8192",
                          "-seed=1", str(corpus)], cwd=str(REPO), capture_output=True, text=True, timeout=110,
                         env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"Done {runs} runs" in res.stderr, res.stderr[-1000:]


# ------------------------------------------------------------------------------ a running fleet

#: Key under the namespace -> the message class every subscriber of it decodes.
ATTACKED = {
    "world/clock": m.Clock, "world/robot/1/scan": m.Scan,
    "robot/1/cmd": m.Command, "robot/2/cmd": m.Command, "robot/1/rays": m.RayBatch, "robot/3/rays": m.RayBatch,
    "robot/2/status/0/0": m.RobotStatus, "robot/2/report": m.Report, "map/delta": m.MapDelta,
    "scheduler/task/1": m.Task, "scheduler/tick": m.SchedulerTick, "world/reports": m.Reports,
}


def subscribers(key: str, robots: list[int]) -> list[str]:
    """The processes that decode ``key`` (their subscriptions, from the node modules)."""
    out = []
    if key.endswith("/cmd") or key in ("map/delta", "scheduler/tick"):
        out.append("world")
    if key.endswith("/rays") or key == "world/clock":
        # The clock's states: where each robot is, to check its rays' origin. (Statuses it
        # hears only until a clock has the robots' rows: this garbage comes after tick 20.)
        out.append("map_server")
    if key.endswith("/report") or key == "world/reports":
        out.append("scheduler")
    for r in robots:
        if key in (f"world/robot/{r}/scan", "world/clock", "map/delta",
                   f"scheduler/task/{r}") or "/status/" in key:
            out.append(f"robot{r}")
    return out


DURATION_S = 40.0


def run(make_rig, garbage: list[tuple[str, bytes]]):  # type: ignore[no-untyped-def]
    rig = make_rig("fuzz" if garbage else "quiet", max_wall_s=150)
    rig.router()
    tap = rig.tap("stats/*", "world/clock")
    rig.fleet(duration_s=DURATION_S, seed=3)
    sent: dict[str, int] = {}
    if garbage:
        wait_for(lambda: len(tap.items(lambda k: k == "world/clock")) > 20, 30, what="tick 20")
        for key, payload in garbage:
            rig.put(key, payload)
            sent[key] = sent.get(key, 0) + 1
        clocks = decode_all(m.Clock, tap.items(lambda k: k == "world/clock"))
        assert clocks[-1][1].stamp < DURATION_S - 10, "the garbage came too late to be seen: lengthen the run"
    world = rig.proc("world")
    world.popen.wait(120)
    codes = {"world": world.popen.returncode}
    robots = rig.robot_ids()
    time.sleep(1.0)  # the robots take the last of the garbage
    codes.update(rig.stop([*(f"robot{r}" for r in robots), "scheduler", "map_server"]))
    time.sleep(0.5)
    finals: dict[str, dict[str, int]] = {}
    for _, s in decode_all(m.ProcessStats, tap.items(lambda k: k.startswith("stats/"))):
        if s.final:
            finals[s.process] = dict(s.rejected)
    states = sorted((s.robot_id, s.tick, s.x, s.y, s.theta, s.v, s.w, s.watchdog, s.collisions)
                    for _, s in robot_states(tap.items(lambda k: k == "world/clock")))
    return codes, states, finals, sent, robots


@pytest.mark.process
@pytest.mark.timeout(240)
def test_garbage_on_every_key_moves_nothing_and_is_counted(make_rig) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(2024)
    garbage = []
    for key, cls in ATTACKED.items():
        for _, p in garbage_for(cls, rng, 48):
            if rejected(cls, p):
                garbage.append((key, p))
    # Larger than the router's max_message_size: dropped by the router, counted by no process.
    garbage.append(("robot/1/cmd", oversized()))
    order = rng.permutation(len(garbage))
    garbage = [garbage[i] for i in order]

    q_codes, q_states, q_finals, _, robots = run(make_rig, [])
    g_codes, g_states, g_finals, sent, _ = run(make_rig, garbage)
    sent["robot/1/cmd"] -= 1  # the oversized one never reaches a process (issue 12 item 2)

    assert all(c == 0 for c in q_codes.values()), q_codes
    assert all(c == 0 for c in g_codes.values()), g_codes  # nothing crashed
    assert len(q_states) == len(robots) * int(DURATION_S / 0.1)
    assert g_states == q_states  # nothing moved: every state of every tick is the quiet run's
    processes = ["world", "map_server", "scheduler", *(f"robot{r}" for r in robots)]
    assert set(processes) <= set(q_finals) and set(processes) <= set(g_finals), (sorted(q_finals), sorted(g_finals))
    wrong = []
    for p in processes:
        for key in sorted(set(q_finals[p]) | set(g_finals[p]) | set(ATTACKED)):
            expect = q_finals[p].get(key, 0) + (sent.get(key, 0) if p in subscribers(key, robots) else 0)
            if g_finals[p].get(key, 0) != expect:
                wrong.append(f"{p} {key}: counted {g_finals[p].get(key, 0)}, expected {expect}")
    assert not wrong, "\n".join(wrong)
    print(f"measured: {sum(sent.values())} bad payloads on {len(sent)} keys, all counted, states unchanged")
