"""A task whose zone the robot cannot reach ends as ``unreachable`` with its distance, never as
``arrived`` (issue 14 item 1), and the scheduler hands the robot its next task."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fleet.config import load_config
from fleet.scenario import parse_scenario
from tests.robot_agent.inprocess import run

RES = 0.05


def _walled_room_map(folder: Path) -> Path:
    """A 5 x 4 m floor with a closed 0.6 x 0.6 m closet in its upper right (walls one cell thick):
    too small for a vertex of G_0, so a goal there snaps to the nearest vertex outside."""
    rows, cols = 80, 100
    img = np.full((rows, cols), 254, np.uint8)
    img[0, :] = img[-1, :] = img[:, 0] = img[:, -1] = 0

    def wall_box(x0: float, y0: float, x1: float, y1: float) -> None:
        c0, c1 = int(x0 / RES), int(x1 / RES)
        r0, r1 = rows - 1 - int(y1 / RES), rows - 1 - int(y0 / RES)  # image row 0 is the top
        img[r0, c0:c1 + 1] = img[r1, c0:c1 + 1] = 0
        img[r0:r1 + 1, c0] = img[r0:r1 + 1, c1] = 0

    wall_box(3.6, 2.6, 4.2, 3.2)
    (folder / "room.pgm").write_bytes(f"P5\n{cols} {rows}\n255\n".encode() + img.tobytes())
    (folder / "room.yaml").write_text("image: room.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
                                      "occupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n")
    return folder / "room.yaml"


def test_a_zone_behind_walls_is_reported_unreachable_then_the_next_task_comes(tmp_path: Path) -> None:
    _walled_room_map(tmp_path)
    text = """name = "room"
[map]
yaml = "room.yaml"
[[robots]]
id = 1
pose = [1.0, 1.0, 0.0]
[zones]
IN = [3.9, 2.9]
OUT = [1.6, 2.6]
[[tasks]]
robot = 1
zones = ["IN", "OUT"]
"""
    scenario = parse_scenario(text, "room.toml", tmp_path)
    cfg = load_config(None)
    rules: list = []
    trace = run(scenario, 60.0, cfg, sched_out=rules)
    records = {r.zone: r for r in rules[0].records()}
    tol = cfg.tasks.arrival_tolerance_m
    inside = records["IN"]
    assert inside.unreachable_tick is not None and inside.arrived_tick is None
    assert inside.distance_m is not None and inside.distance_m > tol
    assert inside.task_id in trace.unreachable[1] and inside.task_id not in trace.arrived[1]
    # where the robot stood when it said so: as far from the zone as it reported
    x, y = trace.positions[1][inside.unreachable_tick]
    assert math.hypot(x - 3.9, y - 2.9) == inside.distance_m
    out = records["OUT"]
    assert out.arrived_tick is not None and out.arrived_tick > inside.unreachable_tick
    assert out.distance_m is not None and out.distance_m <= tol


def _room_with_closet(folder: Path) -> Path:
    """A 5 x 4 m floor with a 1.8 x 1.6 m closet in its upper right whose doorway (1.1 m, in
    its left wall) a Waffle's graph passes: the closet is one component with the hall."""
    rows, cols = 80, 100
    img = np.full((rows, cols), 254, np.uint8)
    img[0, :] = img[-1, :] = img[:, 0] = img[:, -1] = 0

    def cell(x: float, y: float) -> tuple[int, int]:
        return rows - 1 - int(round(y / RES)), int(round(x / RES))  # image row 0 is the top

    (top, left), (bottom, right) = cell(3.0, 3.8), cell(4.8, 2.2)
    img[top, left:right + 1] = img[bottom, left:right + 1] = 0
    img[top:bottom + 1, right] = 0
    door_top, door_bottom = cell(3.0, 3.55)[0], cell(3.0, 2.45)[0]
    img[top:door_top + 1, left] = img[door_bottom:bottom + 1, left] = 0
    (folder / "closet.pgm").write_bytes(f"P5\n{cols} {rows}\n255\n".encode() + img.tobytes())
    (folder / "closet.yaml").write_text("image: closet.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
                                        "occupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n")
    return folder / "closet.yaml"


def test_a_zone_cut_off_during_the_trip_is_reported_unreachable(tmp_path: Path) -> None:
    # The zone is reachable when assigned; a box the robot's LiDAR sees later closes the
    # doorway, so the zone's cell is still a vertex but of another component. The robot drives
    # as close as it can, waits traffic.deadlock_timeout_s for the cut to clear, then reports
    # the task unreachable with its distance (it used to stay "blocked" for good).
    _room_with_closet(tmp_path)
    text = """name = "closet"
[map]
yaml = "closet.yaml"
[[robots]]
id = 1
pose = [1.0, 1.0, 0.0]
[zones]
IN = [4.2, 3.0]
OUT = [1.0, 3.0]
[[tasks]]
robot = 1
zones = ["IN", "OUT"]
[[obstacles]]
kind = "box"
center = [3.0, 3.0]
size = [0.6, 0.6]
appear_s = 2.0
"""
    scenario = parse_scenario(text, "closet.toml", tmp_path)
    cfg = load_config(None)
    rules: list = []
    trace = run(scenario, 90.0, cfg, sched_out=rules)
    records = {r.zone: r for r in rules[0].records()}
    tol = cfg.tasks.arrival_tolerance_m
    inside = records["IN"]
    assert inside.unreachable_tick is not None and inside.arrived_tick is None, trace.phases[1][-1]
    assert inside.distance_m is not None and inside.distance_m > tol
    # It waited at the closest point for the deadlock timeout first, in phase "blocked".
    phases = trace.phases[1][:inside.unreachable_tick]
    wait = round(cfg.traffic.deadlock_timeout_s / cfg.controller.sample_time_s)
    assert phases[-wait:] == ["blocked"] * wait
    x, y = trace.positions[1][inside.unreachable_tick]
    # Below the closet's bottom wall: the vertex of the hall nearest the zone (not the doorway).
    assert math.hypot(x - 4.2, y - 3.0) == inside.distance_m and y < 2.2
    out = records["OUT"]
    assert out.arrived_tick is not None and out.arrived_tick > inside.unreachable_tick
    assert out.distance_m is not None and out.distance_m <= tol
