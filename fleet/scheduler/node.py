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

Restarts (docs/reliability.md): task ids continue. The next id is persisted in
``STATE_DIR/scheduler_state.json`` (``--state-dir``) before any new task is published, and
every report's task id moves it on as well; until every live robot has reported (at most
``HOLD_S`` simulated seconds) no new task is issued, so an id an earlier instance handed out is
seen before it could be handed out again. A robot still on an earlier instance's task keeps
it (the rule adopts it).

A report ``unreachable`` (the robot's path can only end farther than
``tasks.arrival_tolerance_m`` from the zone) ends the task without counting it as done; the
robot gets its next task and the zone is not given to it again.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

from fleet.config import FleetConfig
from fleet.messages import ALIVE, ANY, Report, Reports, SchedulerTick, Task, key_of, robot_token
from fleet.runtime.node import Node
from fleet.scenario import Scenario
from fleet.scheduler.rule import Assignment, Scheduler, summarize_records

#: Wall seconds between two ProcessStats.
STATS_PERIOD_S = 5.0
#: A robot that still reports another task this long (simulated) after an assignment gets it again.
RESEND_AFTER_S = 1.0
#: At the start, new tasks wait at most this long (simulated s, from the first report's tick)
#: for a report of every live robot (robots report at least once per simulated second). Not
#: wall time: a lockstep world stands still while this scheduler waits for a lost report, so
#: no robot could report again within any wall-clock hold.
HOLD_S = 2.0
#: The persisted state under ``--state-dir``.
STATE_FILE = "scheduler_state.json"

#: The node's liveliness keys start with this (``!alive/robot/3``), as fleet.runtime.node queues them.
_LIVELINESS = "!" + ALIVE + "/"
#: Inputs, wired in one place: key pattern under the namespace -> handler method name.
#: ``!alive/`` keys are liveliness tokens.
ROUTES: tuple[tuple[str, str], ...] = (
    (key_of(Report, id=ANY), "on_report"),
    (key_of(Reports), "on_reports"),
    (_LIVELINESS + robot_token(ANY), "on_alive"),
)


def scheduler_for(scenario: Scenario, first_task_id: int = 1) -> Scheduler:
    """The rule for ``scenario``: its zones, robots and task lists."""
    return Scheduler(scenario.zones, scenario.robot_ids(), {t.robot: t.zones for t in scenario.tasks},
                     first_task_id=first_task_id)


