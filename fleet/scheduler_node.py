"""The scheduler process: the Zenoh adapter around :class:`fleet.scheduler.Scheduler`.

Inputs: ``NS/robot/*/status`` (RobotStatus), ``NS/world/clock`` (Clock) and the robots'
liveliness tokens ``NS/alive/robot/*``. Outputs: ``NS/scheduler/task/{id}`` (Task),
``NS/scheduler/tick`` (SchedulerTick), ``NS/stats/scheduler`` (ProcessStats, every ~5 s and
at exit). It holds the token ``NS/alive/scheduler`` (the world waits for it before tick 0).

Lockstep (``Clock.lockstep``): clock(k) tells that the robots in ``clock.robots`` did tick
k-1, so their statuses of k-1 exist. For each clock(k), k >= 1, the scheduler waits (at most
``cfg.world.lockstep_wait_s``) until it holds the status of tick k-1 of every robot listed
(minus those whose token is gone), applies every status of tick <= k-1 in (tick, robot id)
order, runs the rule once for tick k-1, publishes the new tasks and then
``SchedulerTick(tick=k-1)``. The world steps tick k only after that tick, so the tasks issued
for k-1 are known to everyone by clock(k+1): the run is deterministic. Realtime: each
status is applied as it arrives and the rule runs at once; a SchedulerTick follows each clock.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from fleet.config import FleetConfig
from fleet.messages import Clock, RobotStatus, SchedulerTick, Task
from fleet.node import Node
from fleet.scenario import Scenario
from fleet.scheduler import Assignment, Scheduler, summarize_records

#: Wall seconds between two ProcessStats.
STATS_PERIOD_S = 5.0
#: A robot that still reports another task this long (simulated) after an assignment gets it again.
RESEND_AFTER_S = 1.0


def scheduler_for(scenario: Scenario) -> Scheduler:
    """The rule for ``scenario``: its zones, robots and task lists."""
    return Scheduler(scenario.zones, scenario.robot_ids(), {t.robot: t.zones for t in scenario.tasks})


def run_scheduler(session: zenoh.Session, namespace: str, scenario: Scenario, cfg: FleetConfig,
                  stop_event: threading.Event, log: logging.Logger, *,
                  wall_clock: Callable[[], float] = time.monotonic,
                  on_ready: Callable[[], None] | None = None) -> Scheduler:
    """Run the scheduler until ``stop_event`` is set; returns the rule (with its task records).

    ``on_ready`` is called once every subscription and the liveliness token are declared.
    """
    node = Node(session, namespace, "scheduler", log, stop_event)
    rule = scheduler_for(scenario)
    dt = cfg.controller.sample_time_s
    resend_ticks = max(1, math.ceil(RESEND_AFTER_S / dt))
    pending: list[RobotStatus] = []  # received, not yet applied (lockstep)
    gone: set[int] = set()  # robots whose liveliness token is deleted
    state = {"lockstep": None, "tick": -1, "seq": 0, "stamp": 0.0}
    last_stats = wall_clock()

    def next_seq() -> int:
        state["seq"] += 1
        return state["seq"]

    def publish(assignments: list[Assignment]) -> None:
        for a in assignments:
            task = Task(stamp=a.tick * dt, seq=next_seq(), robot_id=a.robot_id, task_id=a.task_id, tick=a.tick,
                        zone=a.zone, goal=np.array(a.goal, np.float64))
            # A robot cannot do without its task: block rather than drop.
            node.put(f"scheduler/task/{a.robot_id}", task, drop=False)
            log.info("tick %d: task %d -> robot %d: zone %s (%.2f, %.2f)", a.tick, a.task_id, a.robot_id, a.zone,
                     a.goal[0], a.goal[1])

    def publish_tick(tick: int) -> None:
        latest = rule.latest_task_ids()
        tasks = np.array(sorted(latest.items()), np.int64).reshape(-1, 2)
        node.put("scheduler/tick", SchedulerTick(stamp=max(0.0, tick * dt), seq=next_seq(), tick=tick, tasks=tasks),
                 drop=False)

    def run_rule(tick: int) -> None:
        publish(rule.step(tick))
        publish(rule.unacknowledged(tick, resend_ticks))
        state["tick"] = max(state["tick"], tick)
        state["stamp"] = max(state["stamp"], tick * dt)

    def apply_pending(up_to_tick: float) -> None:
        ready = sorted((s for s in pending if s.tick <= up_to_tick), key=lambda s: (s.tick, s.robot_id))
        pending[:] = [s for s in pending if s.tick > up_to_tick]
        for s in ready:
            rule.observe(s)

    def handle(key: str, payload: bytes, clocks: list[Clock]) -> None:
        """Take one inbox item; clocks are queued for the main loop."""
        if key.startswith("!alive/robot/"):
            try:
                rid = int(key.rsplit("/", 1)[1])
            except ValueError:
                return
            if payload == b"1":
                gone.discard(rid)
            else:
                gone.add(rid)
                returned = rule.forget(rid, max(state["tick"], 0))
                log.warning("robot %d went away%s", rid,
                            f"; task {returned.task_id} ({returned.zone}) returned" if returned else "")
            return
        if key == "world/clock":
            clock = node.decode(Clock, key, payload)
            if clock is not None:
                clocks.append(clock)
            return
        if key.startswith("robot/") and key.endswith("/status"):
            st = node.decode(RobotStatus, key, payload)
            if st is None:
                return
            if key != f"robot/{st.robot_id}/status":
                node.rejections.reject(key, f"status of robot {st.robot_id} on {key}")
                return
            if state["lockstep"] is False:
                rule.observe(st)
                if st.robot_id not in gone:
                    run_rule(st.tick)
            else:
                # Lockstep, or no clock yet: apply in tick order when the clock says so.
                pending.append(st)

    def have_statuses(tick: int, robots: set[int]) -> bool:
        got = {s.robot_id for s in pending if s.tick >= tick}
        # Statuses already applied count too (a robot's status of a later tick implies this one).
        return robots - gone <= got

    try:
        node.subscribe("robot/*/status")
        node.subscribe("world/clock")
        node.subscribe_liveliness("robot/*")
        node.declare_alive("scheduler")
        if on_ready is not None:
            on_ready()
        clocks: list[Clock] = []
        while not stop_event.is_set():
            item = node.get(0.05)
            while item is not None:
                handle(item[0], item[1], clocks)
                item = node.get(0.0)
            while clocks and not stop_event.is_set():
                clock = clocks.pop(0)
                state["lockstep"] = bool(clock.lockstep)
                if clock.tick < 1 or clock.tick - 1 <= state["tick"] and state["lockstep"]:
                    continue  # nothing ran before tick 0, or this tick is done already
                done = clock.tick - 1
                if not clock.lockstep:
                    apply_pending(math.inf)
                    run_rule(done)
                    publish_tick(done)
                    continue
                robots = set(clock.robots)
                deadline = wall_clock() + cfg.world.lockstep_wait_s
                while not stop_event.is_set() and not have_statuses(done, robots):
                    if wall_clock() > deadline:
                        missing = sorted(robots - gone - {s.robot_id for s in pending if s.tick >= done})
                        log.warning("tick %d: going on without the status of robots %s (late)", done, missing)
                        break
                    item = node.get(0.02)
                    if item is not None:
                        handle(item[0], item[1], clocks)
                apply_pending(done)
                run_rule(done)
                publish_tick(done)
            if wall_clock() - last_stats >= STATS_PERIOD_S:
                node.publish_stats(state["stamp"])
                last_stats = wall_clock()
        s = summarize_records(rule.records())
        log.info("done: %d tasks assigned, %d arrived, %d returned, %d open", s.assigned, s.arrived, s.returned, s.open)
        return rule
    finally:
        try:
            node.publish_stats(state["stamp"], final=True)
        except Exception as exc:  # the session may be gone already; the final count is best effort
            log.warning("could not publish the final stats: %s", exc)
        node.close()
