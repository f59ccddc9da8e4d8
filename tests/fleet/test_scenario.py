"""Tests of fleet.scenario: the documented example, every error path, extra robots, map checks."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from fleet.errors import ConfigError
from fleet.scenario import ObstacleSpec, check_against_map, load_scenario, parse_scenario, with_extra_robots

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared"
BASE = Path("/tmp/scen")

MINIMAL = """
name = "mini"
[map]
yaml = "map.yaml"
[[robots]]
id = 1
pose = [0.0, 0.0, 0.0]
[[robots]]
id = 2
pose = [1.0, 0.0, 1.5]
[zones]
A = [2.0, 0.5]
B = [-1.0, 0.5]
"""


def parse(text: str):
    return parse_scenario(text, source="s.toml", base_dir=BASE)


def error(text: str) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        parse(text)
    assert info.value.file == "s.toml"
    return info.value


def doc_example() -> str:
    text = (REPO / "docs" / "scenario.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```toml\n(.*?)```", text, flags=re.S)
    assert blocks, "docs/scenario.md has no toml example"
    return blocks[-1]


# ----------------------------------------------------------------- the documented example


def test_the_documented_example_parses() -> None:
    sc = parse_scenario(doc_example(), source="docs/scenario.md", base_dir=REPO / "scenarios")
    assert sc.name == "paper-factory"
    assert [(r.id, r.pose) for r in sc.robots] == [(1, (0.0, 0.0, 0.0)), (2, (0.0, 1.0, 0.0)), (3, (0.0, 2.0, 0.0))]
    assert sc.zones == {"A": (-1.95, -9.5), "B": (8.0, -8.0), "C": (-4.5, 11.0)}
    kinds = [o.kind for o in sc.obstacles]
    assert kinds == ["box", "disk", "walker"]
    box, disk, walker = sc.obstacles
    assert box.present_at(0.0) and box.present_at(119.9) and not box.present_at(120.0)
    assert not disk.present_at(29.9) and disk.present_at(30.0)
    assert walker.center == walker.route[0] and walker.speed == 1.0
    assert sc.task_list(3).zones == ("C", "A", "B", "A") and sc.task_list(1) is None
    # the map path resolves against the scenario file's folder
    assert sc.map_yaml == (REPO.parent / "shared" / "maps" / "paper-factory" / "map.yaml").resolve()
    assert sc.text.startswith('name = "paper-factory"')


def test_the_documented_example_fits_the_paper_map(tmp_path: Path) -> None:
    """Poses and zones of the example are inside the map and off its walls."""
    if not (SHARED / "maps" / "paper-factory" / "map.yaml").exists():
        pytest.skip("shared/maps/paper-factory is not available")
    from fleet.mapio import OCCUPIED, read_ros_map

    sc = parse_scenario(doc_example(), source="docs/scenario.md", base_dir=REPO / "scenarios")
    occ = read_ros_map(sc.map_yaml)
    occupied = occ.data == OCCUPIED
    free = occ.data == 0
    # a crude G_0 stand-in: free cells at least 0.3 m from any non-free cell
    from scipy import ndimage

    vertices = ndimage.distance_transform_edt(free) * occ.resolution_m >= 0.3
    check_against_map(sc, vertices, occ.origin_xy_m, occ.resolution_m, occupied)


def test_load_scenario_reads_the_file_and_overrides_the_map(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text(MINIMAL, encoding="utf-8")
    sc = load_scenario(path)
    assert sc.map_yaml == (tmp_path / "map.yaml").resolve() and sc.source == str(path)
    other = load_scenario(path, map_override=tmp_path / "other.yaml")
    assert other.map_yaml == (tmp_path / "other.yaml").resolve()
    with pytest.raises(ConfigError) as info:
        load_scenario(tmp_path / "missing.toml")
    assert "no such file" in info.value.reason


def test_name_defaults_to_the_file_stem() -> None:
    text = MINIMAL.replace('name = "mini"\n', "")
    assert parse_scenario(text, source="dir/my_run.toml", base_dir=BASE).name == "my_run"


# ----------------------------------------------------------------- errors name the field


@pytest.mark.parametrize("text,field,words", [
    ("robot = 3\n" + MINIMAL, "robot", "did you mean 'robots'"),
    (MINIMAL.replace("[map]", "[map]\nyml = 1"), "map.yml", "did you mean 'yaml'"),
    (MINIMAL.replace("pose = [0.0, 0.0, 0.0]", "pos = [0.0, 0.0, 0.0]"), "robots[0].pos", "did you mean 'pose'"),
    (MINIMAL + "[[tasks]]\nrobot = 1\nzone = ['A']\n", "tasks[0].zone", "did you mean 'zones'"),
    (MINIMAL + "[[obstacles]]\nkind = 'box'\ncentre = [0, 0]\nsize = [1, 1]\n", "obstacles[0].centre",
     "did you mean 'center'"),
])
def test_unknown_keys_suggest_the_nearest(text: str, field: str, words: str) -> None:
    e = error(text)
    assert e.field == field and words in e.reason


@pytest.mark.parametrize("old,new,field,words", [
    ("id = 2", "id = 1", "robots[1].id", "appears twice"),
    ("id = 2", "id = 0", "robots[1].id", "positive integer"),
    ("id = 2", "id = true", "robots[1].id", "positive integer"),
    ("pose = [1.0, 0.0, 1.5]", "pose = [1.0, 0.0]", "robots[1].pose", "list of 3 numbers"),
    ("pose = [1.0, 0.0, 1.5]", 'pose = [1.0, "x", 1.5]', "robots[1].pose[1]", "finite number"),
    ("pose = [1.0, 0.0, 1.5]", "pose = [1.0, nan, 1.5]", "robots[1].pose[1]", "finite number"),
    ("A = [2.0, 0.5]", "A = [2.0]", "zones.A", "list of 2 numbers"),
    ('yaml = "map.yaml"', "yaml = 3", "map.yaml", "non-empty string"),
    ('yaml = "map.yaml"', 'yaml = "map.yaml"\nunknown_is_open = "yes"', "map.unknown_is_open", "true or false"),
])
def test_bad_values_name_the_field(old: str, new: str, field: str, words: str) -> None:
    assert old in MINIMAL
    e = error(MINIMAL.replace(old, new, 1) if old != "id = 2" else MINIMAL.replace(old, new))
    assert e.field == field and words in e.reason


def test_structural_errors() -> None:
    assert error("[[robots]]\nid = 1\npose = [0, 0, 0]\n").field == "map"
    assert error('[map]\nyaml = "m.yaml"\n').field == "robots"
    assert error("[map\n").reason.startswith("not valid TOML")
    no_zones = MINIMAL.split("[zones]")[0]
    assert error(no_zones).field == "zones"
    # ... but with a task list for every robot no zone-less rule is needed; lists need zones anyway
    assert error("obstacles = 3\n" + MINIMAL).field == "obstacles"


@pytest.mark.parametrize("task,field,words", [
    ("robot = 1\nzones = ['A', 'Z']", "tasks[0].zones", "unknown zone 'Z'"),
    ("robot = 1\nzones = ['dock_1']", "tasks[0].zones", "did you mean 'dock1'"),
    ("robot = 9\nzones = ['A']", "tasks[0].robot", "no robot with id 9"),
    ("robot = 1\nzones = []", "tasks[0].zones", "non-empty list"),
    ("robot = 1\nzones = 'A'", "tasks[0].zones", "non-empty list"),
])
def test_task_errors(task: str, field: str, words: str) -> None:
    e = error(MINIMAL + "dock1 = [0.0, 1.0]\n[[tasks]]\n" + task + "\n")
    assert e.field == field and words in e.reason


def test_two_task_lists_for_one_robot() -> None:
    text = MINIMAL + "[[tasks]]\nrobot = 1\nzones = ['A']\n[[tasks]]\nrobot = 1\nzones = ['B']\n"
    e = error(text)
    assert e.field == "tasks[1].robot" and "two task lists" in e.reason


@pytest.mark.parametrize("obstacle,field,words", [
    ("kind = 'walker'\nradius = 0.2\nspeed = 1.0", "obstacles[0].route", "a walker needs route"),
    ("kind = 'walker'\nradius = 0.2\nspeed = 1.0\nroute = [[0, 0]]", "obstacles[0].route", "at least two points"),
    ("kind = 'box'\ncenter = [0, 0]\nsize = [1, 1]\nappear_s = 10.0\nvanish_s = 5.0", "obstacles[0].vanish_s",
     "later than appear_s"),
    ("kind = 'box'\ncenter = [0, 0]\nsize = [1, 1]\nappear_s = 5.0\nvanish_s = 5.0", "obstacles[0].vanish_s",
     "later than appear_s"),
    ("kind = 'box'\ncenter = [0, 0]\nsize = [1, 1]\nappear_s = -1.0", "obstacles[0].appear_s", ">= 0"),
    ("kind = 'box'\ncenter = [0, 0]", "obstacles[0].size", "a box needs size"),
    ("kind = 'box'\ncenter = [0, 0]\nsize = [1, 0]", "obstacles[0].size", "both sides must be > 0"),
    ("kind = 'box'\ncenter = [0, 0]\nsize = [1, 1]\nradius = 0.3", "obstacles[0].radius", "not used by a box"),
    ("kind = 'disk'\ncenter = [0, 0]\nradius = 0.0", "obstacles[0].radius", ">= 0.001"),
    ("kind = 'disk'\nradius = 0.3", "obstacles[0].center", "a disk needs center"),
    ("kind = 'walker'\nradius = 0.2\nspeed = -1\nroute = [[0, 0], [1, 0]]", "obstacles[0].speed", ">= 0"),
    ("kind = 'wall'\ncenter = [0, 0]", "obstacles[0].kind", "expected one of box, disk, walker"),
])
def test_obstacle_errors(obstacle: str, field: str, words: str) -> None:
    e = error(MINIMAL + "[[obstacles]]\n" + obstacle + "\n")
    assert e.field == field and words in e.reason, e.one_line()


def test_present_at_is_half_open() -> None:
    o = ObstacleSpec(kind="disk", radius=0.2, appear_s=1.0, vanish_s=2.0)
    assert [o.present_at(t) for t in (0.99, 1.0, 1.99, 2.0)] == [False, True, True, False]
    assert ObstacleSpec(kind="disk", radius=0.2).present_at(1e9)


# ----------------------------------------------------------------- with_extra_robots


def test_with_extra_robots_adds_ids_on_free_starts_away_from_others() -> None:
    sc = parse(MINIMAL)
    starts = [(0.5, 0.0, 0.0),  # 0.5 m from robot 1: skipped
              (3.0, 0.0, 0.0), (3.5, 0.0, 0.0),  # the second is 0.5 m from the first new one: skipped
              (5.0, 0.0, 1.0), (9.0, 9.0, 0.0)]
    grown = with_extra_robots(sc, 4, starts)
    assert [r.id for r in grown.robots] == [1, 2, 3, 4]
    assert [r.pose for r in grown.robots[2:]] == [(3.0, 0.0, 0.0), (5.0, 0.0, 1.0)]
    for a in grown.robots:
        for b in grown.robots:
            if a.id < b.id:
                assert math.dist(a.pose[:2], b.pose[:2]) >= 1.0
    assert with_extra_robots(sc, 1, starts).robot_ids() == [1]
    assert with_extra_robots(sc, 2, starts) == sc
    with pytest.raises(ConfigError) as info:
        with_extra_robots(sc, 10, starts)
    assert info.value.field == "--robots" and "only room for 5" in info.value.reason


# ----------------------------------------------------------------- check_against_map


def small_map():
    """A 2 m x 1 m map at 0.1 m, origin (-1, -0.5): a wall in column 10 (x in [0, 0.1))."""
    rows, cols, res, origin = 10, 20, 0.1, (-1.0, -0.5)
    occupied = np.zeros((rows, cols), bool)
    occupied[:, 10] = True
    vertices = ~occupied
    vertices[:, 9] = vertices[:, 11] = False  # the inflated band around the wall
    return vertices, origin, res, occupied


def scen(pose: tuple[float, float], zone: tuple[float, float] = (-0.5, 0.0)):
    text = f"""
