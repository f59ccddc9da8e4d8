"""fleet.tiles: the tiles a robot hears hold every neighbour within R_C, and moving them
never drops a tile a neighbour in range may still be heard on."""

import math
import random

import pytest

from fleet.config import FleetConfig, load_config
from fleet.errors import ConfigError
from fleet.tiles import TileSubscriptions, block, home_tile, min_tile_side_m, reach_tiles, tile_of


def test_tile_of_floors_both_axes_and_handles_negative_coordinates() -> None:
    assert tile_of(0.0, 0.0, 8.0) == (0, 0)
    assert tile_of(7.999, 8.0, 8.0) == (0, 1)
    assert tile_of(-0.001, -8.0, 8.0) == (-1, -1)
    assert tile_of(-8.001, 15.9, 8.0) == (-2, 1)


def test_block_is_the_3_by_3_tiles_round_a_tile_or_wider_with_a_longer_reach() -> None:
    b = block((2, -1))
    assert len(set(b)) == 9 and (2, -1) in b
    assert {t[0] for t in b} == {1, 2, 3} and {t[1] for t in b} == {-2, -1, 0}
    b3 = block((0, 0), 3)
    assert len(set(b3)) == 49 and {t[0] for t in b3} == set(range(-3, 4))


def test_home_tile_keeps_its_tile_within_the_hysteresis_band_only() -> None:
    side, h = 8.0, 0.25
    home = home_tile(None, 7.9, 4.0, side, h)
    assert home == (0, 0)
    assert home_tile(home, 8.2, 4.0, side, h) == (0, 0)  # 0.2 m over the border: kept
    assert home_tile(home, 8.3, 4.0, side, h) == (1, 0)  # past the band: moves
    assert home_tile(home, 4.0, -0.24, side, h) == (0, 0)
    assert home_tile(home, 4.0, -0.26, side, h) == (0, -1)
    # Back and forth across a border within the band: no move.
    for x in (7.9, 8.1, 7.95, 8.24):
        assert home_tile(home, x, 4.0, side, h) == (0, 0)


def test_min_tile_side_is_r_c_plus_band_plus_motion_between_statuses() -> None:
    cfg = FleetConfig()
    t = cfg.traffic
    need = min_tile_side_m(t.comm_radius_m, t.tile_hysteresis_m, cfg.robot.v_max_mps,
                           cfg.controller.sample_time_s, t.neighbour_timeout_s)
    assert need == pytest.approx(t.comm_radius_m + t.tile_hysteresis_m
                                 + cfg.robot.v_max_mps * (2 * cfg.controller.sample_time_s + t.neighbour_timeout_s))
    assert t.tile_side_m >= need


def test_the_reach_covers_the_radius_and_is_one_at_the_defaults() -> None:
    cfg = FleetConfig()
    assert cfg.hearing_reach == 1  # the 3 x 3 tiles: 8 m >= 6.56 m
    assert load_config(None, "x", ("traffic.tile_side_m=6.6",)).hearing_reach == 1
    assert load_config(None, "x", ("traffic.tile_side_m=6.5",)).hearing_reach == 2  # just short: 5 x 5
    assert load_config(None, "x", ("traffic.tile_side_m=2.0",)).hearing_reach == 4
    # The space-time planner plans against robots within its own radius (20 m): 7 x 7 tiles.
    spacetime = load_config(None, "x", ('traffic.planner="spacetime"',))
    assert spacetime.traffic.hearing_radius_m == spacetime.traffic.spacetime_radius_m > spacetime.traffic.comm_radius_m
    assert spacetime.hearing_reach == 3
    for radius, side in ((6.0, 8.0), (20.0, 8.0), (3.0, 1.0), (6.0, 6.562)):
        r = reach_tiles(radius, side, 0.25, 0.26, 0.1, 1.0)
        assert r * side - 0.25 >= radius + 0.26 * 1.2 - 1e-9  # covers
        assert r == 1 or (r - 1) * side - 0.25 < radius + 0.26 * 1.2  # and no more than it must


