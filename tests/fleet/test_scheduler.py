"""Tests of the scheduler rule (fleet.scheduler.rule): against a reference model written independently."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.messages import RobotStatus
from fleet.scheduler.rule import FIRST_TASK_ID, Scheduler, summarize_records

ZONES = {"A": (-1.95, -9.5), "B": (8.0, -8.0), "C": (-4.5, 11.0)}


def status(rid: int, tick: int, xy: tuple[float, float], phase: str = "idle", task_id: int = -1) -> RobotStatus:
    return RobotStatus(stamp=tick * 0.1, seq=tick, robot_id=rid, tick=tick, x=xy[0], y=xy[1], theta=0.0, v=0.0,
                       w=0.0, phase=phase, task_id=task_id, set_index=-1, map_version=0, priority=0, rejected=0)


# ---------------------------------------------------------------- a reference model


class Reference:
    """The rule of docs/scheduler.md restated by brute force: for each robot in id order,
    enumerate every zone, drop the one it is at, and pick the lexicographic minimum of
    (robots heading there, visits so far, distance, name). Returned zones are served first."""

    def __init__(self, zones: dict[str, tuple[float, float]], radius: float = 0.5) -> None:
        self.zones = zones
        self.radius = radius
        self.goal: dict[int, str | None] = {}
        self.last: dict[int, str | None] = {}
        self.xy: dict[int, tuple[float, float]] = {}
        self.alive: dict[int, bool] = {}
        self.visits = {z: 0 for z in zones}
        self.pool: list[str] = []
        self.next_id = FIRST_TASK_ID
        self.task: dict[int, int] = {}

    def here(self, rid: int) -> str | None:
        if self.last.get(rid) is not None:
            return self.last[rid]
        x, y = self.xy[rid]
        near = sorted((math.dist((x, y), p), z) for z, p in self.zones.items() if math.dist((x, y), p) <= self.radius)
        return near[0][1] if near else None

    def step(self) -> list[tuple[int, int, str]]:
        out = []
        for rid in sorted(self.xy):
            if not self.alive[rid] or self.goal.get(rid) is not None:
                continue
            here = self.here(rid)
            pooled = [z for z in self.pool if z != here]
            if pooled:
                zone = pooled[0]
                self.pool.remove(zone)
            else:
                options = []
                for z in self.zones:
                    if z == here:
                        continue
                    heading = sum(1 for r, g in self.goal.items() if g == z and self.alive[r])
                    options.append((heading, self.visits[z], math.dist(self.xy[rid], self.zones[z]), z))
                if not options:
                    continue
                zone = sorted(options)[0][3]
            self.goal[rid] = zone
            self.visits[zone] += 1
            self.task[rid] = self.next_id
            out.append((rid, self.next_id, zone))
            self.next_id += 1
        return out


@settings(max_examples=60, deadline=None)
@given(
    n_robots=st.integers(1, 5),
    n_zones=st.integers(1, 5),
    events=st.lists(st.tuples(st.sampled_from(["arrive", "forget", "return", "move"]), st.integers(0, 6),
                              st.floats(-20, 20), st.floats(-20, 20)), max_size=60),
)
def test_rule_matches_reference_model(n_robots: int, n_zones: int, events: list) -> None:
    rng = np.random.default_rng(n_robots * 10 + n_zones)
    zones = {f"z{i}": (float(rng.uniform(-10, 10)), float(rng.uniform(-10, 10))) for i in range(n_zones)}
    robots = list(range(1, n_robots + 1))
    sched = Scheduler(zones, robots)
    ref = Reference(zones)
    tick = 0
    for rid in robots:
        xy = (float(rid), 0.0)
        sched.observe(status(rid, tick, xy))
        ref.xy[rid], ref.alive[rid] = xy, True
    assert [(a.robot_id, a.task_id, a.zone) for a in sched.step(tick)] == ref.step()
    for kind, idx, x, y in events:
        tick += 1
        rid = robots[idx % n_robots]
        if kind == "arrive" and ref.alive[rid] and ref.goal.get(rid):
            zone = ref.goal[rid]
            xy = zones[zone]
            sched.observe(status(rid, tick, xy, "arrived", ref.task[rid]))
            ref.xy[rid], ref.last[rid], ref.goal[rid] = xy, zone, None
        elif kind == "forget" and ref.alive[rid]:
            returned = sched.forget(rid, tick)
            assert (returned.zone if returned else None) == ref.goal.get(rid)
            if ref.goal.get(rid):
                ref.visits[ref.goal[rid]] -= 1
                ref.pool.append(ref.goal[rid])
            ref.alive[rid], ref.goal[rid], ref.last[rid] = False, None, None
        elif kind == "return" and not ref.alive[rid]:
            sched.observe(status(rid, tick, (x, y)))
            ref.alive[rid], ref.xy[rid] = True, (x, y)
        elif kind == "move" and ref.alive[rid]:
            # a moving robot's position does not change its task
            sched.observe(status(rid, tick, (x, y), "moving", ref.task.get(rid, -1)))
            ref.xy[rid] = (x, y)
        got = [(a.robot_id, a.task_id, a.zone) for a in sched.step(tick)]
        assert got == ref.step()
    assert sched.visits() == ref.visits


def test_three_robots_paper_zones_balance_and_ids() -> None:
    sched = Scheduler(ZONES, [1, 2, 3])
    starts = {1: (0.0, 0.0), 2: (0.0, 1.0), 3: (0.0, 2.0)}
    for rid, xy in starts.items():
        sched.observe(status(rid, 0, xy))
    first = sched.step(0)
    # one robot per zone: each zone has nobody heading there when its robot is served
    assert sorted(a.zone for a in first) == ["A", "B", "C"]
    # robot 1 is served first: all zones tie on heading and visits, so it takes the nearest
    d = {z: math.dist(starts[1], p) for z, p in ZONES.items()}
    assert first[0].robot_id == 1 and first[0].zone == min(d, key=d.get)
    # run many rounds with instant arrival: ids increase per robot, unique overall, visits stay balanced
    seen: dict[int, list[int]] = {1: [], 2: [], 3: []}
    current = {a.robot_id: a for a in first}
    for a in first:
        seen[a.robot_id].append(a.task_id)
    for tick in range(1, 200):
        rid = 1 + tick % 3
        a = current[rid]
        sched.observe(status(rid, tick, a.goal, "arrived", a.task_id))
        new = sched.step(tick)
        assert len(new) == 1 and new[0].robot_id == rid and new[0].zone != a.zone
        current[rid] = new[0]
        seen[rid].append(new[0].task_id)
    all_ids = [i for ids in seen.values() for i in ids]
    assert len(all_ids) == len(set(all_ids))
    assert all(ids == sorted(ids) for ids in seen.values())
    visits = sched.visits()
    assert max(visits.values()) - min(visits.values()) <= 1
    summary = summarize_records(sched.records())
    assert summary.assigned == len(all_ids) and summary.arrived == len(all_ids) - 3 and summary.open == 3


def test_task_lists_are_followed_then_idle() -> None:
    sched = Scheduler(ZONES, [1, 2], {1: ("C", "A", "C")})
    sched.observe(status(1, 0, (0, 0)))
    sched.observe(status(2, 0, (0, 1)))
    out = sched.step(0)
    assert [(a.robot_id, a.zone) for a in out] == [(1, "C"), (2, "A")]  # robot 2: A is nearest, C is taken
    zones = ["C"]
    tick = 0
    task = out[0]
    while True:
        tick += 1
        sched.observe(status(1, tick, task.goal, "arrived", task.task_id))
        new = [a for a in sched.step(tick) if a.robot_id == 1]
        if not new:
            break
        task = new[0]
        zones.append(task.zone)
    assert zones == ["C", "A", "C"]
    # and it stays idle
    sched.observe(status(1, tick + 1, task.goal, "idle", task.task_id))
    assert sched.step(tick + 1) == []
    assert sched.current_task(1) is None


def test_stale_and_foreign_arrivals_do_not_complete_the_current_task() -> None:
    sched = Scheduler(ZONES, [1])
    sched.observe(status(1, 0, (0, 0)))
    (a,) = sched.step(0)
    sched.observe(status(1, 5, a.goal, "arrived", a.task_id))
    (b,) = sched.step(5)
    # the robot's status of the next tick still names the old task: not a second arrival
    sched.observe(status(1, 6, a.goal, "arrived", a.task_id))
    assert sched.step(6) == [] and sched.current_task(1).task_id == b.task_id
    # an out-of-order status is ignored
    sched.observe(status(1, 3, a.goal, "arrived", b.task_id))
    assert sched.current_task(1).task_id == b.task_id
    assert sched.counters.stale_statuses == 1
    rec = {r.task_id: r for r in sched.records()}
    assert rec[a.task_id].arrived_tick == 5 and rec[a.task_id].assigned_tick == 0
    assert rec[b.task_id].open


def test_an_unreachable_task_is_kept_apart_and_the_robot_gets_its_next() -> None:
    import dataclasses

    sched = Scheduler(ZONES, [1])
    sched.observe(status(1, 0, (0, 0)))
    (a,) = sched.step(0)
    st = dataclasses.replace(status(1, 5, (0.5, 0.5), "unreachable", a.task_id), arrival_distance_m=0.8)
    sched.observe(st)
    (b,) = sched.step(5)
    assert b.task_id == a.task_id + 1 and b.zone != a.zone
    rec = {r.task_id: r for r in sched.records()}
    assert rec[a.task_id].unreachable_tick == 5 and rec[a.task_id].arrived_tick is None
    assert rec[a.task_id].distance_m == 0.8 and not rec[a.task_id].open
    s = summarize_records(sched.records())
    assert (s.arrived, s.unreachable, s.open) == (0, 1, 1)
    # that zone is not handed to this robot again
    for tick in range(6, 40, 2):
        cur = sched.current_task(1)
        sched.observe(status(1, tick, cur.goal, "arrived", cur.task_id))
        for x in sched.step(tick):
            assert x.zone != a.zone


def test_a_restarted_rule_continues_task_ids_and_adopts_the_robots_tasks() -> None:
    """Issue 11 item 4: the first rule issued tasks 1..3; the new one hears the robots' reports."""
    import dataclasses

    first = Scheduler(ZONES, [1, 2, 3])
    for rid in (1, 2, 3):
        first.observe(status(rid, 0, (float(rid), 0.0)))
    old = {a.robot_id: a for a in first.step(0)}
    # robot 1 arrived at its zone, robots 2 and 3 are on their way
    new = Scheduler(ZONES, [1, 2, 3])
    new.observe(status(1, 50, old[1].goal, "arrived", old[1].task_id))
    for rid in (2, 3):
        st = status(rid, 50, (0.0, 0.0), "moving", old[rid].task_id)
        new.observe(dataclasses.replace(st, goal=np.array(old[rid].goal)))
    issued = new.step(50)
    assert [a.robot_id for a in issued] == [1]  # 2 and 3 keep the tasks they have
    assert issued[0].task_id > max(a.task_id for a in old.values())
    assert issued[0].zone != old[1].zone  # robot 1 stands at its zone
    assert new.current_task(2).task_id == old[2].task_id and new.current_task(2).adopted
    assert new.counters.adopted_tasks == 2
    # the robots' old arrivals never complete a new task
    new.observe(status(1, 51, old[1].goal, "arrived", old[1].task_id))
    assert new.current_task(1).task_id == issued[0].task_id
    # an adopted task completes when its robot arrives
    new.observe(status(2, 60, old[2].goal, "arrived", old[2].task_id))
    assert {r.task_id: r for r in new.records()}[old[2].task_id].arrived_tick == 60


