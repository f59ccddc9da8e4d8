"""The scheduler process: the Zenoh adapter around :class:`fleet.scheduler.rule.Scheduler`.

Inputs: ``NS/robot/*/report`` (Report: a robot's status at its first tick, when its task id
or arrival changes, and once a second), ``NS/world/reports`` (Reports, lockstep) and the
robots' liveliness tokens ``NS/alive/robot/*``. Outputs: ``NS/scheduler/task/{id}`` (Task),
``NS/scheduler/tick`` (SchedulerTick), ``NS/stats/scheduler`` (ProcessStats, every ~5 s and
at exit). It holds the token ``NS/alive/scheduler`` (the world waits for it before tick 0).

Lockstep (``Report.lockstep``): the world's ``Reports(tick=t)`` lists the robots whose
commands of tick t said they reported. The scheduler waits (at most
``cfg.world.lockstep_wait_s``) until it holds the report of tick t of every robot listed
(minus those whose token is gone), applies every report of tick <= t in (tick, robot id)
order, runs the rule once for tick t, publishes the new tasks and then
``SchedulerTick(tick=t)``. The world steps tick t+1 only after that, so the tasks issued for
t are known to everyone by clock(t+2): the run is deterministic. At the other ticks nothing
the rule reads has changed: the scheduler does nothing and the world does not wait for it.
Realtime: each report is applied as it arrives and the rule runs at once, followed by a
SchedulerTick.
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
from fleet.messages import (ANY, SCHEDULER, Report, Reports, RobotStatus, SchedulerTick, Task, alive_key, key_of,
                            message_type_for_key, robot_token)
from fleet.runtime.node import Node
from fleet.scenario import Scenario
from fleet.scheduler.rule import Assignment, Scheduler, summarize_records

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
    pending: list[RobotStatus] = []  # reports received, not yet applied (lockstep)
    gone: set[int] = set()  # robots whose liveliness token is deleted
    state = {"tick": -1, "seq": 0, "stamp": 0.0}
    last_stats = wall_clock()

    def next_seq() -> int:
        state["seq"] += 1
        return state["seq"]

    def publish(assignments: list[Assignment]) -> None:
        for a in assignments:
            task = Task(stamp=a.tick * dt, seq=next_seq(), robot_id=a.robot_id, task_id=a.task_id, tick=a.tick,
                        zone=a.zone, goal=np.array(a.goal, np.float64))
            # A robot cannot do without its task: block rather than drop.
            node.put(key_of(Task, id=a.robot_id), task, drop=False)
            log.info("tick %d: task %d -> robot %d: zone %s (%.2f, %.2f)", a.tick, a.task_id, a.robot_id, a.zone,
                     a.goal[0], a.goal[1])

    def publish_tick(tick: int) -> None:
        latest = rule.latest_task_ids()
        tasks = np.array(sorted(latest.items()), np.int64).reshape(-1, 2)
        node.put(key_of(SchedulerTick), SchedulerTick(stamp=max(0.0, tick * dt), seq=next_seq(), tick=tick, tasks=tasks),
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

    def handle(key: str, payload: bytes, calls: list[Reports]) -> None:
        """Take one inbox item; the world's calls are queued for the main loop."""
        if key.startswith("!" + alive_key(robot_token(""))):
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
        if key == key_of(Reports):
            call = node.decode(Reports, key, payload)
            if call is not None:
                calls.append(call)
            return
        if message_type_for_key(key) is Report:
            st = node.decode(Report, key, payload)
            if st is None:
                return
            if key != key_of(Report, id=st.robot_id):
                node.rejections.reject(key, f"report of robot {st.robot_id} on {key}")
                return
            if not st.lockstep:
                rule.observe(st)
                if st.robot_id not in gone:
                    run_rule(st.tick)
                    publish_tick(st.tick)
            else:
                # Applied in tick order when the world's call for its tick comes.
                pending.append(st)

    def have_reports(tick: int, robots: set[int]) -> bool:
        got = {s.robot_id for s in pending if s.tick >= tick}
        # A report of a later tick implies this one was sent (one link, in order).
        return robots - gone <= got

    try:
        node.subscribe(key_of(Report, id=ANY))
        node.subscribe(key_of(Reports))
        node.subscribe_liveliness(robot_token(ANY))
        node.declare_alive(SCHEDULER)
        if on_ready is not None:
            on_ready()
        calls: list[Reports] = []
        while not stop_event.is_set():
            item = node.get(0.05)
            while item is not None:
                handle(item[0], item[1], calls)
                item = node.get(0.0)
            while calls and not stop_event.is_set():
                call = calls.pop(0)
                done = call.tick
                if done <= state["tick"]:
                    continue  # decided already
                robots = set(call.robots)
                deadline = wall_clock() + cfg.world.lockstep_wait_s
                while not stop_event.is_set() and not have_reports(done, robots):
                    if wall_clock() > deadline:
                        missing = sorted(robots - gone - {s.robot_id for s in pending if s.tick >= done})
                        log.warning("tick %d: going on without the report of robots %s (late)", done, missing)
                        break
                    item = node.get(0.02)
                    if item is not None:
                        handle(item[0], item[1], calls)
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
