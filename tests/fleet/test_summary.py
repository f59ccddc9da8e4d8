"""Tests of fleet.logs.summary on synthetic message streams, against brute-force recomputation."""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.messages import (Clock, Collision, Command, Obstacles, ProcessStats, RayBatch, Report, RobotState, RobotStatus,
                            Scan, Task, status_key)
from fleet.logs.summary import _Clearance, summarize

NS = "fleet"
R = 0.05
ORIGIN = (-1.0, -0.5)


class Msg(NamedTuple):
    key: str
    log_time_ns: int
    publish_time_ns: int
    payload: bytes


@dataclass(frozen=True)
class Grid:
    data: np.ndarray
    resolution_m: float
    origin_xy_m: tuple[float, float]


def make_grid(rng: np.random.Generator, rows: int = 30, cols: int = 40) -> Grid:
    data = np.zeros((rows, cols), np.int8)
    data[0, :] = 100
    data[:, -1] = 100
    for _ in range(4):
        r, c = rng.integers(2, rows - 4), rng.integers(2, cols - 4)
        data[r:r + rng.integers(1, 4), c:c + rng.integers(1, 4)] = 100
    data[rows - 3:, :3] = -1  # an unknown corner
    return Grid(data, R, ORIGIN)


def brute_cell_distance(grid: Grid, x: float, y: float, unknown: bool) -> float:
    solid = (grid.data == 100) | ((grid.data < 0) if unknown else False)
    best = math.inf
    for r, c in zip(*np.nonzero(solid)):
        x0, y0 = ORIGIN[0] + c * R, ORIGIN[1] + r * R  # lower-left corner of the square
        dx = max(x0 - x, 0.0, x - (x0 + R))
        dy = max(y0 - y, 0.0, y - (y0 + R))
        best = min(best, math.hypot(dx, dy))
    return best


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 10_000), px=st.floats(-1.5, 1.5), py=st.floats(-1.0, 1.5), unknown=st.booleans(),
       margin=st.floats(-0.1, 0.1))
def test_cell_clearance_is_exact(seed: int, px: float, py: float, unknown: bool, margin: float) -> None:
    grid = make_grid(np.random.default_rng(seed))
    clearance = _Clearance(grid, unknown)
    truth = brute_cell_distance(grid, px, py, unknown)
    assert clearance.distance(px, py) == pytest.approx(truth, abs=1e-9)
    # with a bound to beat, the answer may be cut short only when the truth is not below it
    below = max(truth + margin, 0.0)  # bounds near the truth are where a loose cut-off would show
    assert min(clearance.distance(px, py, below), below) == pytest.approx(min(truth, below), abs=1e-9)


class Stream:
    """Builds a fleet message stream the way the processes would publish it."""

    def __init__(self) -> None:
        self.out: list[Msg] = []
        self.t_ns = 1_000_000_000

    def put(self, key: str, msg, dt_ns: int = 1_000_000) -> None:
        self.t_ns += dt_ns
        self.out.append(Msg(f"{NS}/{key}", self.t_ns, int(msg.stamp * 1e9), msg.encode()))


def status(rid: int, tick: int, x: float, y: float, phase: str, task_id: int) -> RobotStatus:
    return RobotStatus(stamp=tick * 0.1, seq=tick, robot_id=rid, tick=tick, x=x, y=y, theta=0.0, v=0.0, w=0.0,
                       phase=phase, task_id=task_id, set_index=-1, map_version=0, priority=0, rejected=0)