def test_a_rule_started_from_a_persisted_id_never_reuses_one() -> None:
    sched = Scheduler(ZONES, [1], first_task_id=17)
    sched.observe(status(1, 0, (0, 0)))
    (a,) = sched.step(0)
    assert a.task_id == 17 and sched.next_task_id == 18
    sched.continue_after(40)
    sched.observe(status(1, 1, a.goal, "arrived", a.task_id))
    assert sched.step(1)[0].task_id == 41


def test_forget_returns_the_task_to_the_pool() -> None:
    sched = Scheduler(ZONES, [1, 2, 3])
    for rid in (1, 2, 3):
        sched.observe(status(rid, 0, (0.0, float(rid - 1))))
    first = {a.robot_id: a for a in sched.step(0)}
    returned = sched.forget(2, 10)
    assert returned is not None and returned.task_id == first[2].task_id and returned.returned_tick == 10
    assert 2 not in sched.latest_task_ids()
    # robot 1 arrives: it is handed robot 2's returned zone (unless it stands at it)
    sched.observe(status(1, 11, first[1].goal, "arrived", first[1].task_id))
    (nxt,) = sched.step(11)
    assert nxt.robot_id == 1 and nxt.zone == first[2].zone
    # robot 2 comes back and gets a fresh task with a new id
    sched.observe(status(2, 12, (0.0, 1.0)))
    (again,) = sched.step(12)
    assert again.robot_id == 2 and again.task_id > nxt.task_id
    summary = summarize_records(sched.records())
    assert summary.returned == 1


