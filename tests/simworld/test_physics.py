"""The pymunk world: unicycle kinematics, disturbances, contacts, determinism."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from fleet.config import DisturbanceConfig, FleetConfig, LidarConfig
from fleet.scenario import ObstacleSpec
from simworld.actors import Avoidance
from simworld.physics import COLLISION_KINDS, World
from tests.simworld.sim_fixtures import FakeMap, open_map, scenario

T_S = FleetConfig().controller.sample_time_s
R = FleetConfig().robot.footprint_radius_m
DT = T_S / FleetConfig().world.physics_substeps
#: Chipmunk moves bodies before it finds contacts: a contact begins with an overlap of up
#: to the closing speed times a sub-step, which the solver then removes (slop 1 mm).
TRANSIENT_M = 2 * 0.26 * DT + 1e-3


def _cfg(eps_v: float = 0.0, eps_w: float = 0.0) -> FleetConfig:
    return replace(FleetConfig(), disturbance=DisturbanceConfig(eps_v=eps_v, eps_w=eps_w),
                   lidar=LidarConfig(noise_std_m=0.0))


def _arc(x: float, y: float, th: float, v: float, w: float, t: float) -> tuple[float, float, float]:
    """Closed-form unicycle motion with constant (v, w) for t seconds."""
    if abs(w) < 1e-12:
        return x + v * t * math.cos(th), y + v * t * math.sin(th), th
    th1 = th + w * t
    return x + v / w * (math.sin(th1) - math.sin(th)), y - v / w * (math.cos(th1) - math.cos(th)), th1


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def test_free_straight_drive_matches_unicycle() -> None:
    world = World(scenario([(1, (1.0, 3.0, 0.0))]), open_map(rows=120, cols=300), _cfg(), np.random.default_rng(0))
    v = FleetConfig().robot.v_max_mps
    for _ in range(100):  # 10 s
        res = world.step({1: (v, 0.0)})
        assert res.collisions == ()
    s = world.truth(1)
    # The brief's bound is 1 mm/s of drift over 10 s; the model is exact to rounding.
    assert abs(s.x - (1.0 + v * 10.0)) < 1e-3 * 10.0
    assert abs(s.x - (1.0 + v * 10.0)) < 1e-9 and abs(s.y - 3.0) < 1e-12 and abs(s.theta) < 1e-12
    assert s.v == pytest.approx(v, abs=1e-12) and s.w == pytest.approx(0.0, abs=1e-12)
    assert world.t_s == pytest.approx(10.0) and world.tick == 100


@pytest.mark.parametrize("v,w", [(0.26, 1.82), (0.1, -0.7), (-0.2, 0.3), (0.0, 1.0)])
def test_free_arcs_match_closed_form(v: float, w: float) -> None:
    world = World(scenario([(1, (3.0, 3.0, 0.4))]), open_map(), _cfg(), np.random.default_rng(0))
    for k in range(1, 31):
        world.step({1: (v, w)})
        x, y, th = _arc(3.0, 3.0, 0.4, v, w, k * T_S)
        s = world.truth(1)
        assert math.hypot(s.x - x, s.y - y) < 1e-9 and abs(_wrap(s.theta - th)) < 1e-9
        assert s.v == pytest.approx(v, abs=1e-9) and s.w == pytest.approx(w, abs=1e-9)


def test_changing_commands_take_effect_within_the_period() -> None:
    world = World(scenario([(1, (3.0, 3.0, 0.0))]), open_map(), _cfg(), np.random.default_rng(0))
    pose = (3.0, 3.0, 0.0)
    rng = np.random.default_rng(1)
    for _ in range(40):
        v, w = float(rng.uniform(-0.26, 0.26)), float(rng.uniform(-1.82, 1.82))
        world.step({1: (v, w)})
        pose = _arc(*pose, v, w, T_S)
        s = world.truth(1)
        assert math.hypot(s.x - pose[0], s.y - pose[1]) < 1e-9 and abs(_wrap(s.theta - pose[2])) < 1e-9


def test_disturbed_displacement_lies_in_the_allowed_set() -> None:
    eps_v, eps_w = 0.1, 0.25
    world = World(scenario([(1, (3.0, 3.0, 0.0)), (2, (1.0, 1.0, 1.0))]), open_map(), _cfg(eps_v, eps_w),
                  np.random.default_rng(11))
    cmd = {1: (0.26, 1.0), 2: (0.2, -1.82)}
    seen_dv = []
    for _ in range(60):
        before = {i: world.truth(i) for i in (1, 2)}
        res = world.step(cmd)
        for i in (1, 2):
            v, w = cmd[i]
            d_v, d_w = res.disturbances[i]
            assert abs(d_v) <= eps_v and abs(d_w) <= eps_w
            seen_dv.append(d_v)
            b, a = before[i], world.truth(i)
            # Inverse oracle: recover (d_v, d_w) from the displacement alone and check the bounds.
            dth = _wrap(a.theta - b.theta)
            w_act = dth / T_S
            chord = math.hypot(a.x - b.x, a.y - b.y)
            v_act = chord / (T_S * math.sin(0.5 * w_act * T_S) / (0.5 * w_act * T_S))
            assert abs(1.0 - w_act / w) <= eps_w + 1e-9 and abs(1.0 - v_act / v) <= eps_v + 1e-9
            # And the pose is the arc of exactly the drawn pair.
            x, y, th = _arc(b.x, b.y, b.theta, (1 - d_v) * v, (1 - d_w) * w, T_S)
            assert math.hypot(a.x - x, a.y - y) < 1e-9 and abs(_wrap(a.theta - th)) < 1e-9
            assert a.v == pytest.approx((1 - d_v) * v, abs=1e-9) and a.w == pytest.approx((1 - d_w) * w, abs=1e-9)
    assert max(seen_dv) > 0.5 * eps_v and min(seen_dv) < -0.5 * eps_v


def test_commands_missing_clamped_or_invalid() -> None:
    world = World(scenario([(1, (3.0, 3.0, 0.0)), (2, (1.0, 1.0, 0.0))]), open_map(), _cfg(), np.random.default_rng(0))
    for _ in range(10):
        world.step({1: (5.0, float("nan")), 7: (0.1, 0.1)})
    s1, s2 = world.truth(1), world.truth(2)
    assert s1.x == pytest.approx(3.0) and s1.v == 0.0  # non-finite -> (0, 0)
    assert (s2.x, s2.y, s2.theta) == (1.0, 1.0, 0.0)  # missing -> (0, 0)
    for _ in range(10):
        world.step({1: (5.0, -9.0)})
    s1 = world.truth(1)
    assert s1.v == pytest.approx(FleetConfig().robot.v_max_mps) and s1.w == pytest.approx(-FleetConfig().robot.w_max_radps)


def _wall_map() -> FakeMap:
    """Free 6 x 6 m; a wall from x = 4.0 m whose rows end at ragged x, so it is many rectangles."""
    data = np.zeros((120, 120), dtype=np.int8)
    for r in range(120):
        data[r, 80:80 + 3 + (r % 5)] = 100
    return FakeMap(data, 0.05, (0.0, 0.0))


@pytest.mark.parametrize("y0,theta", [(3.0, 0.0), (3.025, 0.0), (2.0, 0.5)])
def test_driving_into_a_wall_is_one_collision_and_stops(y0: float, theta: float) -> None:
    world = World(scenario([(1, (3.0, y0, theta))]), _wall_map(), _cfg(), np.random.default_rng(0))
    assert len(world.rectangles) > 10
    collisions = []
    for _ in range(150):
        collisions += world.step({1: (0.26, 0.0)}).collisions
        assert world.truth(1).x <= 4.0 - R + TRANSIENT_M  # never through the wall
    assert world.truth(1).x <= 4.0 - R + 1.5e-3  # and pushed back out to the slop
    assert len(collisions) == 1
    c = collisions[0]
    assert (c.kind, c.robot_id, c.other) == ("robot_obstacle", 1, "wall")
    assert c.x == pytest.approx(4.0, abs=5e-3) and 0.0 < c.t_s < 15.0
    assert world.collision_counts() == {"robot_robot": 0, "robot_obstacle": 1, "walker_into_stopped_robot": 0}
    assert world.robot_collisions(1) == 1 and world.robot_collisions(9) == 0
    # Backing off and driving in again is a second contact.
    for _ in range(10):
        world.step({1: (-0.26, 0.0)})
    for _ in range(20):
        world.step({1: (0.26, 0.0)})
    assert world.collision_counts()["robot_obstacle"] == 2


def test_sliding_along_a_ragged_wall_is_one_collision() -> None:
    world = World(scenario([(1, (3.5, 0.5, 0.8))]), _wall_map(), _cfg(), np.random.default_rng(0))
    collisions = []
    for _ in range(200):
        collisions += world.step({1: (0.26, 0.0)}).collisions
        assert world.truth(1).x <= 4.0 - R + TRANSIENT_M
    s = world.truth(1)
    assert s.y > 2.0  # it slid up along the face, across many rectangles
    assert [c.other for c in collisions] == ["wall"]


def test_head_on_robots_one_robot_robot_collision() -> None:
    world = World(scenario([(1, (1.0, 3.0, 0.0)), (2, (4.0, 3.0, math.pi))]), open_map(), _cfg(),
                  np.random.default_rng(0))
    collisions = []
    for _ in range(100):
        collisions += world.step({1: (0.26, 0.0), 2: (0.26, 0.0)}).collisions
        a, b = world.truth(1), world.truth(2)
        assert b.x - a.x >= 2 * R - TRANSIENT_M  # they do not pass through each other
    assert b.x - a.x >= 2 * R - 1.5e-3
    assert a.x == pytest.approx(2.5 - R, abs=2e-3)  # equal pushes: a stalemate in the middle
    assert len(collisions) == 1
    assert (collisions[0].kind, collisions[0].robot_id, collisions[0].other) == ("robot_robot", 1, "robot:2")
    assert collisions[0].x == pytest.approx(2.5, abs=5e-3)
    assert world.collision_counts()["robot_robot"] == 1
    assert world.robot_collisions(1) == 1 and world.robot_collisions(2) == 1


def _blind(cfg: FleetConfig) -> FleetConfig:
    """The blind walker of the stress tests (``world.walkers_avoid_robots = false``)."""
    return replace(cfg, world=replace(cfg.world, walkers_avoid_robots=False))


def _walker_world(robot_cmd: tuple[float, float]) -> tuple[World, list]:
    walker = ObstacleSpec(kind="walker", radius=0.2, speed=0.8, route=((1.0, 3.0), (5.0, 3.0)))
    world = World(scenario([(1, (3.0, 3.0, math.pi / 2))], obstacles=[walker]), open_map(), _blind(_cfg()),
                  np.random.default_rng(0))
    collisions = []
    for _ in range(30):
        collisions += world.step({1: robot_cmd}).collisions
    return world, collisions


def test_walker_into_stopped_robot_is_classified_and_turns_round() -> None:
    world, collisions = _walker_world((0.0, 0.0))
    assert [(c.kind, c.robot_id, c.other) for c in collisions] == [("walker_into_stopped_robot", 1, "walker:0")]
    assert collisions[0].t_s == pytest.approx((2.0 - 0.41) / 0.8, abs=0.05)
    # A person who bumps into a robot turns round instead of shoving it along the route.
    ob = world.obstacles()[0]
    assert ob.kind == "walker" and ob.present and ob.vx == pytest.approx(-0.8) and ob.vy == 0.0
    assert ob.x < world.truth(1).x - 0.41  # walking back, away from the robot
    assert math.hypot(world.truth(1).x - 3.0, world.truth(1).y - 3.0) < 0.05  # the robot was barely moved


def test_walker_into_moving_robot_is_robot_obstacle() -> None:
    _, collisions = _walker_world((0.05, 0.0))
    assert [c.kind for c in collisions] == ["robot_obstacle"]


def test_boxes_appear_and_vanish_in_physics() -> None:
    box = ObstacleSpec(kind="box", center=(3.0, 3.0), size=(0.4, 2.0), appear_s=0.0, vanish_s=6.0)
    world = World(scenario([(1, (1.5, 3.0, 0.0))], obstacles=[box]), open_map(), _cfg(), np.random.default_rng(0))
    collisions = []
    for _ in range(50):
        collisions += world.step({1: (0.26, 0.0)}).collisions
    assert world.truth(1).x == pytest.approx(2.8 - R, abs=2e-3)  # blocked by the box
    assert [(c.kind, c.other) for c in collisions] == [("robot_obstacle", "box:0")]
    assert world.obstacles()[0].present
    for _ in range(30):
        world.step({1: (0.26, 0.0)})
    assert not world.obstacles()[0].present  # gone at 6 s; the robot drives on
    assert world.truth(1).x == pytest.approx(2.8 - R + 2.0 * 0.26, abs=5e-3)


def test_box_appearing_on_a_robot_is_a_collision() -> None:
    disk = ObstacleSpec(kind="disk", center=(3.1, 3.0), radius=0.2, appear_s=1.0)
    world = World(scenario([(1, (3.0, 3.0, 0.0))], obstacles=[disk]), open_map(), _cfg(), np.random.default_rng(0))
    collisions = []
    for _ in range(20):
        collisions += world.step({}).collisions
    # Only a walker makes "walker_into_stopped_robot"; a disk appearing on a robot is an obstacle contact.
    assert [(c.kind, c.other) for c in collisions] == [("robot_obstacle", "disk:0")]
    assert collisions[0].t_s == pytest.approx(1.0 + T_S / 5)


def test_same_seed_bit_identical_trajectories_and_scans() -> None:
    walker = ObstacleSpec(kind="walker", radius=0.2, speed=0.6, route=((0.5, 5.0), (5.5, 0.5)))
    sc = scenario([(1, (1.0, 1.0, 0.0)), (2, (4.0, 1.2, math.pi)), (3, (3.0, 4.0, -1.0))], obstacles=[walker])
    cfg = replace(FleetConfig(), disturbance=DisturbanceConfig(eps_v=0.1, eps_w=0.25))

    def run(seed: int, scan_every: int) -> tuple[list, list]:
        world = World(sc, _wall_map(), cfg, np.random.default_rng(seed))
        cmd_rng = np.random.default_rng(99)
        poses, scans = [], []
        for k in range(80):
            cmds = {i: (float(cmd_rng.uniform(-0.1, 0.26)), float(cmd_rng.uniform(-1.8, 1.8))) for i in (1, 2, 3)}
            world.step(cmds)
            poses.append([world.truth(i) for i in (1, 2, 3)])
            if k % scan_every == 0:
                scans.append(world.scan(1).tobytes())
        return poses, scans

    poses_a, scans_a = run(5, 1)
    poses_b, scans_b = run(5, 1)
    assert poses_a == poses_b and scans_a == scans_b
    # Trajectories do not depend on how often anyone scans (separate random streams) ...
    poses_c, _ = run(5, 7)
    assert poses_c == poses_a
    # ... but do depend on the seed.
    poses_d, _ = run(6, 1)
    assert poses_d != poses_a


def test_reset_and_remove_robot() -> None:
    world = World(scenario([(1, (1.0, 1.0, 0.0)), (2, (2.0, 2.0, 0.0))]), open_map(), _cfg(), np.random.default_rng(0))
    world.step({1: (0.2, 0.2)})
    world.reset_robot(1, 4.0, 4.0, 1.0)
    s = world.truth(1)
    assert (s.x, s.y, s.theta, s.v, s.w) == (4.0, 4.0, 1.0, 0.0, 0.0)
    world.step({1: (0.2, 0.0)})
    x, y, _ = _arc(4.0, 4.0, 1.0, 0.2, 0.0, T_S)
    assert world.truth(1).x == pytest.approx(x, abs=1e-9) and world.truth(1).y == pytest.approx(y, abs=1e-9)
    world.remove_robot(2)
    assert world.robot_ids() == [1]
    assert set(world.step({}).disturbances) == {1}
    assert set(world.collision_counts()) == set(COLLISION_KINDS)


# -------------------------------------------------------------- walkers who see robots


def _crossing(robot_xy: tuple[float, float], avoid: bool, seconds: float = 16.0, occupancy: FakeMap | None = None,
              route: tuple[tuple[float, float], ...] = ((1.0, 3.0), (6.0, 3.0))) -> tuple[World, list, list]:
    """A walker (0.25 m, 0.5 m/s, the paper's) whose route crosses a standing robot; its track and contacts."""
    walker = ObstacleSpec(kind="walker", radius=0.25, speed=0.5, route=route)
    cfg = _cfg() if avoid else _blind(_cfg())
    world = World(scenario([(1, (*robot_xy, 0.3))], obstacles=[walker]), occupancy or open_map(rows=120, cols=160),
                  cfg, np.random.default_rng(0))
    track, collisions = [], []
    for _ in range(round(seconds / T_S)):
        collisions += world.step({}).collisions
        ob = world.obstacles()[0]
        track.append((world.t_s, ob.x, ob.y))
    return world, track, collisions


@pytest.mark.parametrize("robot_xy", [(3.5, 3.0), (3.5, 3.3), (3.5, 2.75)])
def test_walker_who_sees_robots_gets_round_a_standing_robot(robot_xy: tuple[float, float]) -> None:
    world, track, collisions = _crossing(robot_xy, avoid=True)
    assert collisions == [] and world.collision_counts() == {k: 0 for k in COLLISION_KINDS}
    gap = min(math.hypot(x - robot_xy[0], y - robot_xy[1]) for _, x, y in track) - 0.25 - R
    assert gap > 0.1  # passes with room to spare (the margin is 0.2 m), not grazing
    # It gets past the robot, and is back on its route well before the route's end (6, 3);
    # the detour costs seconds, not the walk (at 0.5 m/s the 5 m leg takes 10 s alone).
    t_end = next(t for t, x, _ in track if x >= 5.99)
    assert t_end < 10.0 + 4.0
    past = [y for t, x, y in track if t <= t_end and x > robot_xy[0] + 2.0]
    assert past and all(y == 3.0 for y in past)
    robot = world.truth(1)
    assert (robot.x, robot.y) == pytest.approx(robot_xy, abs=1e-9)  # never pushed


@pytest.mark.parametrize("robot_xy", [(3.5, 3.0), (3.5, 3.3), (3.5, 2.75)])
def test_blind_walker_walks_into_the_standing_robot(robot_xy: tuple[float, float]) -> None:
    _, track, collisions = _crossing(robot_xy, avoid=False)
    assert collisions and {c.kind for c in collisions} == {"walker_into_stopped_robot"}
    assert collisions[0].t_s < 6.0 and max(x for _, x, _ in track) < robot_xy[0]  # bumps, turns round


def _corridor_map() -> FakeMap:
    """A 1 m corridor along y in [2.5, 3.5] m through solid walls: no room to pass a robot in it."""
    data = np.full((120, 160), 100, dtype=np.int8)
    data[50:70, :] = 0
    return FakeMap(data, 0.05, (0.0, 0.0))


def test_walker_who_cannot_pass_waits_then_turns_round_without_touching() -> None:
    _, track, collisions = _crossing((3.5, 3.0), avoid=True, seconds=20.0, occupancy=_corridor_map())
    assert collisions == []
    # It never steps into the wall, waits short of the robot, then walks back.
    assert all(2.5 + 0.25 - 0.03 <= y <= 3.5 - 0.25 + 0.03 for _, _, y in track)
    x_max = max(x for _, x, _ in track)
    assert x_max < 3.5 - 0.25 - R
    t_stop = next(t for t, x, _ in track if x == x_max)
    waited = [t for t, x, _ in track if x == x_max]
    assert waited[-1] - t_stop >= Avoidance().patience_s - 1.0  # waits its patience ...
    assert any(x < x_max - 1.0 for t, x, _ in track if t > t_stop)  # ... then walks back
    _, _, blind = _crossing((3.5, 3.0), avoid=False, seconds=30.0, occupancy=_corridor_map())
    assert blind and {c.kind for c in blind} == {"walker_into_stopped_robot"}


def test_walker_who_sees_robots_is_deterministic_and_blind_walker_unchanged_without_robots() -> None:
    _, a, _ = _crossing((3.5, 3.1), avoid=True)
    _, b, _ = _crossing((3.5, 3.1), avoid=True)
    assert a == b
    # Far from every robot, the walker who sees robots walks exactly the blind walker's path.
    _, far, _ = _crossing((7.5, 5.5), avoid=True)
    _, far_blind, _ = _crossing((7.5, 5.5), avoid=False)
    assert far == far_blind
