"""Every deadlock case finishes: each robot reaches its goal, no collision, no two closer than allowed.

These run the robots' own decision code (RobotBrain) against the pymunk world in one process
(tests/robot_agent/inprocess.py); tests/fleet/test_traffic_fleet.py runs one of them through
the real multi-process fleet.
"""

from __future__ import annotations

import os

import pytest

from fleet.config import load_config
from robot_agent.design import design_controller

from .inprocess import run

CASES = {
    "traffic_corridor.toml": 150.0,  # two robots head-on in a single-lane corridor
    "traffic_doorway.toml": 150.0,  # three robots through one doorway
    "traffic_crossing.toml": 200.0,  # four robots at a crossing
    "traffic_parked.toml": 120.0,  # a robot parked on another's goal
    "traffic_single_lane.toml": 200.0,  # four robots at a crossing of single lanes (issue 15)
}
#: Cases the reactive rule does not finish in time: run with space-time planning (issue 15).
PLANNER = {"traffic_single_lane.toml": "spacetime"}


#: The disturbance seed of each case in the default suite: both seeds are run with
#: ``FLEET_SLOW=1`` (the ten cases take about five minutes, a quarter of the suite's budget).
SEED_OF = {"traffic_corridor.toml": 0, "traffic_doorway.toml": 3, "traffic_crossing.toml": 0,
           "traffic_parked.toml": 3, "traffic_single_lane.toml": 3}
SEEDS = (0, 3)


def _cases() -> list[tuple[str, int]]:
    if os.environ.get("FLEET_SLOW") == "1":
        return [(name, seed) for name in sorted(CASES) for seed in SEEDS]
    return [(name, SEED_OF[name]) for name in sorted(CASES)]


def test_every_case_has_a_default_seed() -> None:
    assert set(SEED_OF) == set(CASES) and set(SEED_OF.values()) <= set(SEEDS)


@pytest.mark.timeout(240)
@pytest.mark.parametrize(("scenario", "seed"), _cases())
def test_deadlock_case_finishes(scenario: str, seed: int) -> None:
    planner = PLANNER.get(scenario)
    cfg = load_config(f'[traffic]\nplanner = "{planner}"\n' if planner else None)
    trace = run(scenario, CASES[scenario], cfg=cfg, seed=seed)
    unfinished = {r: sorted(t) for r, t in trace.arrived.items() if not t}
    assert not unfinished, f"robots {sorted(unfinished)} never reached their goal in {trace.ticks / 10:.0f} s"
    assert trace.collisions == []
    footprint = cfg.robot.footprint_radius_m
    assert trace.min_distance_m > 2 * footprint
    # The rule's own promise: way-points one separation apart, bodies within tube + b of them.
    d = design_controller(cfg)
    sep = 2 * (d.safety.tube_m + d.b + footprint) + 2 * cfg.grid.resolution_m
    assert trace.min_distance_m >= sep - 2 * (d.safety.tube_m + d.b) - 1e-6