def test_forget_of_a_listed_robot_keeps_its_zone_for_it() -> None:
    sched = Scheduler(ZONES, [1], {1: ("A", "B")})
    sched.observe(status(1, 0, (0, 0)))
    (a,) = sched.step(0)
    sched.forget(1, 3)
    sched.observe(status(1, 4, (0, 0)))
    (b,) = sched.step(4)
    assert (a.zone, b.zone) == ("A", "A") and b.task_id != a.task_id


def test_unacknowledged_tasks_are_resent_once_per_grace() -> None:
    sched = Scheduler(ZONES, [1])
    sched.observe(status(1, 0, (0, 0)))
    (a,) = sched.step(0)
    for tick in range(1, 4):
        sched.observe(status(1, tick, (0, 0)))
        assert sched.unacknowledged(tick, grace_ticks=3) == []
    sched.observe(status(1, 4, (0, 0)))
    assert [x.task_id for x in sched.unacknowledged(4, 3)] == [a.task_id]
    sched.observe(status(1, 5, (0, 0)))
    assert sched.unacknowledged(5, 3) == []
    sched.observe(status(1, 8, (0, 0), "moving", a.task_id))
    assert sched.unacknowledged(9, 3) == []


def test_single_zone_robot_there_idles() -> None:
    sched = Scheduler({"A": (0.0, 0.0)}, [1, 2])
    sched.observe(status(1, 0, (0.1, 0.0)))  # within the at-zone radius
    sched.observe(status(2, 0, (5.0, 0.0)))
    assert [(a.robot_id, a.zone) for a in sched.step(0)] == [(2, "A")]