[map]
yaml = "m.yaml"
[[robots]]
id = 1
pose = [-0.55, 0.0, 0.0]
[[robots]]
id = 2
pose = [{pose[0]}, {pose[1]}, 0.0]
[zones]
Z = [{zone[0]}, {zone[1]}]
"""
    return parse(text)


@pytest.mark.parametrize("pose,words", [
    ((5.0, 0.0), "outside the map"),
    ((-1.01, 0.0), "outside the map"),
    ((0.0, 0.45), "inside a wall"),
    ((0.15, 0.0), "too close to an obstacle"),
])
def test_check_against_map_refuses_bad_poses(pose: tuple[float, float], words: str) -> None:
    with pytest.raises(ConfigError) as info:
        check_against_map(scen(pose), *small_map())
    assert info.value.field == "robots[1].pose" and words in info.value.reason


@pytest.mark.parametrize("zone,words", [((0.05, 0.0), "not on the graph"), ((-0.05, 0.2), "not on the graph"),
                                        ((2.0, 0.0), "outside the map")])
def test_check_against_map_refuses_zones_off_the_graph(zone: tuple[float, float], words: str) -> None:
    with pytest.raises(ConfigError) as info:
        check_against_map(scen((0.5, 0.0), zone), *small_map())
    assert info.value.field == "zones.Z" and words in info.value.reason


def test_check_against_map_accepts_a_good_scenario() -> None:
    check_against_map(scen((0.55, -0.3), (0.9, 0.4)), *small_map())


# ----------------------------------------------------------------- check_reachable (issue 14 item 2)

from fleet.scenario import check_reachable  # noqa: E402

TB3 = Path(__file__).resolve().parents[1] / "data" / "scenarios" / "turtlebot3_world.toml"


def _door_vertices(r_f: float) -> np.ndarray:
    """The small map's wall (column 10) with a door in rows 4-5 (0.2 m): vertices are the cells
    whose centre is farther than ``r_f`` from every wall cell's centre (a stand-in for G_0)."""
    from scipy import ndimage

    vertices, origin, res, occupied = small_map()
    occupied = occupied.copy()
    occupied[4:6, 10] = False
    occupied[0, :] = occupied[-1, :] = True
    return ndimage.distance_transform_edt(~occupied) * res > r_f