def read_state(state_dir: Path | None) -> int | None:
    """The next task id persisted under ``state_dir`` (None: none, or unreadable)."""
    if state_dir is None:
        return None
    try:
        raw = json.loads((Path(state_dir) / STATE_FILE).read_text(encoding="utf-8"))
        value = raw["next_task_id"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return value if isinstance(value, int) and not isinstance(value, bool) and value >= 1 else None


def write_state(state_dir: Path, next_task_id: int) -> None:
    """Persist the next task id (write and rename: a reader never sees half a file)."""
    state_dir.mkdir(parents=True, exist_ok=True)
    tmp = state_dir / (STATE_FILE + ".tmp")
    tmp.write_text(json.dumps({"next_task_id": next_task_id}) + "\n", encoding="utf-8")
    os.replace(tmp, state_dir / STATE_FILE)


def _match(pattern: str, key: str) -> bool:
    """Whether ``key`` matches ``pattern``, where ``*`` is exactly one chunk."""
    p, k = pattern.split("/"), key.split("/")
    return len(p) == len(k) and all(a == "*" or a == b for a, b in zip(p, k))


class SchedulerNode:
    """The scheduler process's state between messages, and one ``on_<message>`` per input."""

    def __init__(self, session: zenoh.Session, namespace: str, scenario: Scenario, cfg: FleetConfig,
                 stop_event: threading.Event, log: logging.Logger, *,
                 wall_clock: Callable[[], float] = time.monotonic, state_dir: Path | None = None) -> None:
        self.node = Node(session, namespace, "scheduler", log, stop_event)
        self.cfg = cfg
        self.log = log
        self.stop_event = stop_event
        self.wall_clock = wall_clock
        self.state_dir = Path(state_dir) if state_dir is not None else None
        persisted = read_state(self.state_dir)
        self.rule = scheduler_for(scenario, first_task_id=persisted or 1)
        if persisted is not None:
            log.info("continuing task ids at %d (%s)", persisted, self.state_dir / STATE_FILE)  # type: ignore[operator]
        self.dt = cfg.controller.sample_time_s
        self.resend_ticks = max(1, math.ceil(RESEND_AFTER_S / self.dt))
        #: Reports received, not yet applied (lockstep).
        self.pending: list[Report] = []
        #: The world's calls (lockstep), queued for the main loop.
        self.calls: list[Reports] = []
        #: Robots whose liveliness token is present / was deleted.
        self.alive: set[int] = set()
        self.gone: set[int] = set()
        #: Robots heard from since this instance started (new tasks wait for all live ones).
        self.reported: set[int] = set()
        #: Counted from the first report's tick: a scheduler started long before its robots
        #: does not give up on them before they run.
        self.hold_until_tick: int | None = None
        self.hold_ticks = max(1, math.ceil(HOLD_S / self.dt))
        self.holding = True
        #: A report named a task: robots were served before this instance (a restart).
        self.restarted = False
        #: The latest tick decided, the publisher's sequence number, the simulated time.
        self.tick = -1
        self.seq = 0
        self.stamp = 0.0
        #: The next id persisted (so it is written only when it moves).
        self.persisted = persisted or 0
        self.last_stats = wall_clock()
        self._handlers = [(pattern, getattr(self, name)) for pattern, name in ROUTES]

    # ------------------------------------------------------------------ wiring

    def start(self) -> None:
        for pattern, _ in ROUTES:
            if pattern.startswith(_LIVELINESS):
                self.node.subscribe_liveliness(pattern[len(_LIVELINESS):])
            else:
                self.node.subscribe(pattern)
        self.node.declare_alive("scheduler")

    def dispatch(self, key: str, payload: bytes) -> None:
        """Hand one inbox item to its handler."""
        for pattern, handler in self._handlers:
            if _match(pattern, key):
                handler(key, payload)
                return

    # ------------------------------------------------------------------ inputs

    def on_alive(self, key: str, payload: bytes) -> None:
        """A robot's liveliness token appeared (``b"1"``) or went away."""
        try:
            rid = int(key.rsplit("/", 1)[1])
        except ValueError:
            return
        if payload == b"1":
            self.gone.discard(rid)
            self.alive.add(rid)
            return
        self.alive.discard(rid)
        self.gone.add(rid)
        returned = self.rule.forget(rid, max(self.tick, 0))
        self.log.warning("robot %d went away%s", rid,
                         f"; task {returned.task_id} ({returned.zone}) returned" if returned else "")

    def on_reports(self, key: str, payload: bytes) -> None:
        """The world's call for a lockstep tick: decided in the main loop."""
        call = self.node.decode(Reports, key, payload)
        if call is not None:
            self.calls.append(call)

    def on_report(self, key: str, payload: bytes) -> None:
        """A robot's report: applied now (realtime) or at its tick's call (lockstep)."""
        report = self.node.decode(Report, key, payload)
        if report is None:
            return
        if key != key_of(Report, id=report.robot_id):
            self.node.rejections.reject(key, f"report of robot {report.robot_id} on {key}")
            return
        self.reported.add(report.robot_id)
        if self.hold_until_tick is None:
            self.hold_until_tick = report.tick + self.hold_ticks
        issued = max(report.task_id, report.latest_task_id)
        self.restarted = self.restarted or issued >= 0
        if issued >= self.rule.next_task_id:
            # An id an earlier instance issued (in effect at the robot or still waiting for the
            # clock that names it): never hand it out again, whenever the report is applied.
            self.rule.continue_after(issued)
        if report.phase == "unreachable" and report.task_id >= 0:
            self.log.warning("robot %d: task %d unreachable, %.2f m short of its zone", report.robot_id, report.task_id,
                             report.arrival_distance_m)
        if not report.lockstep:
            self.rule.observe(report)
            if report.robot_id not in self.gone:
                self.run_rule(report.tick)
                self.publish_tick(report.tick)
        else:
            self.pending.append(report)

    # ------------------------------------------------------------------ outputs

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def publish(self, assignments: list[Assignment]) -> None:
        if self.state_dir is not None and self.rule.next_task_id > self.persisted:
            # Before the tasks leave: a scheduler started after a crash continues from here.
            write_state(self.state_dir, self.rule.next_task_id)
            self.persisted = self.rule.next_task_id
        for a in assignments:
            task = Task(stamp=a.tick * self.dt, seq=self.next_seq(), robot_id=a.robot_id, task_id=a.task_id,
                        tick=a.tick, zone=a.zone, goal=np.array(a.goal, np.float64))
            # A robot cannot do without its task: block rather than drop.
            self.node.put(key_of(Task, id=a.robot_id), task, drop=False)
            self.log.info("tick %d: task %d -> robot %d: zone %s (%.2f, %.2f)", a.tick, a.task_id, a.robot_id,
                          a.zone, a.goal[0], a.goal[1])

    def publish_tick(self, tick: int) -> None:
        latest = self.rule.latest_task_ids()
        tasks = np.array(sorted(latest.items()), np.int64).reshape(-1, 2)
        self.node.put(key_of(SchedulerTick), SchedulerTick(stamp=max(0.0, tick * self.dt), seq=self.next_seq(), tick=tick,
                                                      tasks=tasks), drop=False)

    # ------------------------------------------------------------------ the rule

    def may_issue(self, tick: int) -> bool:
        """New tasks (decided at ``tick``) wait until every live robot has reported once, or
        ``HOLD_S`` simulated seconds passed since the first report."""
        if self.holding:
            waiting = self.alive - self.gone - self.reported
            if not waiting or (self.hold_until_tick is not None and tick >= self.hold_until_tick):
                if waiting and self.restarted:
                    self.log.warning("issuing tasks without a report of robots %s", sorted(waiting))
                self.holding = False
        return not self.holding

    def run_rule(self, tick: int) -> None:
        if self.may_issue(tick):
            self.publish(self.rule.step(tick))
        self.publish(self.rule.unacknowledged(tick, self.resend_ticks))
        self.tick = max(self.tick, tick)
        self.stamp = max(self.stamp, tick * self.dt)

    def apply_pending(self, up_to_tick: float) -> None:
        ready = sorted((s for s in self.pending if s.tick <= up_to_tick), key=lambda s: (s.tick, s.robot_id))
        self.pending[:] = [s for s in self.pending if s.tick > up_to_tick]
        for s in ready:
            self.rule.observe(s)

    def have_reports(self, tick: int, robots: set[int]) -> bool:
        got = {s.robot_id for s in self.pending if s.tick >= tick}
        # A report of a later tick implies this one was sent (one link, in order).
        return robots - self.gone <= got

    def decide(self, call: Reports) -> None:
        """Lockstep: wait for the reports the world's call lists, apply them, run the rule once."""
        done = call.tick
        if done <= self.tick:
            return  # decided already
        robots = set(call.robots)
        deadline = self.wall_clock() + self.cfg.world.lockstep_wait_s
        while not self.stop_event.is_set() and not self.have_reports(done, robots):
            if self.wall_clock() > deadline:
                missing = sorted(robots - self.gone - {s.robot_id for s in self.pending if s.tick >= done})
                self.log.warning("tick %d: going on without the report of robots %s (late)", done, missing)
                break
            item = self.node.get(0.02)
            if item is not None:
                self.dispatch(*item)
        self.apply_pending(done)
        self.run_rule(done)
        self.publish_tick(done)

    def run(self, on_ready: Callable[[], None] | None = None) -> Scheduler:
        """Run until the stop event is set; returns the rule (with its task records)."""
        try:
            self.start()
            if on_ready is not None:
                on_ready()
            while not self.stop_event.is_set():
                item = self.node.get(0.05)
                while item is not None:
                    self.dispatch(*item)
                    item = self.node.get(0.0)
                while self.calls and not self.stop_event.is_set():
                    self.decide(self.calls.pop(0))
                if self.wall_clock() - self.last_stats >= STATS_PERIOD_S:
                    self.node.publish_stats(self.stamp)
                    self.last_stats = self.wall_clock()
            s = summarize_records(self.rule.records())
            self.log.info("done: %d tasks assigned, %d arrived, %d unreachable, %d returned, %d open", s.assigned,
                          s.arrived, s.unreachable, s.returned, s.open)
            return self.rule
        finally:
            try:
                self.node.publish_stats(self.stamp, final=True)
            except Exception as exc:  # the session may be gone already; the final count is best effort
                self.log.warning("could not publish the final stats: %s", exc)
            self.node.close()


def run_scheduler(session: zenoh.Session, namespace: str, scenario: Scenario, cfg: FleetConfig,
                  stop_event: threading.Event, log: logging.Logger, *,
                  wall_clock: Callable[[], float] = time.monotonic,
                  on_ready: Callable[[], None] | None = None, state_dir: Path | None = None) -> Scheduler:
    """Run the scheduler until ``stop_event`` is set; returns the rule (with its task records).

    ``on_ready`` is called once every subscription and the liveliness token are declared.
    """
    return SchedulerNode(session, namespace, scenario, cfg, stop_event, log, wall_clock=wall_clock,
                         state_dir=state_dir).run(on_ready)