def test_new_robot_joins_on_its_first_status() -> None:
    sched = Scheduler(ZONES, [1])
    sched.observe(status(7, 0, (0, 0)))
    assert [a.robot_id for a in sched.step(0)] == [7]
    assert sched.live_robots() == [1, 7]


# ---------------------------------------------------------------- the Zenoh adapter

import dataclasses  # noqa: E402
import logging  # noqa: E402
import queue  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from pathlib import Path  # noqa: E402

from fleet.config import FleetConfig, WorldConfig  # noqa: E402
from fleet.messages import ProcessStats, Report, Reports, SchedulerTick, Task  # noqa: E402
from fleet.scenario import RobotSpec, Scenario  # noqa: E402


class Harness:
    """A scheduler process in a thread, and a second session that plays world and robots."""

    def __init__(self, ns: str, test_s, got: queue.Queue, tokens: dict, stop: threading.Event) -> None:
        self.ns, self.session, self.got, self.tokens, self.stop = ns, test_s, got, tokens, stop
        self.result: list = []

    def put(self, key: str, msg) -> None:
        self.session.put(f"{self.ns}/{key}", msg if isinstance(msg, bytes) else msg.encode())

    def take(self, n: int, timeout_s: float = 5.0) -> list:
        out, deadline = [], time.monotonic() + timeout_s
        while len(out) < n and time.monotonic() < deadline:
            try:
                out.append(self.got.get(timeout=0.05))
            except queue.Empty:
                pass
        return out


