"""Tests of fleet.config: defaults, unknown keys, types, impossible values, --set overrides."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.config import FleetConfig, apply_overrides, from_dict, load_config, to_dict
from fleet.errors import ConfigError

DOCS = Path(__file__).resolve().parents[2] / "docs"


def error(text: str | None, overrides: tuple[str, ...] = ()) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_config(text, "fleet.toml", overrides)
    return info.value


# ----------------------------------------------------------------- defaults


def test_defaults_are_the_papers_section_vi_values() -> None:
    cfg = load_config(None)
    assert cfg == FleetConfig()
    # Section VI of the paper (see /work/shared/paper/NOTES.md, "Parameters the paper gives")
    assert cfg.robot.v_max_mps == 0.26
    assert cfg.robot.w_max_radps == 1.82
    assert cfg.lidar.n_rays == 360
    assert cfg.lidar.range_min_m == 0.12
    assert cfg.lidar.range_max_m == 3.5
    assert cfg.grid.resolution_m == 0.05
    assert cfg.disturbance.eps_v == 0.1
    assert cfg.disturbance.eps_w == 0.25
    # R_F departs on purpose (the paper's 0.25 m is below footprint + tube); it must not be smaller
    assert cfg.grid.inflation_radius_m >= 0.25


def test_defaults_are_valid_and_round_trip_through_a_dict() -> None:
    cfg = FleetConfig()
    cfg.validate("defaults")
    assert from_dict(FleetConfig, to_dict(cfg), "x") == cfg


def test_parameters_doc_lists_every_key_with_its_default() -> None:
    doc = DOCS / "parameters.md"
    if not doc.exists():
        pytest.skip("docs/parameters.md not written yet")
    text = doc.read_text(encoding="utf-8")
    rows = {}
    for line in text.splitlines():
        m = re.match(r"\|\s*`([a-z_]+\.[a-z_0-9]+)`\s*\|([^|]*)\|([^|]*)\|", line)
        if m:
            rows[m.group(1)] = (m.group(2).strip(), m.group(3).strip())
    for section, values in to_dict(FleetConfig()).items():
        for key, value in values.items():
            name = f"{section}.{key}"
            assert name in rows, f"{name} is not documented in docs/parameters.md"
            unit, default = rows[name]
            shown = re.match(r"`([^`]*)`", default).group(1) if default.startswith("`") else default
            if isinstance(value, str):
                assert shown.strip('"') == value, name
            elif isinstance(value, bool):
                assert shown == str(value).lower(), name
            elif isinstance(value, list):
                assert [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?", shown)] == [float(v) for v in value], name
            elif isinstance(value, str):
                assert shown == f'"{value}"', name
            else:
                # a computed default is shown to 4 digits
                assert float(shown) == pytest.approx(float(value), abs=5e-5), name


# ----------------------------------------------------------------- unknown keys and types


def test_unknown_key_names_the_nearest_one() -> None:
    e = error("[robot]\nv_max = 0.3\n")
    assert e.field == "robot.v_max" and e.file == "fleet.toml"
    assert "did you mean 'v_max_mps'" in e.reason


def test_misspelt_section_names_the_nearest_section() -> None:
    e = error("[contoller]\nb_m = 0.1\n")
    assert e.field == "contoller" and "did you mean 'controller'" in e.reason


@pytest.mark.parametrize("text,field,words", [
    ('[robot]\nv_max_mps = "fast"\n', "robot.v_max_mps", "expected a number"),
    ("[robot]\nv_max_mps = true\n", "robot.v_max_mps", "expected a number"),
    ("[lidar]\nn_rays = 3.5\n", "lidar.n_rays", "expected an integer"),
    ("[grid]\nunknown_is_obstacle = 1\n", "grid.unknown_is_obstacle", "expected true or false"),
    ("[controller]\nthetas_deg = 45\n", "controller.thetas_deg", "expected a list"),
    ('[controller]\nthetas_deg = [0, "x"]\n', "controller.thetas_deg[1]", "expected a number"),
    ("robot = 3\n", "robot", "expected a table"),
    ("[robot]\nv_max_mps = nan\n", "robot.v_max_mps", "finite"),
])
def test_wrong_types_name_the_key(text: str, field: str, words: str) -> None:
    e = error(text)
    assert e.field == field and words in e.reason


def test_invalid_toml_names_the_file() -> None:
    e = error("[robot\n")
    assert e.file == "fleet.toml" and "TOML" in e.reason


def test_integers_are_accepted_for_floats() -> None:
    cfg = load_config("[lidar]\nrange_max_m = 4\n")
    assert cfg.lidar.range_max_m == 4.0 and isinstance(cfg.lidar.range_max_m, float)


# ----------------------------------------------------------------- impossible values


@pytest.mark.parametrize("text,field", [
    ("[robot]\nv_max_mps = 0\n", "robot.v_max_mps"),
    ("[robot]\nv_max_mps = -0.1\n", "robot.v_max_mps"),
    ("[robot]\nw_max_radps = 0\n", "robot.w_max_radps"),
    ("[robot]\nfootprint_radius_m = 0\n", "robot.footprint_radius_m"),
    ("[disturbance]\neps_v = 1.0\n", "disturbance.eps_v"),
    ("[disturbance]\neps_w = 1.5\n", "disturbance.eps_w"),
    ("[disturbance]\neps_v = -0.1\n", "disturbance.eps_v"),
    ("[controller]\nb_m = 0\n", "controller.b_m"),
    ("[controller]\nb_m = -0.05\n", "controller.b_m"),
    ("[controller]\nsample_time_s = 0\n", "controller.sample_time_s"),
    ("[controller]\nthetas_deg = []\n", "controller.thetas_deg"),
    ("[controller]\nmax_sets = 0\n", "controller.max_sets"),
    ("[lidar]\nn_rays = 0\n", "lidar.n_rays"),
    ("[lidar]\nrange_max_m = 0.1\n", "lidar.range_max_m"),
    ("[grid]\nresolution_m = 0\n", "grid.resolution_m"),
    ("[traffic]\ndegraded_speed_factor = 0\n", "traffic.degraded_speed_factor"),
    ("[traffic]\nplanner = \"cooperative\"\n", "traffic.planner"),
    ("[traffic]\nspacetime_window_s = 0\n", "traffic.spacetime_window_s"),
    ("[traffic]\nspacetime_slack_s = -1\n", "traffic.spacetime_slack_s"),
    ("[traffic]\nspacetime_radius_m = 5.0\n", "traffic.spacetime_radius_m"),
    ("[world]\nphysics_substeps = 0\n", "world.physics_substeps"),
    ("[zenoh]\nlease_ms = 50\n", "zenoh.lease_ms"),
])
def test_impossible_values_name_the_key(text: str, field: str) -> None:
    assert error(text).field == field


def r_q_and_r_d(v_max: float, w_max: float, b: float, eps_v: float, eps_w: float) -> tuple[float, float]:
    """NOTES.md: r_q = min(v_max, b w_max) (exact (32)); r_d = sqrt((eps_v v_max)^2 + (b eps_w w_max)^2)
    (the exact bound replacing (30))."""
    return min(v_max, b * w_max), math.sqrt((eps_v * v_max) ** 2 + (b * eps_w * w_max) ** 2)


def test_sets_that_cannot_grow_are_refused_naming_b() -> None:
    e = error("[disturbance]\neps_v = 0.9\neps_w = 0.9\n")
    assert e.field == "controller.b_m" and "r_q" in e.reason and "r_d" in e.reason


@settings(max_examples=60, deadline=None)
@given(b=st.floats(0.005, 0.3), eps_v=st.floats(0.0, 0.99), eps_w=st.floats(0.0, 0.99))
def test_growth_condition_matches_the_closed_form(b: float, eps_v: float, eps_w: float) -> None:
    r_q, r_d = r_q_and_r_d(0.26, 1.82, b, eps_v, eps_w)
    if abs(r_q - r_d) < 1e-9:
        return  # too close to call in floating point
    overrides = (f"controller.b_m={b!r}", f"disturbance.eps_v={eps_v!r}", f"disturbance.eps_w={eps_w!r}")
    if r_q > r_d:
        load_config(None, "x", overrides)
    else:
        assert error(None, overrides).field == "controller.b_m"


# ----------------------------------------------------------------- --set overrides


def test_set_overrides_number_list_bool_and_string() -> None:
    cfg = load_config("[controller]\nb_m = 0.06\n", "f", (
        "controller.b_m=0.08",
        "controller.thetas_deg=[0, 90]",
        "grid.unknown_is_obstacle=false",
        "lidar.n_rays=720",
    ))
    assert cfg.controller.b_m == 0.08  # the override wins over the file
    assert cfg.controller.thetas_deg == (0.0, 90.0)
    assert cfg.grid.unknown_is_obstacle is False
    assert cfg.lidar.n_rays == 720


def test_set_leaves_the_input_untouched() -> None:
    raw = {"robot": {"v_max_mps": 0.2}}
    out = apply_overrides(raw, ["robot.v_max_mps=0.1"])
    assert raw == {"robot": {"v_max_mps": 0.2}} and out == {"robot": {"v_max_mps": 0.1}}


@pytest.mark.parametrize("item,field,words", [
    ("controller.b_m", None, "expected section.key=value"),
    ("=0.1", None, "expected section.key=value"),
    ("controller..b_m=0.1", None, "expected section.key=value"),
    ("robot.v_max_mps.x=1", "robot.v_max_mps", "expected a number"),
    ("lidar.n_rays=many", "lidar.n_rays", "expected an integer"),  # a bare word is a string
    ("robot.v_max=0.3", "robot.v_max", "did you mean 'v_max_mps'"),
    ("contoller.b_m=0.1", "contoller", "did you mean 'controller'"),
    ("controller.thetas_deg=[0, 90", "controller.thetas_deg", "expected a list"),
])
def test_bad_overrides_are_explained(item: str, field: str | None, words: str) -> None:
    e = error(None, (item,))
    assert e.field == field and words in e.reason


def test_override_below_a_value_is_not_a_section() -> None:
    with pytest.raises(ConfigError) as info:
        load_config("[robot]\nv_max_mps = 0.2\n", "f", ("robot.v_max_mps.x=1",))
    assert info.value.field == "robot.v_max_mps.x" and "not a section" in info.value.reason


#: A valid value other than the default for each string key.
STRING_ALTERNATIVES = {"traffic.planner": "spacetime", "robot.model": "turtlebot3_burger"}


def test_every_field_can_be_overridden() -> None:
    """Each key, set to a valid non-default value via --set, lands in the config."""
    defaults = to_dict(FleetConfig())
    for section, values in defaults.items():
        for key, value in values.items():
            if isinstance(value, bool):
                new, text = (not value), str(not value).lower()
            elif isinstance(value, int):
                new = value + 1
                text = str(new)
            elif isinstance(value, float):
                new = value * 1.1 if key not in ("eps_v", "eps_w") else value * 0.5
                text = repr(new)
            elif isinstance(value, str):
                new = STRING_ALTERNATIVES[f"{section}.{key}"]
                text = f'"{new}"'
            else:
                new, text = [0.0, 30.0], "[0, 30]"
            cfg = load_config(None, "x", (f"{section}.{key}={text}",))
            got = getattr(getattr(cfg, section), key)
            assert (list(got) if isinstance(got, tuple) else got) == pytest.approx(new), f"{section}.{key}"


def test_config_is_frozen() -> None:
    cfg = FleetConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.robot.v_max_mps = 1.0  # type: ignore[misc]


# ----------------------------------------------------------------- robot presets, auto values, scenario [config]


def test_the_waffle_preset_is_todays_default_and_the_burger_has_its_own_limits() -> None:
    waffle = load_config(None)
    assert waffle.robot.model == "turtlebot3_waffle"
    assert (waffle.robot.v_max_mps, waffle.robot.w_max_radps, waffle.robot.footprint_radius_m) == (0.26, 1.82, 0.21)
    burger = load_config(None, "x", ('robot.model="turtlebot3_burger"',))
    assert (burger.robot.v_max_mps, burger.robot.w_max_radps, burger.robot.footprint_radius_m) == (0.22, 2.84, 0.105)
    # a value given by hand wins over the preset's
    slow = load_config('[robot]\nmodel = "turtlebot3_burger"\nv_max_mps = 0.1\n')
    assert slow.robot.v_max_mps == 0.1 and slow.robot.w_max_radps == 2.84
    e = error('[robot]\nmodel = "burger"\n')
    assert e.field == "robot.model" and "did you mean 'turtlebot3_burger'" in e.reason


def _smallest_safe(cfg: FleetConfig) -> float:
    """tube + b + footprint + sqrt(2)/2 R with the tube's start term b + sqrt(2)/2 R, rounded up to the cm."""
    b, r = cfg.controller.b_m, cfg.grid.resolution_m
    need = (b + math.sqrt(2) / 2 * r) + b + cfg.robot.footprint_radius_m + math.sqrt(2) / 2 * r
    return math.ceil(need * 100 - 1e-9) / 100


