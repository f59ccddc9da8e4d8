"""The task scheduler's rule: which zone each robot goes to next. Pure: no zenoh, no files.

The paper only says that targets are chosen "based on criteria aimed at balancing workload"
(Section II, citing [19]); the rule here is ours and is documented in ``docs/scheduler.md``:

* a robot with a scenario task list gets its zones in order, then nothing (it idles);
* any other robot, when it needs a task, goes to the zone, among the zones other than the
  one it is at, with the fewest robots currently heading there; ties go to the zone owed
  the most visits (fewest visits assigned so far, in-flight ones included: a fair
  rotation), then to the nearest (straight line from the robot's reported position), then
  to the smallest name. A task returned by a robot that went away is handed out first.

The rule is deterministic: robots are served in id order and no RNG is involved, so the same
sequence of :meth:`Scheduler.observe` / :meth:`Scheduler.step` calls gives the same tasks.
Ticks are the world's control ticks (one per T_s); positions are metres.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from fleet.messages import RobotStatus

#: Task ids start here (robots report -1 for "no task", and 0 is a common default value).
FIRST_TASK_ID = 1
#: Without any completed task, a robot within this distance of a zone counts as being at it.
DEFAULT_AT_ZONE_RADIUS_M = 0.5


@dataclass(frozen=True)
class Assignment:
    """A new task for ``robot_id``: go to ``zone`` at ``goal`` (m). ``tick`` is when it was issued."""

    robot_id: int
    task_id: int
    zone: str
    goal: tuple[float, float]
    tick: int


@dataclass
class TaskRecord:
    """One task's life: assigned at ``assigned_tick``; ``arrived_tick`` when the robot reported
    ``arrived`` with this task id; ``unreachable_tick`` when it reported that its path can only
    end ``distance_m`` from the zone; ``returned_tick`` when the robot went away before arriving.
    ``adopted``: a task an earlier scheduler issued, taken over from the robot's report."""

    task_id: int
    robot_id: int
    zone: str
    goal: tuple[float, float]
    assigned_tick: int
    arrived_tick: int | None = None
    returned_tick: int | None = None
    unreachable_tick: int | None = None
    distance_m: float | None = None
    adopted: bool = False

    @property
    def open(self) -> bool:
        """Neither arrived, unreachable nor returned."""
        return self.arrived_tick is None and self.returned_tick is None and self.unreachable_tick is None


@dataclass
class _Robot:
    robot_id: int
    #: Remaining zones of the scenario list (``None``: the balancing rule serves it).
    queue: list[str] | None
    xy: tuple[float, float] | None = None
    last_tick: int = -1
    current: TaskRecord | None = None
    #: The zone of its last completed task (where it stands now).
    at_zone: str | None = None
    #: Tick of its last status whose task id matched its current task (delivery check).
    acked_tick: int = -1
    #: Tick at which its current task was last reported as unacknowledged.
    resent_tick: int = -1
    alive: bool = True
    statuses: int = 0
    #: Zones this robot reported unreachable: the balancing rule sends it elsewhere.
    unreachable: set[str] = field(default_factory=set)


@dataclass
class SchedulerCounters:
    """What the rule saw that it did not act on."""

    stale_statuses: int = 0  # older than the robot's last status
    unknown_task_arrivals: int = 0  # "arrived" for a task id that is not the robot's current one
    adopted_tasks: int = 0  # tasks of an earlier scheduler taken over from the robots' reports