def test_check_reachable_names_the_cut_off_start_with_the_inflation_that_connects_it() -> None:
    _, origin, res, _ = small_map()
    sc = scen((0.55, 0.0), (-0.5, 0.0))  # robot 2 and the zone on either side of the door
    check_reachable(sc, _door_vertices, 0.05, origin, res, 0.03)  # through the door at R_F = 0.05
    with pytest.raises(ConfigError) as info:
        check_reachable(sc, _door_vertices, 0.15, origin, res, 0.12)
    e = info.value
    assert e.field == "robots[1].pose" and "cannot be reached" in e.reason
    # the door's cells lie 0.1 m from the walls above and below them (cell centres): the
    # largest inflation that keeps them vertices is just below 0.1 m
    m = re.search(r"connects for grid\.inflation_radius_m <= ([0-9.]+) m", e.reason)
    assert m is not None and 0.098 <= float(m.group(1)) < 0.1
    assert "smallest safe value for this robot is 0.12 m" in e.reason
    gap = float(re.search(r"([0-9.]+) m from the nearest vertex of the main component", e.reason).group(1))
    # the main side's nearest vertex at R_F = 0.15: the cell centred at (-0.15, 0.05), two from the wall
    assert gap == pytest.approx(math.hypot(0.55 + 0.15, 0.05), abs=0.006)