@pytest.mark.parametrize("sets", [(), ('robot.model="turtlebot3_burger"',), ("controller.b_m=0.08",),
                                  ("grid.resolution_m=0.1", "robot.footprint_radius_m=0.3")])
def test_auto_inflation_is_the_smallest_safe_value_rounded_up_to_the_centimetre(sets: tuple[str, ...]) -> None:
    from robot_agent.design import check_safety, design_controller, settle_inflation

    cfg = load_config(None, "x", sets)
    assert "grid.inflation_radius_m" in cfg.auto
    assert cfg.grid.inflation_radius_m == pytest.approx(_smallest_safe(cfg))
    design = design_controller(cfg, _DESIGNS)
    settled = settle_inflation(design, cfg)
    check_safety(design, settled)  # auto is safe
    s = design.safety
    need = s.tube_m + s.b_m + settled.robot.footprint_radius_m + s.cell_half_diagonal_m
    assert need <= settled.grid.inflation_radius_m < need + 0.01 + 1e-12
    # one centimetre less breaks the inequality (it is the smallest)
    smaller = load_config(None, "x", (*sets, f"grid.inflation_radius_m={settled.grid.inflation_radius_m - 0.01:.2f}"))
    with pytest.raises(ConfigError) as info:
        check_safety(design_controller(smaller, _DESIGNS), smaller)
    assert info.value.field == "grid.inflation_radius_m"