class Scheduler:
    """Assigns zones to robots and tracks every task from assignment to arrival.

    ``zones`` maps a zone name to its position (x m, y m); ``robot_ids`` are the robots the
    scenario starts with (others join when their first status arrives); ``task_lists`` maps a
    robot id to its fixed zone sequence. ``at_zone_radius_m`` decides which zone a robot that
    has completed nothing yet stands at.
    """

    def __init__(
        self,
        zones: Mapping[str, tuple[float, float]],
        robot_ids: Iterable[int],
        task_lists: Mapping[int, tuple[str, ...]] | None = None,
        *,
        at_zone_radius_m: float = DEFAULT_AT_ZONE_RADIUS_M,
        first_task_id: int = FIRST_TASK_ID,
    ) -> None:
        self.zones: dict[str, tuple[float, float]] = {str(k): (float(v[0]), float(v[1])) for k, v in zones.items()}
        self._lists: dict[int, tuple[str, ...]] = {int(k): tuple(v) for k, v in (task_lists or {}).items()}
        for rid, names in self._lists.items():
            for n in names:
                if n not in self.zones:
                    raise ValueError(f"task list of robot {rid} names unknown zone {n!r}")
        self.at_zone_radius_m = float(at_zone_radius_m)
        self._robots: dict[int, _Robot] = {}
        for rid in robot_ids:
            self._add(int(rid))
        self._next_id = max(FIRST_TASK_ID, int(first_task_id))
        self._records: list[TaskRecord] = []
        self._by_id: dict[int, TaskRecord] = {}
        #: Zone visits assigned so far per zone (returned tasks are taken back off).
        self._visits: dict[str, int] = {z: 0 for z in self.zones}
        #: Zones of returned rule tasks, oldest first, handed out before the rule runs.
        self._pool: list[str] = []
        self.counters = SchedulerCounters()

    # ------------------------------------------------------------------ inputs

    def _add(self, rid: int) -> _Robot:
        robot = _Robot(rid, list(self._lists[rid]) if rid in self._lists else None)
        self._robots[rid] = robot
        return robot

    @property
    def next_task_id(self) -> int:
        """The id the next new task gets (ids are never handed out twice)."""
        return self._next_id

    def continue_after(self, task_id: int) -> None:
        """Never issue ``task_id`` or a smaller id (a restart: ids continue, persisted or reported)."""
        self._next_id = max(self._next_id, int(task_id) + 1)

    def observe(self, status: RobotStatus) -> None:
        """Take one robot status into account (pose, phase, task id); older ones are ignored.

        A task id this rule never issued (an earlier scheduler's, before a restart) moves the
        next id past it; a robot still on such a task keeps it (adopted, when its goal is a
        zone), one that finished it stands at that zone."""
        robot = self._robots.get(status.robot_id)
        if robot is None:
            robot = self._add(status.robot_id)
        if not robot.alive:
            # A robot that comes back after forget() starts over with no task.
            robot.alive = True
        if status.tick < robot.last_tick:
            self.counters.stale_statuses += 1
            return
        robot.last_tick = status.tick
        robot.xy = (float(status.x), float(status.y))
        robot.statuses += 1
        if status.task_id >= 0 and status.task_id not in self._by_id:
            self._foreign(robot, status)
        cur = robot.current
        if cur is not None and status.task_id == cur.task_id:
            robot.acked_tick = status.tick
            if status.phase == "arrived":
                cur.arrived_tick = status.tick
                cur.distance_m = float(status.arrival_distance_m)
                robot.at_zone = cur.zone
                robot.current = None
            elif status.phase == "unreachable":
                # Kept apart: not handed out again to this robot, not counted as done.
                cur.unreachable_tick = status.tick
                cur.distance_m = float(status.arrival_distance_m)
                robot.unreachable.add(cur.zone)
                robot.at_zone = None
                robot.current = None
        elif status.phase == "arrived" and status.task_id >= 0 and not self._arrived_before(status.task_id):
            self.counters.unknown_task_arrivals += 1

    def _foreign(self, robot: _Robot, status: RobotStatus) -> None:
        """A task id beyond any this rule issued: an earlier scheduler's."""
        self.continue_after(status.task_id)
        zone = self._zone_of_goal(float(status.goal[0]), float(status.goal[1]))
        if zone is None or robot.current is not None:
            return
        if status.phase in ("arrived", "unreachable"):
            robot.at_zone = zone if status.phase == "arrived" else None
            return
        if robot.queue is not None:
            if zone not in robot.queue:
                return
            robot.queue.remove(zone)
        record = TaskRecord(status.task_id, robot.robot_id, zone, self.zones[zone], status.tick, adopted=True)
        self._records.append(record)
        self._by_id[record.task_id] = record
        robot.current = record
        self._visits[zone] += 1
        self.counters.adopted_tasks += 1

    def _zone_of_goal(self, x: float, y: float) -> str | None:
        for name, (zx, zy) in self.zones.items():
            if abs(zx - x) <= 1e-6 and abs(zy - y) <= 1e-6:
                return name
        return None

    def forget(self, robot_id: int, tick: int) -> TaskRecord | None:
        """Robot ``robot_id`` went away at ``tick``: its open task goes back into the pool.

        A listed robot's zone goes back to the front of its own list (it is that robot's
        work); a rule task's zone goes to the shared pool. Returns the returned task, if any.
        """
        robot = self._robots.get(robot_id)
        if robot is None or not robot.alive:
            return None
        robot.alive = False
        cur, robot.current = robot.current, None
        robot.acked_tick = robot.resent_tick = -1
        robot.at_zone = None  # it may come back anywhere
        if cur is None:
            return None
        cur.returned_tick = tick
        self._visits[cur.zone] -= 1
        if robot.queue is not None:
            robot.queue.insert(0, cur.zone)
        else:
            self._pool.append(cur.zone)
        return cur

    # ------------------------------------------------------------------ the rule

    def step(self, tick: int) -> list[Assignment]:
        """Issue a task to every live robot that has reported at least once and needs one.

        Robots are served in increasing id order; each choice counts for the next robot's.
        """
        out: list[Assignment] = []
        for rid in sorted(self._robots):
            robot = self._robots[rid]
            if not robot.alive or robot.current is not None or robot.xy is None:
                continue
            zone = self._choose(robot)
            if zone is None:
                continue
            record = TaskRecord(self._next_id, rid, zone, self.zones[zone], tick)
            self._next_id += 1
            self._records.append(record)
            self._by_id[record.task_id] = record
            robot.current = record
            self._visits[zone] += 1
            out.append(Assignment(rid, record.task_id, zone, record.goal, tick))
        return out

    def _choose(self, robot: _Robot) -> str | None:
        if robot.queue is not None:
            return robot.queue.pop(0) if robot.queue else None
        here = self._zone_at(robot)
        for i, zone in enumerate(self._pool):
            if zone != here and zone not in robot.unreachable:
                return self._pool.pop(i)
        candidates = [z for z in self.zones if z != here and z not in robot.unreachable]
        if not candidates:
            return None
        heading = self.heading_counts()
        most = max(self._visits.values(), default=0)
        assert robot.xy is not None
        x, y = robot.xy

        def key(z: str) -> tuple[int, int, float, str]:
            zx, zy = self.zones[z]
            return (heading.get(z, 0), -(most - self._visits[z]), math.hypot(zx - x, zy - y), z)

        return min(candidates, key=key)

    def _zone_at(self, robot: _Robot) -> str | None:
        if robot.at_zone is not None:
            return robot.at_zone
        if robot.xy is None:
            return None
        best: tuple[float, str] | None = None
        for z, (zx, zy) in self.zones.items():
            d = math.hypot(zx - robot.xy[0], zy - robot.xy[1])
            if d <= self.at_zone_radius_m and (best is None or (d, z) < best):
                best = (d, z)
        return best[1] if best else None

    def _arrived_before(self, task_id: int) -> bool:
        r = self._by_id.get(task_id)
        return r is not None and r.arrived_tick is not None

    # ------------------------------------------------------------------ views

    def heading_counts(self) -> dict[str, int]:
        """Zone -> number of live robots whose open task goes there."""
        counts: dict[str, int] = {}
        for robot in self._robots.values():
            if robot.alive and robot.current is not None:
                counts[robot.current.zone] = counts.get(robot.current.zone, 0) + 1
        return counts

    def latest_task_ids(self) -> dict[int, int]:
        """Live robot id -> the id of the latest task issued to it (robots never served are absent)."""
        latest: dict[int, int] = {}
        for r in sorted(self._records, key=lambda r: r.task_id):
            robot = self._robots[r.robot_id]
            if robot.alive and r.returned_tick is None:
                latest[r.robot_id] = r.task_id
        return latest

    def current_task(self, robot_id: int) -> TaskRecord | None:
        robot = self._robots.get(robot_id)
        return robot.current if robot is not None else None

    def unacknowledged(self, tick: int, grace_ticks: int) -> list[Assignment]:
        """Open tasks whose robot still reported another task id more than ``grace_ticks``
        ticks after the assignment: the Task message was probably lost, so send it again.

        A task is listed at most once per ``grace_ticks`` ticks (counted from ``tick``).
        """
        out = []
        for rid in sorted(self._robots):
            robot = self._robots[rid]
            cur = robot.current
            if (robot.alive and cur is not None and robot.acked_tick < cur.assigned_tick
                    and robot.last_tick - cur.assigned_tick > grace_ticks
                    and tick - max(robot.resent_tick, cur.assigned_tick) > grace_ticks):
                robot.resent_tick = tick
                out.append(Assignment(rid, cur.task_id, cur.zone, cur.goal, cur.assigned_tick))
        return out

    def records(self) -> tuple[TaskRecord, ...]:
        """Every task issued so far, in task-id order (copies are not made: do not mutate)."""
        return tuple(sorted(self._records, key=lambda r: r.task_id))

    def live_robots(self) -> list[int]:
        return sorted(rid for rid, r in self._robots.items() if r.alive)

    def visits(self) -> dict[str, int]:
        """Zone -> visits assigned so far, listed and rule tasks alike (returned ones taken off)."""
        return dict(self._visits)


@dataclass(frozen=True)
class TaskSummary:
    """Counts of the records: issued, arrived, returned, unreachable, open; mean ticks to arrival."""

    assigned: int
    arrived: int
    returned: int
    open: int
    unreachable: int = 0
    mean_ticks_to_arrival: float | None = None
    per_zone: dict[str, int] = field(default_factory=dict)


def summarize_records(records: Iterable[TaskRecord]) -> TaskSummary:
    """Aggregate task records (for logs and tests)."""
    recs = list(records)
    done = [r for r in recs if r.arrived_tick is not None]
    per_zone: dict[str, int] = {}
    for r in recs:
        per_zone[r.zone] = per_zone.get(r.zone, 0) + 1
    mean = sum(r.arrived_tick - r.assigned_tick for r in done) / len(done) if done else None  # type: ignore[operator, misc]
    return TaskSummary(
        assigned=len(recs),
        arrived=len(done),
        returned=sum(1 for r in recs if r.returned_tick is not None),
        open=sum(1 for r in recs if r.open),
        unreachable=sum(1 for r in recs if r.unreachable_tick is not None),
        mean_ticks_to_arrival=mean,
        per_zone=per_zone,
    )