def test_a_bad_tile_setting_is_refused_naming_the_field() -> None:
    for setting, field in (("traffic.tile_side_m=0", "traffic.tile_side_m"),
                           ("traffic.tile_hysteresis_m=-0.1", "traffic.tile_hysteresis_m"),
                           ("traffic.tile_hysteresis_m=4.0", "traffic.tile_hysteresis_m")):
        with pytest.raises(ConfigError) as err:
            load_config(None, "fleet.toml", (setting,))
        assert err.value.field == field


def test_every_neighbour_within_r_c_is_on_a_heard_tile() -> None:
    """Random walks of a robot and neighbours at up to v_max: at every tick k, each
    neighbour whose pose of k-1 is within R_C of the robot's pose of k published on a tile
    of the block the robot chose at k-2 (the one lockstep hears the statuses of k-1 on),
    for the smallest side the bound allows."""
    cfg = FleetConfig()
    t, v, ts = cfg.traffic, cfg.robot.v_max_mps, cfg.controller.sample_time_s
    rng = random.Random(17)
    for trial in range(20):
        # The smallest side for the 3 x 3 block, and a wide radius on a reach of several tiles.
        radius = t.comm_radius_m if trial % 2 == 0 else 20.0
        side = min_tile_side_m(radius, t.tile_hysteresis_m, v, ts, t.neighbour_timeout_s) if trial % 2 == 0 else 8.0
        reach = reach_tiles(radius, side, t.tile_hysteresis_m, v, ts, t.neighbour_timeout_s)
        subs = TileSubscriptions(side, t.tile_hysteresis_m, reach)
        me = [rng.uniform(-20, 20), rng.uniform(-20, 20)]
        others = [[me[0] + rng.uniform(-1.4, 1.4) * radius, me[1] + rng.uniform(-1.4, 1.4) * radius]
                  for _ in range(30)]
        poses: dict[int, tuple[tuple[float, float], list[tuple[float, float]]]] = {}
        heading = [rng.uniform(0, 2 * math.pi) for _ in range(len(others) + 1)]
        for k in range(400):
            poses[k] = ((me[0], me[1]), [(o[0], o[1]) for o in others])
            subs.move(k, me[0], me[1])
            if k >= 2:
                heard = subs.heard_on(k - 1)
                assert heard is not None
                (mx, my), _ = poses[k]
                for ox, oy in poses[k - 1][1]:
                    if math.hypot(ox - mx, oy - my) <= radius:
                        assert tile_of(ox, oy, side) in heard, (trial, k)
                assert heard <= subs.held  # heard tiles are subscribed
            for i, p in enumerate([me, *others]):
                heading[i] += rng.uniform(-0.3, 0.3)
                p[0] += v * ts * math.cos(heading[i])
                p[1] += v * ts * math.sin(heading[i])


def test_moves_subscribe_new_tiles_before_dropping_old_ones_one_tick_later() -> None:
    subs = TileSubscriptions(8.0, 0.25)
    add, drop, drop_every = subs.move(0, 4.0, 4.0)
    assert set(add) == set(block((0, 0))) and drop == [] and not drop_every
    assert subs.heard_on(0) is None  # statuses of the first tick: heard on every tile
    add, drop, drop_every = subs.move(1, 4.1, 4.0)
    assert add == [] and drop == [] and drop_every  # the start's every-tile subscription goes now
    assert subs.heard_on(1) == frozenset(block((0, 0)))
    # Across the border and past the band: the new column is added at once...
    add, drop, _ = subs.move(2, 8.3, 4.0)
    assert set(add) == {(2, -1), (2, 0), (2, 1)} and drop == []
    assert subs.heard_on(2) == frozenset(block((0, 0)))  # statuses of 2 were heard on the old block
    assert subs.heard_on(3) == frozenset(block((1, 0)))
    # ... and the old one goes a tick later, once the statuses of tick 2 have been used.
    add, drop, _ = subs.move(3, 8.35, 4.0)
    assert add == [] and set(drop) == {(-1, -1), (-1, 0), (-1, 1)}
    assert subs.held == set(block((1, 0)))


def test_a_gap_in_the_ticks_falls_back_to_the_tiles_held() -> None:
    subs = TileSubscriptions(8.0, 0.25)
    subs.move(0, 4.0, 4.0)
    subs.move(1, 4.0, 4.0)
    subs.move(5, 4.0, 4.0)  # a late robot: ticks 2 to 4 never processed
    assert subs.heard_on(5) == frozenset(subs.held)