@contextmanager
def scheduler_process(robot_ids: tuple[int, ...] = (1, 2)):
    import zenoh

    from fleet.scheduler.node import run_scheduler
    from fleet.runtime.loopback import loopback_router, loopback_session, unique_namespace, wait_until

    ns = unique_namespace("sched")
    scenario = Scenario(name="t", source="t.toml", map_yaml=Path("/nonexistent.yaml"),
                        robots=tuple(RobotSpec(r, (0.0, float(r - 1), 0.0)) for r in robot_ids), zones=ZONES)
    cfg = FleetConfig(world=WorldConfig(lockstep_wait_s=3.0))
    got: queue.Queue = queue.Queue()
    stop = threading.Event()
    ready = threading.Event()
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as sched_s, \
            loopback_session(endpoint) as test_s:
        def on_sample(sample: zenoh.Sample) -> None:
            got.put((str(sample.key_expr)[len(ns) + 1:], sample.payload.to_bytes()))

        subs = [test_s.declare_subscriber(f"{ns}/scheduler/**", on_sample),
                test_s.declare_subscriber(f"{ns}/stats/**", on_sample)]
        tokens = {rid: test_s.liveliness().declare_token(f"{ns}/alive/robot/{rid}") for rid in robot_ids}
        h = Harness(ns, test_s, got, tokens, stop)
        thread = threading.Thread(target=lambda: h.result.append(run_scheduler(
            sched_s, ns, scenario, cfg, stop, logging.getLogger("test.scheduler"), on_ready=ready.set)), daemon=True)
        thread.start()
        try:
            assert ready.wait(5.0)
            assert wait_until(lambda: any(r.ok is not None for r in test_s.liveliness().get(f"{ns}/alive/scheduler")),
                              timeout_s=5.0)
            yield h
        finally:
            stop.set()
            thread.join(10.0)
            time.sleep(0.5)  # the final stats are still crossing the router: receive them first
            for tok in tokens.values():
                tok.undeclare()
            for sub in subs:
                sub.undeclare()
        assert not thread.is_alive()


def report(rid: int, tick: int, xy: tuple[float, float], phase: str = "idle", task_id: int = -1,
           lockstep: bool = True, latest_task_id: int = -1) -> Report:
    return Report(**{f.name: getattr(status(rid, tick, xy, phase, task_id), f.name)
                     for f in dataclasses.fields(RobotStatus)}, lockstep=lockstep, latest_task_id=latest_task_id)


def call(tick: int, robots: tuple[int, ...]) -> Reports:
    return Reports(stamp=tick * 0.1, seq=tick + 1, tick=tick, robots=robots)


def test_scheduler_node_lockstep_over_zenoh() -> None:
    with scheduler_process() as h:
        h.put("robot/1/report", b"not msgpack at all")
        h.put("robot/2/report", report(1, 0, (0.0, 0.0)))  # robot 1's report on robot 2's key
        h.put("robot/1/status/0/0", status(1, 0, (5.0, 5.0)))  # statuses are for robots: not heard
        h.put("robot/1/report", report(1, 0, (0.0, 0.0)))
        # the world's call for tick 0 before robot 2's report: the scheduler must wait for it
        h.put("world/reports", call(0, (1, 2)))
        time.sleep(0.3)
        assert h.got.empty(), "the scheduler went on without robot 2's report"
        h.put("robot/2/report", report(2, 0, (0.0, 1.0)))
        items = h.take(3)
        assert [k for k, _ in items] == ["scheduler/task/1", "scheduler/task/2", "scheduler/tick"], items
        t1, t2 = Task.decode(items[0][1]), Task.decode(items[1][1])
        tick0 = SchedulerTick.decode(items[2][1])
        ref = Scheduler(ZONES, [1, 2])
        ref.observe(status(1, 0, (0.0, 0.0)))
        ref.observe(status(2, 0, (0.0, 1.0)))
        want = ref.step(0)
        assert [(t.robot_id, t.task_id, t.zone, t.tick) for t in (t1, t2)] == \
            [(a.robot_id, a.task_id, a.zone, a.tick) for a in want]
        assert tuple(t1.goal) == ZONES[t1.zone]
        assert tick0.tick == 0 and tick0.tasks.tolist() == [[1, t1.task_id], [2, t2.task_id]]

        # A report without the world's call is kept, not acted on: the world did not ask.
        h.put("robot/1/report", report(1, 1, ZONES[t1.zone], "arrived", t1.task_id))
        time.sleep(0.3)
        assert h.got.empty(), "the scheduler decided a tick the world did not call"
        # robot 2 goes away: its task returns to the pool, robot 1 takes it once the call comes
        h.tokens.pop(2).undeclare()
        time.sleep(0.5)
        h.put("world/reports", call(1, (1,)))
        items = h.take(2)
        assert [k for k, _ in items] == ["scheduler/task/1", "scheduler/tick"]
        t3 = Task.decode(items[0][1])
        assert t3.zone == t2.zone and t3.task_id > t2.task_id and t3.tick == 1
        assert SchedulerTick.decode(items[1][1]).tasks.tolist() == [[1, t3.task_id]]
        # a call for a tick already decided is answered by nothing
        h.put("world/reports", call(1, (1,)))
        time.sleep(0.3)
        assert h.got.empty()
    stats = [ProcessStats.decode(p) for k, p in h.take(50, timeout_s=1.0) if k == "stats/scheduler"]
    final = [s for s in stats if s.final]
    assert final, "no final ProcessStats"
    assert final[-1].published == {"scheduler/task/1": 2, "scheduler/task/2": 1, "scheduler/tick": 2}
    assert final[-1].rejected == {"robot/1/report": 1, "robot/2/report": 1}
    records = {r.task_id: r for r in h.result[0].records()}
    assert records[t1.task_id].arrived_tick == 1 and records[t2.task_id].returned_tick is not None