_DESIGNS = __import__("robot_agent.design", fromlist=["MemoryDesignCache"]).MemoryDesignCache()


def test_auto_inflation_follows_a_design_whose_sets_exceed_the_start_term() -> None:
    from robot_agent.design import Design, Safety, settle_inflation

    cfg = load_config(None)
    fake = Safety(tube_m=0.2, tube_sets_m=0.2, tube_start_m=0.085, b_m=0.05, footprint_m=0.21,
                  cell_half_diagonal_m=math.sqrt(2) / 2 * 0.05, inflation_radius_m=0.39, margin_m=-0.1, ok=False,
                  ultimate_bound_m=0.06, goal_tolerance_m=0.07)
    design = Design(r_d=0, r_e=0, r_w=0, r_q=0, b=0.05, T_s=0.1, v_max=0.26, w_max=1.82, eps_v=0.1, eps_w=0.25,
                    resolution_m=0.05, sets=(), safety=fake, key="k")
    assert settle_inflation(design, cfg).grid.inflation_radius_m == pytest.approx(0.50)  # 0.4954 up to the cm
    hand = load_config(None, "x", ("grid.inflation_radius_m=0.39",))
    assert settle_inflation(design, hand) is hand  # a hand value is only checked


def test_the_arrival_tolerance_defaults_to_the_design_arrival_bound() -> None:
    from robot_agent.design import design_controller

    for sets in ((), ("grid.resolution_m=0.1",)):
        cfg = load_config(None, "x", sets)
        assert cfg.tasks.arrival_tolerance_m == pytest.approx(1.5 * math.sqrt(2) * cfg.grid.resolution_m)
    assert load_config(None).tasks.arrival_tolerance_m == design_controller(load_config(None), _DESIGNS).safety.arrival_bound_m
    assert load_config('[tasks]\narrival_tolerance_m = 0.2\n').tasks.arrival_tolerance_m == 0.2
    assert error('[tasks]\narrival_tolerance_m = 0\n').field == "tasks.arrival_tolerance_m"
    assert load_config('[tasks]\narrival_tolerance_m = "auto"\n') == load_config(None)


def test_a_scenario_config_table_lies_under_the_file_and_set() -> None:
    base = {"robot": {"model": "turtlebot3_burger"}, "lidar": {"rate_hz": 10.0}}
    cfg = load_config("[lidar]\nrate_hz = 7.0\n", "f.toml", ("lidar.n_rays=180",), base=base)
    assert cfg.robot.model == "turtlebot3_burger" and cfg.lidar.rate_hz == 7.0 and cfg.lidar.n_rays == 180
    assert cfg.grid.inflation_radius_m == 0.28  # auto follows the scenario's robot
    with pytest.raises(ConfigError) as info:
        load_config(None, "f.toml", (), base={"robot": {"vmax": 1}}, base_source="s.toml [config]")
    assert info.value.file == "s.toml [config]" and info.value.field == "robot.vmax"


def test_a_resolved_config_written_out_reads_back_the_same() -> None:
    from fleet.launch.options import config_toml

    cfg = load_config(None, "x", ('robot.model="turtlebot3_burger"',))
    again = load_config(config_toml(cfg), "config.toml")
    assert again == cfg and again.auto == frozenset()  # explicit values now: hand values