def test_check_reachable_says_when_no_inflation_connects() -> None:
    _, origin, res, occupied = small_map()
    sc = scen((0.55, 0.0), (-0.5, 0.0))

    def walled(r_f: float) -> np.ndarray:
        from scipy import ndimage

        return ndimage.distance_transform_edt(~occupied) * res > r_f

    with pytest.raises(ConfigError) as info:
        check_reachable(sc, walled, 0.05, origin, res, 0.03)
    assert "no inflation connects it" in info.value.reason


def test_turtlebot3_world_fits_the_burger_and_refuses_the_waffle() -> None:
    from fleet.launch.options import common, load_scenario_checked

    c = common([], [], "fleet", None, [], None, "info", scenario=str(TB3))
    assert c.cfg.robot.model == "turtlebot3_burger" and c.cfg.grid.inflation_radius_m == 0.28
    load_scenario_checked(str(TB3), None, None, c.cfg)
    waffle = common([], [], "fleet", None, ['robot.model="turtlebot3_waffle"'], None, "info", scenario=str(TB3))
    with pytest.raises(ConfigError) as info:
        load_scenario_checked(str(TB3), None, None, waffle.cfg)
    assert info.value.field == "zones.G" and "not on the graph" in info.value.reason
    assert "smallest safe value for this robot is 0.39 m" in info.value.reason


def test_turtlebot3_world_split_at_the_old_inflation_names_the_start(tmp_path: Path) -> None:
    from fleet.launch.options import common, load_scenario_checked

    text = TB3.read_text().replace('G = [0.0, 0.55]\n', '').replace("../maps", str(TB3.parents[1] / "maps"))
    path = tmp_path / "tb3.toml"
    path.write_text(text)
    sets = ['robot.model="turtlebot3_waffle"', "grid.inflation_radius_m=0.40"]
    c = common([], [], "fleet", None, sets, None, "info", scenario=str(path))
    with pytest.raises(ConfigError) as info:
        load_scenario_checked(str(path), None, None, c.cfg)
    e = info.value
    assert e.field == "robots[2].pose" and "cannot be reached" in e.reason
    assert "connects for grid.inflation_radius_m <= 0.399 m" in e.reason
    assert "smallest safe value for this robot is 0.39 m" in e.reason
    assert len(e.one_line().splitlines()) == 1