def test_scheduler_node_realtime_reacts_to_each_report() -> None:
    with scheduler_process(robot_ids=(1,)) as h:
        h.put("robot/1/report", report(1, 3, (0.0, 0.0), lockstep=False))
        items = h.take(2)
        assert [k for k, _ in items] == ["scheduler/task/1", "scheduler/tick"]
        task = Task.decode(items[0][1])
        st = SchedulerTick.decode(items[1][1])
        assert task.tick == 3 and st.tick == 3 and st.tasks.tolist() == [[1, task.task_id]]
        # the robot never acknowledges: its next report (a second later) gets the task again
        h.put("robot/1/report", report(1, 20, (0.0, 0.0), lockstep=False))
        items = h.take(1)
        assert [k for k, _ in items] == ["scheduler/task/1"] and Task.decode(items[0][1]).task_id == task.task_id


def test_a_new_scheduler_skips_an_id_a_robot_holds_but_no_clock_named() -> None:
    # The first scheduler issued task 4 to robot 1 and died before its tick: the lockstep
    # robot keeps it waiting for a clock that never comes and reports task 3 (arrived). The
    # new scheduler must not hand id 4 out again (CI saw (1, B) and (2, D) both as task 4).
    with scheduler_process() as h:
        h.put("robot/1/report", report(1, 50, ZONES["A"], "arrived", 3, latest_task_id=4))
        h.put("robot/2/report", report(2, 50, ZONES["B"], "arrived", 2))
        h.put("world/reports", call(50, (1, 2)))
        items = h.take(3)
        tasks = [Task.decode(p) for k, p in items if k.startswith("scheduler/task/")]
        assert len(tasks) == 2, items
        assert min(t.task_id for t in tasks) == 5, [(t.robot_id, t.task_id) for t in tasks]


def test_a_restarted_scheduler_that_misses_a_report_issues_nothing_until_it_has_heard_every_robot() -> None:
    # Robot 1's report of tick 50 left before this scheduler's subscription reached it (lost);
    # robot 2's came. The world's call for 50 names both, so the scheduler waits
    # world.lockstep_wait_s (3 s here) for robot 1 while the world stands still. It must then
    # answer without a new task: robot 1 may hold an id this instance has not seen (the suite
    # once saw task 4 given to robot 1 by the first instance and to robot 2 by the second, after
    # a hold of 2 s of wall time ran out during such a wait).
    with scheduler_process() as h:
        h.put("robot/2/report", report(2, 50, ZONES["B"], "arrived", 2))
        h.put("world/reports", call(50, (1, 2)))
        items = h.take(1, timeout_s=8.0)
        assert [k for k, _ in items] == ["scheduler/tick"], items
        # A simulated second on, robot 1's heartbeat names the task it holds.
        h.put("robot/1/report", report(1, 60, ZONES["C"], "moving", 3, latest_task_id=3))
        h.put("robot/2/report", report(2, 60, ZONES["B"], "arrived", 2))
        h.put("world/reports", call(60, (1, 2)))
        items = h.take(3, timeout_s=3.0)
        tasks = [Task.decode(p) for k, p in items if k.startswith("scheduler/task/")]
        assert 2 in {t.robot_id for t in tasks}, items  # robot 2 arrived: it gets its next task
        assert min(t.task_id for t in tasks) == 4, [(t.robot_id, t.task_id) for t in tasks]
