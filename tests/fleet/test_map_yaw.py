"""A rotated map (origin yaw != 0) gives the run geometry of the unrotated one, turned.

The same image is placed twice: unrotated at origin o, and turned by yaw about o. A scenario
written for the first, with every point p moved to T(p) = o + R(yaw)(p - o) and every heading
plus yaw, must then give, in the world (physics, walls, LiDAR), the graph (G_0, ray merges,
plans) and the figures, the same geometry moved by T.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from fleet.config import load_config
from fleet.grid import GridGraph
from fleet.mapio import FREE, OCCUPIED, UNKNOWN, OccupancyMap, encode_map, parse_map_yaml, decode_image, decode_map
from fleet.scenario import ObstacleSpec, RobotSpec, Scenario, check_against_map

ORIGIN = (-1.3, 2.1)
RES = 0.05


def _floor() -> np.ndarray:
    """A 6 m x 4 m room with a wall stub, a pillar and an unknown corner."""
    data = np.zeros((80, 120), np.int8)
    data[:2, :] = data[-2:, :] = data[:, :2] = data[:, -2:] = OCCUPIED
    data[30:34, 40:90] = OCCUPIED
    data[55:62, 20:27] = OCCUPIED
    data[65:78, 100:118] = UNKNOWN
    return data


def _T(yaw: float, p: tuple[float, float]) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = p[0] - ORIGIN[0], p[1] - ORIGIN[1]
    return (ORIGIN[0] + c * dx - s * dy, ORIGIN[1] + s * dx + c * dy)


def _scenario(yaw: float) -> Scenario:
    # Points off the cell edges (x = -1.3 + 0.05 k), where rounding could pick either cell.
    robots = ((1, (0.513, 3.013, 0.3)), (2, (2.513, 4.613, -2.0)), (3, (3.913, 3.213, 1.6)))
    disk_c, route = (1.013, 5.013), ((0.613, 3.613), (3.013, 3.713))
    return Scenario(
        name="yaw", source="yaw", map_yaml=Path("unused.yaml"),
        robots=tuple(RobotSpec(id=i, pose=(*_T(yaw, (x, y)), h + yaw)) for i, (x, y, h) in robots),
        zones={"A": _T(yaw, (0.413, 2.613)), "B": _T(yaw, (4.013, 4.613))},
        obstacles=(ObstacleSpec(kind="disk", center=_T(yaw, disk_c), radius=0.2),
                   ObstacleSpec(kind="walker", radius=0.15, speed=0.3, route=tuple(_T(yaw, p) for p in route),
                                center=_T(yaw, route[0]))),
    )


@pytest.mark.parametrize("yaw", [0.7, -2.2, math.pi / 2])
def test_rotated_map_gives_the_same_run_geometry(yaw: float) -> None:
    from robot_agent.planner import plan
    from fleet.logs.summary import _Clearance
    from simworld.physics import World

    cfg = load_config(None, overrides=["disturbance.eps_v=0", "disturbance.eps_w=0", "lidar.noise_std_m=0"])
    base = OccupancyMap(_floor(), RES, ORIGIN)
    # The rotated map as a user would write it: the same image, origin [x, y, yaw].
    yaml_text, pgm = encode_map(OccupancyMap(_floor(), RES, ORIGIN, yaw))
    assert yaml_text.splitlines()[2] == f"origin: [{ORIGIN[0]!r}, {ORIGIN[1]!r}, {yaw!r}]"
    rot = decode_map(parse_map_yaml(yaml_text, "rot.yaml"), *decode_image(pgm, "rot.pgm"))
    assert rot.yaw_rad == yaw

    # The graph: G_0 is the same cells; the scenario's points fall in the same cells.
    sa, sb = _scenario(0.0), _scenario(yaw)
    ga, gb = (GridGraph.from_occupancy(m, cfg.grid.inflation_radius_m, True) for m in (base, rot))
    np.testing.assert_array_equal(ga.vertices, gb.vertices)
    for a, b in zip(sa.robots, sb.robots):
        assert ga.world_to_cell(np.array([a.pose[:2]])).tolist() == gb.world_to_cell(np.array([b.pose[:2]])).tolist()
    for g, s, m in ((ga, sa, base), (gb, sb, rot)):
        check_against_map(s, g.vertices, m.origin_xy_m, m.resolution_m, m.data == OCCUPIED, m.yaw_rad)

    # The world: same motions, contacts and scans, moved by T.
    wa = World(sa, base, cfg, np.random.default_rng(5))
    wb = World(sb, rot, cfg, np.random.default_rng(5))
    commands = {1: (0.25, 0.4), 2: (0.26, 0.0), 3: (0.2, -0.3)}  # robot 2 drives into the wall stub
    worst = 0.0
    for k in range(150):
        wa.step(commands)
        wb.step(commands)
        for rid in commands:
            a, b = wa.truth(rid), wb.truth(rid)
            tx, ty = _T(yaw, (a.x, a.y))
            worst = max(worst, math.hypot(tx - b.x, ty - b.y),
                        abs(math.remainder(a.theta + yaw - b.theta, 2 * math.pi)))
        if k % 25 == 0:
            for rid in commands:
                np.testing.assert_allclose(wb.scan(rid), wa.scan(rid), atol=1e-4, rtol=0)
    assert worst < 1e-6, worst
    assert wa.collision_counts() == wb.collision_counts() and sum(wa.collision_counts().values()) > 0

    # Ray merges: the same rays, turned, change the same cells.
    ang = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    for rid in commands:
        a, b = wa.truth(rid), wb.truth(rid)
        r = np.minimum(np.nan_to_num(wa.scan(rid)[::4], posinf=3.5, neginf=0.1), 3.5).astype(np.float64)
        ends_a = np.stack([a.x + r * np.cos(a.theta + ang), a.y + r * np.sin(a.theta + ang)], axis=1)
        ends_b = np.array([_T(yaw, tuple(p)) for p in ends_a])
        hit = r < 3.5
        ga.update(np.broadcast_to([a.x, a.y], ends_a.shape), ends_a, hit)
        gb.update(np.broadcast_to([b.x, b.y], ends_b.shape), ends_b, hit)
    differ = int((ga.occ != gb.occ).sum() + (ga.known != gb.known).sum())
    assert differ <= 2, differ  # a ray ending on a cell edge may round either way, at most
    if differ == 0:
        np.testing.assert_array_equal(ga.vertices, gb.vertices)

    # Plans: the same cells, whose centres are T of each other.
    s_rc = tuple(int(v) for v in ga.world_to_cell(np.array([sa.zones["A"]]))[0])
    g_rc = tuple(int(v) for v in ga.world_to_cell(np.array([sa.zones["B"]]))[0])
    pa = plan(ga.vertices, s_rc, g_rc, resolution_m=RES)
    pb = plan(gb.vertices, s_rc, g_rc, resolution_m=RES)
    assert pa.cells is not None and np.array_equal(pa.cells, pb.cells)
    wa_pts = ga.cell_to_world(pa.cells)
    np.testing.assert_allclose(gb.cell_to_world(pb.cells), [_T(yaw, tuple(p)) for p in wa_pts], atol=1e-9)

    # The summary's clearance to the walls is the same at the same place.
    ca, cb = _Clearance(base, True), _Clearance(rot, True)
    for p in wa_pts[::10]:
        assert abs(ca.distance(*p) - cb.distance(*_T(yaw, tuple(p)))) < 1e-9


def test_figures_place_a_rotated_map_in_the_world() -> None:
    """The report draws the image turned about the origin: a cell's centre lands on cell_to_world."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fleet.logs.report import MapImage

    yaw = 1.0
    data = _floor()
    img = MapImage(np.where(data < 0, -1, np.where(data >= 50, 1, 0)).astype(np.int8), data == FREE, ORIGIN, RES, yaw)
    g = GridGraph.from_occupancy(OccupancyMap(data, RES, ORIGIN, yaw), 0.3, True)
    fig, ax = plt.subplots()
    tr = img.transform(ax)
    rc = np.array([[31, 45], [0, 0], [79, 119]])
    # Data point (x0 + (c + 1/2) R, y0 + (r + 1/2) R) of the unrotated extent, through the image's transform...
    x0, _, y0, _ = img.extent
    local = np.stack([x0 + (rc[:, 1] + 0.5) * RES, y0 + (rc[:, 0] + 0.5) * RES], axis=1)
    shown = ax.transData.inverted().transform(tr.transform(local))
    # ...lands where the grid says the cell is.
    np.testing.assert_allclose(shown, g.cell_to_world(rc), atol=1e-9)
    corners = g.cell_to_world(np.array([[0, 0], [79, 119], [0, 119], [79, 0]]))
    bx0, bx1, by0, by1 = img.bounds
    assert (corners[:, 0] > bx0).all() and (corners[:, 0] < bx1).all()
    assert (corners[:, 1] > by0).all() and (corners[:, 1] < by1).all()
    plt.close(fig)