def build_run(rng: np.random.Generator, n_robots: int, n_ticks: int):
    s = Stream()
    pos = {rid: np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.3, 0.9)]) for rid in range(1, n_robots + 1)}
    truth = {"states": [], "obstacles": {}, "violations": 0, "collisions": {}, "tasks": set(), "arrived": set(),
             "issued": {}, "reports": []}
    task_id = 0
    for k in range(n_ticks):
        # ground-truth obstacles: a box always there, a disk that vanishes halfway
        present = np.array([1, 1 if k < n_ticks // 2 else 0], np.uint8)
        obs = Obstacles(stamp=k * 0.1, seq=k, tick=k, kinds=("box", "disk"),
                        xy=np.array([[0.3, 0.2], [-0.4, 0.6]], np.float32),
                        size=np.array([[0.2, 0.1], [0.15, 0.15]], np.float32), present=present)
        if k % 3 == 0:  # published on some ticks only: the latest one applies
            s.put("world/obstacles", obs)
            truth["obstacles"][k] = obs
        for rid in pos:
            pos[rid] = pos[rid] + rng.normal(0, 0.05, 2)
            x, y = float(pos[rid][0]), float(pos[rid][1])
            s.put(f"world/robot/{rid}/scan", Scan(stamp=k * 0.1, seq=k, robot_id=rid, tick=k, x=x, y=y, theta=0.0,
                                                  angle_min=0.0, angle_increment=0.1, range_min=0.1, range_max=3.5,
                                                  ranges=np.ones(4, np.float32)))
            s.put(f"world/robot/{rid}/state", RobotState(stamp=k * 0.1, seq=k, robot_id=rid, tick=k, x=x, y=y,
                                                         theta=0.0, v=0.0, w=0.0, collisions=0))
            truth["states"].append((k, rid, x, y))
        s.put("world/clock", Clock(stamp=k * 0.1, seq=k, tick=k, dt_s=0.1, lockstep=True, map_version=0,
                                   robots=tuple(pos)))
        for rid in pos:
            v = float(rng.choice([0.1, 0.26, 0.26 + 1e-12, 0.27, -0.3]))
            w = float(rng.choice([0.0, 1.82, -1.9]))
            truth["violations"] += int(abs(v) > 0.26 + 1e-9 or abs(w) > 1.82 + 1e-9)
            s.put(f"robot/{rid}/cmd", Command(stamp=k * 0.1, seq=k, robot_id=rid, tick=k, v=v, w=w))
            s.put(f"robot/{rid}/rays", RayBatch(stamp=k * 0.1, seq=k, robot_id=rid, tick=k))
            phase = str(rng.choice(["moving", "arrived", "idle"]))
            tid = int(rng.integers(-1, task_id + 1))
            s.put(status_key(rid, (0, 0)), status(rid, k, float(pos[rid][0]), float(pos[rid][1]), phase, tid))
            if phase == "arrived" and tid >= 0:
                truth["arrived"].add(tid)
                truth["reports"].append((rid, tid, k, float(pos[rid][0]), float(pos[rid][1])))
        if k % 4 == 0:
            rid = int(rng.integers(1, n_robots + 1))
            # The zone is where the robot will be a few ticks on, give or take: some arrivals are true.
            goal = pos[rid] + rng.normal(0, 0.08, 2)
            task = Task(stamp=k * 0.1, seq=k, robot_id=rid, task_id=task_id, tick=k, zone=f"Z{task_id}", goal=goal)
            truth["issued"][task_id] = (rid, (float(goal[0]), float(goal[1])))
            s.put(f"scheduler/task/{rid}", task)
            s.put(f"scheduler/task/{rid}", task)  # a resend: the same task id
            truth["tasks"].add(task_id)
            task_id += 1
        if rng.random() < 0.2:
            kind = str(rng.choice(["robot_robot", "robot_obstacle", "walker_into_stopped_robot"]))
            s.put("world/collision", Collision(stamp=k * 0.1, seq=k, tick=k, kind=kind, robot_id=1, other="x",
                                               x=0.0, y=0.0))
            truth["collisions"][kind] = truth["collisions"].get(kind, 0) + 1
    return s, truth


def brute_force(truth, footprint: float, grid: Grid | None, unknown: bool) -> dict:
    by_tick: dict[int, list] = {}
    for k, rid, x, y in truth["states"]:
        by_tick.setdefault(k, []).append((rid, x, y))
    pair = min(math.dist(a[1:], b[1:]) for ps in by_tick.values() for a, b in itertools.combinations(ps, 2))
    clear = math.inf
    for k, rid, x, y in truth["states"]:
        ks = [t for t in truth["obstacles"] if t <= k]
        d = math.inf
        if ks:
            obs = truth["obstacles"][max(ks)]
            for i, kind in enumerate(obs.kinds):
                if not obs.present[i]:
                    continue
                cx, cy = obs.xy[i]
                sx, sy = obs.size[i]
                if kind == "box":
                    d = min(d, math.hypot(max(abs(x - cx) - sx / 2, 0), max(abs(y - cy) - sy / 2, 0)))
                else:
                    d = min(d, max(math.hypot(x - cx, y - cy) - sx, 0))
        if grid is not None:
            d = min(d, brute_cell_distance(grid, x, y, unknown))
        clear = min(clear, d - footprint)
    dist = {}
    for rid in {r for _, r, _, _ in truth["states"]}:
        pts = [(x, y) for k, r, x, y in sorted(truth["states"]) if r == rid]
        dist[rid] = sum(math.dist(a, b) for a, b in zip(pts, pts[1:]))
    # Completed: the first arrival report of the robot the task was issued to, at most 1.5 sqrt(2) R
    # from the zone (the default tolerance) by the ground truth of that tick.
    first: dict[int, tuple] = {}
    for rid, tid, k, x, y in truth["reports"]:
        if tid in truth["issued"] and truth["issued"][tid][0] == rid and tid not in first:
            first[tid] = (x, y)
    completed = sum(1 for tid, (x, y) in first.items()
                    if math.dist((x, y), truth["issued"][tid][1]) <= 1.5 * math.sqrt(2) * 0.05 + 1e-9)
    return {"pair": pair, "clear": clear, "dist": dist, "completed": completed, "reported": len(first)}


def test_summary_matches_brute_force() -> None:
    rng = np.random.default_rng(3)
    s, truth = build_run(rng, n_robots=3, n_ticks=40)
    grid = make_grid(np.random.default_rng(4))
    # two processes, each with an intermediate and a final stats message; the stats keys
    # themselves are neither logged nor published in the summary's counts
    logged_wo_stats = len(s.out)
    for final, n in ((False, 10), (True, 1000)):
        s.put("stats/world", ProcessStats(stamp=1.0, seq=1, process="world", final=final,
                                          published={"world/clock": n, "stats/world": 3}))
    s.put("stats/scheduler", ProcessStats(stamp=1.0, seq=1, process="scheduler", final=True,
                                          published={"scheduler/tick": 40, "scheduler/task/1": 5}))
    s.out.append(Msg(f"{NS}/{status_key(1, (0, 0))}", s.t_ns + 5, 0, b"\xc1garbage"))
    logged_wo_stats += 1
    meta = {"fleet": {"scenario": 'name = "synthetic"\n[map]\nyaml = "x.yaml"\n', "seed": "42", "config": ""}}
    got = summarize(s.out, meta, occupancy=grid)
    want = brute_force(truth, 0.21, grid, unknown=True)
    assert got["scenario"] == "synthetic" and got["seed"] == 42 and got["robots"] == 3 and got["mode"] == "lockstep"
    assert got["sim_time_s"] == pytest.approx(40 * 0.1)
    assert got["wall_time_s"] == pytest.approx((s.out[-1].log_time_ns - s.out[0].log_time_ns) / 1e9)
    assert got["rtf"] == pytest.approx(got["sim_time_s"] / got["wall_time_s"])
    for kind in ("robot_robot", "robot_obstacle", "walker_into_stopped_robot"):
        assert got["collisions"][kind] == truth["collisions"].get(kind, 0)
    assert got["min_inter_robot_distance_m"] == pytest.approx(want["pair"], abs=1e-6)
    assert got["min_obstacle_clearance_m"] == pytest.approx(want["clear"], abs=1e-6)
    assert got["tasks"]["assigned"] == len(truth["tasks"])
    assert got["tasks"]["completed"] == want["completed"] and 0 < want["completed"] < want["reported"]
    assert got["tasks"]["missed"] == want["reported"] - want["completed"]
    assert got["tasks"]["failed"] == got["tasks"]["missed"] and got["tasks"]["unreachable"] == 0
    assert len(got["task_log"]) == len(truth["tasks"])
    assert got["cmd_bound_violations"] == truth["violations"]
    assert got["messages_logged"] == logged_wo_stats
    assert got["messages_published"] == 1000 + 40 + 5
    assert got["undecodable"] == 1
    for rid, d in want["dist"].items():
        assert got["per_robot"][str(rid)]["distance_m"] == pytest.approx(d, abs=1e-6)
    assert sum(r["tasks_assigned"] for r in got["per_robot"].values()) == len(truth["tasks"])


def test_without_map_only_ground_truth_obstacles_count() -> None:
    s, truth = build_run(np.random.default_rng(5), n_robots=2, n_ticks=20)
    got = summarize(s.out, {})
    want = brute_force(truth, 0.21, None, unknown=True)
    assert got["min_obstacle_clearance_m"] == pytest.approx(want["clear"], abs=1e-6)
    assert got["scenario"] is None and got["seed"] is None


def test_config_from_metadata_sets_bounds_and_footprint() -> None:
    s = Stream()
    s.put("world/clock", Clock(stamp=0.0, seq=0, tick=0, dt_s=0.05, lockstep=False, map_version=0))
    s.put("world/obstacles", Obstacles(stamp=0.0, seq=0, tick=0, kinds=("disk",), xy=np.array([[1.0, 0.0]], np.float32),
                                       size=np.array([[0.5, 0.5]], np.float32), present=np.ones(1, np.uint8)))
    s.put("world/robot/1/state", RobotState(stamp=0.0, seq=0, robot_id=1, tick=0, x=0.0, y=0.0, theta=0.0, v=0.0, w=0.0, collisions=0))
    for v in (0.15, 0.2, 0.25):
        s.put("robot/1/cmd", Command(stamp=0.0, seq=0, robot_id=1, tick=0, v=v, w=0.0))
    cfg = "[robot]\nv_max_mps = 0.2\nfootprint_radius_m = 0.3\n"
    got = summarize(s.out, {"config": cfg, "seed": 1, "scenario": "bare-name"})
    assert got["cmd_bound_violations"] == 1
    assert got["min_obstacle_clearance_m"] == pytest.approx(1.0 - 0.5 - 0.3)
    assert got["mode"] == "realtime" and got["sim_time_s"] == pytest.approx(0.05)
    assert got["min_inter_robot_distance_m"] is None and got["scenario"] == "bare-name"
    # a dict config works too
    got = summarize(s.out, {"config": {"robot": {"v_max_mps": 0.16}}})
    assert got["cmd_bound_violations"] == 2


def test_empty_stream() -> None:
    got = summarize([], {})
    assert got["sim_time_s"] == 0.0 and got["rtf"] is None and got["messages_logged"] == 0
    t = got["tasks"]
    assert (t["assigned"], t["completed"], t["failed"], t["in_progress"]) == (0, 0, 0, 0)
    assert t["arrival_distance_m"] == {"max": None, "p95": None} and got["task_log"] == []


def test_summary_through_a_real_mcap_file(tmp_path) -> None:
    """The summary of the messages read back from MCAP equals that of the messages written."""
    from fleet.logs.reader import iter_messages, read_metadata
    from fleet.logs.record import McapRecorder, fleet_metadata

    s, _ = build_run(np.random.default_rng(7), n_robots=2, n_ticks=15)
    path = tmp_path / "run.mcap"
    meta = fleet_metadata("[robot]\nv_max_mps = 0.26\n", 'name = "mcap"\n', 9)
    with open(path, "wb") as fh:
        rec = McapRecorder(fh, meta)
        for m in s.out:
            rec.log(m.key, m.payload, m.log_time_ns)
        rec.finish()
    direct = summarize(s.out, meta)
    from_file = summarize(iter_messages(path), read_metadata(path))
    assert from_file == direct
    assert from_file["scenario"] == "mcap" and from_file["seed"] == 9


def test_a_truncated_log_is_summarized_up_to_the_damage() -> None:
    from fleet.errors import LogError

    s, _ = build_run(np.random.default_rng(8), n_robots=2, n_ticks=10)

    def cut():
        yield from s.out[:50]
        raise LogError("byte 123, record 9: truncated", file="run.mcap")

    got = summarize(cut(), {})
    assert got["log_error"] == "run.mcap: byte 123, record 9: truncated"
    assert got == {**summarize(s.out[:50], {}), "log_error": got["log_error"]}
    assert "log_error" not in summarize(s.out, {})


def test_garbage_of_every_decoded_type_counts_as_undecodable_exactly_when_decode_refuses_it() -> None:
    """The summary reads the frequent types with decode_fields; a payload that the full decode
    refuses must still count as undecodable (and change nothing else), one it accepts must not."""
    from tests.faults.garbage import garbage_for, rejected

    s, _ = build_run(np.random.default_rng(21), n_robots=3, n_ticks=20)
    clean = summarize(s.out, {})
    assert clean["undecodable"] == 0
    keys = {Clock: "world/clock", RobotState: "world/robot/2/state", Collision: "world/collision",
            Obstacles: "world/obstacles", Task: "scheduler/task/2", RobotStatus: status_key(2, (0, 0)),
            Command: "robot/2/cmd", ProcessStats: "stats/world"}
    rng = np.random.default_rng(22)
    bad: list[Msg] = []
    for cls, key in keys.items():
        payloads = [p for _, p in garbage_for(cls, rng, 120) if rejected(cls, p)]
        assert len(payloads) > 50
        # log times inside the run's span, so that the wall time does not move
        bad += [Msg(f"{NS}/{key}", s.out[0].log_time_ns + 1, 0, p) for p in payloads]
    got = summarize(s.out[:1] + bad + s.out[1:], {})
    stats_keys = sum(1 for m in bad if "/stats/" in m.key)
    assert got == {**clean, "undecodable": len(bad), "messages_logged": clean["messages_logged"] + len(bad) - stats_keys}


def _min_pair_per_tick(states: dict[int, dict[int, tuple[float, float]]]) -> float | None:
    """The former per-tick numpy computation of the least inter-robot distance."""
    best = None
    for tick in sorted(states):
        per = states[tick]
        if len(per) < 2:
            continue
        xy = np.array([per[r] for r in sorted(per)], dtype=np.float64)
        d = np.sqrt(((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1))
        d[np.diag_indices(len(per))] = np.inf
        best = float(d.min()) if best is None else min(best, float(d.min()))
    return best


@pytest.mark.parametrize("n_robots", [1, 2, 3, 70])
def test_min_pair_distance_equals_the_per_tick_computation(n_robots: int) -> None:
    """Stacking the ticks (robots joining and leaving, blocks of ticks for many robots) gives
    the very value of one computation per tick."""
    from fleet.logs.summary import _min_pair_distance

    rng = np.random.default_rng(n_robots)
    states: dict[int, dict[int, tuple[float, float]]] = {}
    for tick in range(300):
        present = [r for r in range(1, n_robots + 1) if tick < 150 or r % 2 or rng.random() < 0.9]
        states[tick] = {r: (float(rng.uniform(-20, 20)), float(rng.uniform(-20, 20))) for r in present}
    want = _min_pair_per_tick(states)
    assert _min_pair_distance(states) == want
    assert (want is None) == (n_robots == 1)


# ----------------------------------------------------------------- figures no robot can forge (issue 12 item 3)

_ZONES_META = {"fleet": {"scenario": 'name = "z"\n[map]\nyaml = "x.yaml"\n[zones]\nA = [1.0, 0.0]\nB = [3.0, 0.0]\n',
                         "config": ""}}


def _trip_stream(arrive_at: dict[int, tuple[float, float]], extra=None) -> Stream:
    """Robot 1 gets task 1 (zone A) at tick 0; robot 2 task 2 (zone B). Each robot's ground truth
    at tick 10 is ``arrive_at[rid]``; both report their task done at tick 10 (``extra`` adds more)."""
    s = Stream()
    for rid, (tid, zone, goal) in {1: (1, "A", (1.0, 0.0)), 2: (2, "B", (3.0, 0.0))}.items():
        s.put(f"scheduler/task/{rid}", Task(stamp=0.0, seq=rid, robot_id=rid, task_id=tid, tick=0, zone=zone,
                                            goal=np.array(goal)))
    for k in range(12):
        s.put("world/clock", Clock(stamp=k * 0.1, seq=k, tick=k, dt_s=0.1, lockstep=True, map_version=0, robots=(1, 2)))
        for rid in (1, 2):
            x, y = arrive_at[rid] if k >= 10 else (0.0, 2.0 * rid)
            s.put(f"world/robot/{rid}/state", RobotState(stamp=k * 0.1, seq=k, robot_id=rid, tick=k, x=x, y=y,
                                                         theta=0.0, v=0.0, w=0.0, collisions=0))
        if k == 10:
            s.put(status_key(1, (0, 0)), status(1, k, *arrive_at[1], "arrived", 1))
            s.put(status_key(2, (0, 0)), status(2, k, *arrive_at[2], "arrived", 2))
        if extra is not None:
            extra(s, k)
    return s


def test_a_completion_needs_the_robot_at_its_zone_by_the_ground_truth() -> None:
    # Robot 1 is 5 cm from zone A (within 1.5 sqrt(2) R = 0.106 m); robot 2 reports arrival 0.7 m off zone B.
    got = summarize(_trip_stream({1: (1.05, 0.0), 2: (3.0, 0.7)}).out, _ZONES_META)
    t = got["tasks"]
    assert (t["assigned"], t["completed"], t["missed"], t["failed"], t["in_progress"]) == (2, 1, 1, 1, 0)
    assert t["arrival_distance_m"]["max"] == pytest.approx(0.7)
    log = {r["task_id"]: r for r in got["task_log"]}
    assert log[1]["outcome"] == "completed" and log[1]["arrival_distance_m"] == pytest.approx(0.05)
    assert log[1]["robot"] == 1 and log[1]["zone"] == "A" and log[1]["assigned_s"] == 0.0
    assert log[1]["arrived_s"] == pytest.approx(1.0)
    assert log[2]["outcome"] == "missed"
    assert got["per_robot"]["2"]["tasks_failed"] == 1 and got["per_robot"]["1"]["tasks_completed"] == 1
    assert "tasks.arrival_distance_m" in got["sources"]["ground_truth"]


def test_an_unreachable_report_is_a_failure_with_its_distance() -> None:
    def unreachable(s: Stream, k: int) -> None:
        if k == 11:
            st = status(2, k, 3.0, 0.7, "unreachable", 2)
            s.put(status_key(2, (0, 0)), dataclasses.replace(st, arrival_distance_m=0.7))

    s = _trip_stream({1: (1.0, 0.0), 2: (3.0, 0.7)})
    # robot 2's "arrived" is replaced by an unreachable report
    s.out = [m for m in s.out if "/robot/2/status/" not in m.key]
    unreachable(s, 11)
    got = summarize(s.out, _ZONES_META)
    log = {r["task_id"]: r for r in got["task_log"]}
    assert log[2]["outcome"] == "unreachable" and log[2]["reported_distance_m"] == pytest.approx(0.7)
    assert got["tasks"]["unreachable"] == 1 and got["tasks"]["failed"] == 1 and got["tasks"]["completed"] == 1


def test_a_hundred_forged_arrivals_count_no_extra_completion() -> None:
    def forge(s: Stream, k: int) -> None:
        if k == 11:
            for tid in range(1, 101):  # robot 1, task ids 1..100, at its (true) zone position
                s.put(status_key(1, (0, 0)), status(1, k, 1.0, 0.0, "arrived", tid))
            # and robot 1 claims robot 2's task on robot 2's key
            s.put(status_key(2, (0, 0)), status(1, k, 3.0, 0.0, "arrived", 2))

    base = summarize(_trip_stream({1: (1.0, 0.0), 2: (3.0, 0.0)}).out, _ZONES_META)
    got = summarize(_trip_stream({1: (1.0, 0.0), 2: (3.0, 0.0)}, forge).out, _ZONES_META)
    assert base["tasks"]["completed"] == 2
    assert got["tasks"]["completed"] == base["tasks"]["completed"] and got["tasks"]["assigned"] == 2
    assert got["tasks"]["unissued_reports"] == 99  # task 1 is robot 1's own: already counted once
    assert got["per_robot"]["1"]["tasks_completed"] == 1


def test_arrivals_claimed_only_on_the_scheduler_report_key_count_as_unissued() -> None:
    # A forger's "arrived" on robot/1/report (the key the scheduler reads) with no status
    # beside it: each is an unissued report, none a completion.
    def forge(s: Stream, k: int) -> None:
        if k == 11:
            for tid in range(1, 101):
                st = status(1, k, 1.0, 0.0, "arrived", tid)
                s.put("robot/1/report", Report(**{f.name: getattr(st, f.name) for f in dataclasses.fields(st)},
                                               lockstep=False, latest_task_id=tid))

    base = summarize(_trip_stream({1: (1.0, 0.0), 2: (3.0, 0.0)}).out, _ZONES_META)
    got = summarize(_trip_stream({1: (1.0, 0.0), 2: (3.0, 0.0)}, forge).out, _ZONES_META)
    assert base["tasks"]["unissued_reports"] == 0
    assert got["tasks"]["unissued_reports"] == 99  # task 1 is robot 1's own
    assert got["tasks"]["completed"] == base["tasks"]["completed"] == 2


def test_a_robots_own_report_without_the_task_counts_nothing() -> None:
    # No Task message at all: an "arrived" is no completion.
    s = Stream()
    s.put("world/robot/1/state", RobotState(stamp=0.0, seq=0, robot_id=1, tick=0, x=1.0, y=0.0, theta=0.0, v=0.0, w=0.0, collisions=0))
    s.put(status_key(1, (0, 0)), status(1, 0, 1.0, 0.0, "arrived", 7))
    got = summarize(s.out, _ZONES_META)
    assert got["tasks"]["completed"] == 0 and got["tasks"]["assigned"] == 0


def test_process_counts_are_taken_by_key_and_restarts_add() -> None:
    s = Stream()
    s.put("world/clock", Clock(stamp=0.0, seq=0, tick=0, dt_s=0.1, lockstep=True, map_version=0, robots=(1,)))
    s.put("stats/world", ProcessStats(stamp=1.0, seq=1, process="world", final=True, published={"world/clock": 1}))
    # robot 1 publishes stats in the world's name on its own key: robot 1's, not the world's
    s.put("stats/robot1", ProcessStats(stamp=1.0, seq=1, process="world", final=False,
                                       published={"world/clock": 500}))
    # the scheduler restarted: its first instance's final count, then the new instance from seq 1
    s.put("stats/scheduler", ProcessStats(stamp=1.0, seq=3, process="scheduler", published={"scheduler/tick": 30}))
    s.put("stats/scheduler", ProcessStats(stamp=2.0, seq=1, process="scheduler", published={"scheduler/tick": 4}))
    s.put("stats/scheduler", ProcessStats(stamp=3.0, seq=2, process="scheduler", final=True,
                                          published={"scheduler/tick": 9}))
    got = summarize(s.out, {})
    assert got["published_by_process"]["world"] == 1
    assert got["published_by_process"]["robot1"] == 500
    assert got["published_by_process"]["scheduler"] == 30 + 9
    assert got["messages_published"] == 1 + 500 + 39


def test_map_lag_gathers_every_robots_samples_across_its_stats() -> None:
    s = Stream()
    s.put("world/clock", Clock(stamp=0.0, seq=0, tick=0, dt_s=0.1, lockstep=True, map_version=0, robots=(1, 2)))
    assert summarize(s.out, {})["map_lag"] == {"scans": 0, "p50_ms": None, "p99_ms": None, "max_ms": None,
                                               "missed": 0}
    lags = {("robot1", 1): [0.001, 0.004], ("robot1", 2): [0.002], ("robot2", 1): [0.003, 0.100]}
    for (name, seq), values in lags.items():
        s.put(f"stats/{name}", ProcessStats(stamp=1.0, seq=seq, process=name, map_lag_s=np.array(values),
                                            map_lag_missed=seq - 1))
    got = summarize(s.out, {})["map_lag"]
    every_ms = np.array([v for vs in lags.values() for v in vs]) * 1e3
    assert got["scans"] == 5 and got["missed"] == 1
    assert got["p50_ms"] == pytest.approx(3.0) and got["max_ms"] == pytest.approx(100.0)
    assert got["p99_ms"] == pytest.approx(np.percentile(every_ms, 99))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_late_commands_are_the_ticks_the_world_stepped_without_the_robots_command(seed: int) -> None:
    """Clock k + 1 names the robots whose command of k the world stepped with; every other
    robot with a state at k was late at k. The last tick has no next clock: not counted."""
    rng = np.random.default_rng(seed)
    s = Stream()
    n_ticks, robots = int(rng.integers(1, 30)), (1, 2, 3)
    present = {k: [r for r in robots if rng.random() < 0.9] for k in range(n_ticks)}  # a state may be lost
    used = {k: tuple(r for r in robots if rng.random() < 0.8) for k in range(n_ticks)}
    for k in range(n_ticks):
        for rid in present[k]:
            s.put(f"world/robot/{rid}/state", RobotState(stamp=k * 0.1, seq=k, robot_id=rid, tick=k, x=float(rid),
                                                         y=0.0, theta=0.0, v=0.0, w=0.0, collisions=0))
        s.put("world/clock", Clock(stamp=k * 0.1, seq=k, tick=k, dt_s=0.1, lockstep=False, map_version=0,
                                   robots=used[k - 1] if k > 0 else robots))
    want = {r: sum(1 for k in range(n_ticks - 1) if r in present[k] and r not in used[k]) for r in robots}
    counted = sum(len(present[k]) for k in range(n_ticks - 1))
    got = summarize(s.out, {})
    assert got["late_commands"]["late"] == sum(want.values())
    assert got["late_commands"]["of"] == counted
    assert got["late_commands"]["fraction"] == (sum(want.values()) / counted if counted else None)
    for rid in {r for k in present for r in present[k]}:
        assert got["per_robot"][str(rid)]["late_commands"] == want[rid]


def test_the_late_warning_is_for_realtime_runs_above_one_percent_and_any_late_lockstep_tick() -> None:
    from fleet.launch.up import late_warning

    def summary(mode: str, late: int, of: int) -> dict:
        return {"mode": mode, "robots": 2, "late_commands": {"late": late, "of": of, "fraction": late / of if of else None},
                "per_robot": {"1": {"late_commands": 0}, "2": {"late_commands": late}}}

    assert late_warning(summary("realtime", 1, 100)) is None  # 1 %: holds real time
    text = late_warning(summary("realtime", 2, 100))
    assert text is not None and "2 of 100 robot-ticks (2.0 %)" in text and "(robot 2: 2)" in text
    # Lockstep waits for every robot: one tick stepped without a running robot's command is
    # news; a lost robot's ticks are not (fleet up names the lost process already).
    assert late_warning(summary("lockstep", 0, 100)) is None
    text = late_warning(summary("lockstep", 1, 100))
    assert text is not None and "1 of 100 robot-ticks" in text and "(1 robots; robot 2: 1)" in text
    assert "world.lockstep_wait_s" in text
    assert late_warning({**summary("lockstep", 40, 100), "lost_processes": ["robot2"]}) is None
    assert late_warning(summary("realtime", 0, 0)) is None
    assert late_warning({}) is None


def test_the_short_log_warning_is_for_a_log_that_ends_before_the_run() -> None:
    from fleet.launch.up import short_log_warning

    assert short_log_warning({"sim_time_s": 60.0}, 60.0, 0.1) is None
    assert short_log_warning({"sim_time_s": 0.30000000000000004}, 0.25, 0.1) is None  # round(2.5) ticks: 2 or 3
    assert short_log_warning({"sim_time_s": 10.0}, float("inf"), 0.1) is None  # until stopped
    assert short_log_warning({"sim_time_s": 12.0, "interrupted": True}, 60.0, 0.1) is None  # Ctrl-C says so
    text = short_log_warning({"sim_time_s": 29.7}, 40.0, 0.1)
    assert text is not None and text.startswith("the log holds 29.7 of the 40.0 simulated seconds")


def test_the_uncounted_warning_names_processes_whose_stats_are_not_in_the_log() -> None:
    from fleet.launch.up import uncounted_warning

    children = ["router", "recorder", "map_server", "world", "robot1", "robot2"]
    every = {"messages_logged": 10, "published_by_process": {"map_server": 1, "world": 5, "robot1": 2, "robot2": 2}}
    assert uncounted_warning(every, children) is None
    some = {"messages_logged": 10, "published_by_process": {"world": 5}}
    text = uncounted_warning(some, children)
    assert text is not None and text.startswith("the log has no counts from map_server, robot1, robot2:")
    # A lost robot is told of already.
    assert "robot2" not in (uncounted_warning({**some, "lost_processes": ["robot2"]}, children) or "")
    assert uncounted_warning({"messages_logged": 0, "published_by_process": {}}, children) is None


def test_the_lost_warning_counts_what_was_published_but_not_logged() -> None:
    from fleet.launch.up import lost_warning

    assert lost_warning({"messages_published": 100, "messages_logged": 100}) is None
    # More logged than counted: a process killed before its last stats, which killed_warning says.
    assert lost_warning({"messages_published": 90, "messages_logged": 100}) is None
    assert lost_warning({}) is None
    text = lost_warning({"messages_published": 18585, "messages_logged": 18534})
    assert text is not None and text.startswith("51 of the 18585 messages") and "(18534 logged)" in text


def test_clock_pace_is_wall_seconds_per_simulated_second_after_the_start_barrier() -> None:
    def run(gaps_ns: list[int]) -> dict:
        s = Stream()
        for k, gap in enumerate(gaps_ns):
            s.put("world/clock", Clock(stamp=k * 0.1, seq=k, tick=k, dt_s=0.1, lockstep=False, map_version=0,
                                       robots=()), dt_ns=gap)
        return summarize(s.out, {**_ZONES_META, "mode": "realtime"})

    barrier = [300_000_000] * 11  # ticks 0 to 10 (the default barrier of 10 ticks, and the first tick after it)
    on_time = run(barrier + [100_000_000] * 20)
    assert on_time["clock_pace"] == pytest.approx(1.0)  # the slow barrier does not count
    # Twenty ticks after the barrier in 2.5 s of wall time: the world fell behind by half a second.
    behind = run(barrier + [100_000_000] * 5 + [600_000_000] + [100_000_000] * 14)
    assert behind["clock_pace"] == pytest.approx(1.25)
    assert run(barrier)["clock_pace"] is None
    from fleet.launch.up import pace_warning

    text = pace_warning(behind)
    assert text is not None and "1.250 s of wall time" in text
    assert pace_warning(on_time) is None
    assert pace_warning({**behind, "mode": "lockstep"}) is None