def test_foxglove_grid_pose_carries_the_yaw(monkeypatch: pytest.MonkeyPatch) -> None:
    """The exported Grid is placed like map_server's OccupancyGrid: its pose holds the origin and the yaw."""
    import fleet.logs.foxglove as fox

    seen: list[tuple[float, ...]] = []
    real = fox._pose
    monkeypatch.setattr(fox, "_pose", lambda *a: seen.append(a) or real(*a))  # the SDK's messages are opaque
    yaw = -2.2
    g = GridGraph.from_occupancy(OccupancyMap(_floor(), RES, ORIGIN, yaw), 0.3, True)
    fox.GridState.from_graph(g).message(0)
    assert seen == [(ORIGIN[0], ORIGIN[1], yaw)]


def test_scenario_on_a_rotated_nav2_map_is_checked_in_the_world_frame(tmp_path: Path) -> None:
    """Nav2's depot turned by 0.6 rad: a scenario written in the world frame passes the check before
    the run; the same numbers read as if the map were unrotated fall outside it or into walls."""
    from fleet.config import load_config
    from fleet.errors import ConfigError
    from fleet.launch.options import load_scenario_checked

    depot = Path(__file__).resolve().parent / "data" / "maps" / "nav2" / "depot.png"
    (tmp_path / "rot.yaml").write_text(f"image: {depot}\nresolution: 0.05\norigin:\n  - 0.0\n  - 0.0\n  - 0.6\n"
                                       "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.25\n")
    starts, zones = [(13.075, 8.075), (13.025, 9.275), (11.925, 8.425)], {"A": (29.425, 1.125), "B": (1.025, 0.925)}

    def write(name: str, yaw: float) -> str:
        c, s = math.cos(yaw), math.sin(yaw)
        t = lambda p: (c * p[0] - s * p[1], s * p[0] + c * p[1])  # noqa: E731
        lines = [f'name = "{name}"', "[map]", 'yaml = "rot.yaml"']
        for i, p in enumerate(starts, 1):
            lines += ["[[robots]]", f"id = {i}", f"pose = [{t(p)[0]!r}, {t(p)[1]!r}, {yaw!r}]"]
        lines += ["[zones]", *(f"{k} = [{t(p)[0]!r}, {t(p)[1]!r}]" for k, p in zones.items())]
        (tmp_path / f"{name}.toml").write_text("\n".join(lines) + "\n")
        return str(tmp_path / f"{name}.toml")

    cfg = load_config(None)
    sc, occ, grid = load_scenario_checked(write("world", 0.6), None, None, cfg)
    assert occ.yaw_rad == 0.6 and grid.yaw_rad == 0.6 and len(sc.robots) == 3
    with pytest.raises(ConfigError) as info:
        load_scenario_checked(write("image_frame", 0.0), None, None, cfg)
    assert "outside the map" in info.value.reason or "wall" in info.value.reason or "graph" in info.value.reason


def test_ros2_occupancy_grid_carries_the_yaw() -> None:
    """The ROS 2 bag's /map of a rotated map has the yaw in its origin pose, as map_server's."""
    pytest.importorskip("rosbags")
    from fleet.logs.foxglove import GridState
    from fleet.logs.ros2bag import occupancy_data
    from fleet.ros2 import types as T

    yaw = 0.6
    g = GridState.from_graph(GridGraph.from_occupancy(OccupancyMap(_floor(), RES, ORIGIN, yaw), 0.3, True))
    msg = T.occupancy_grid(0.0, "map", g.resolution_m, g.origin_xy_m, occupancy_data(g), g.yaw_rad)
    o = msg.info.origin
    assert (o.position.x, o.position.y) == ORIGIN
    assert math.isclose(2.0 * math.atan2(o.orientation.z, o.orientation.w), yaw, abs_tol=1e-12)
