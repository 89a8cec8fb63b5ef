"""ControllerConfig: defaults, overrides from a scenario's controller table, validation."""

import math

import pytest

from agent.config import ControllerConfig, config_for_scenario
from scenarios.model import RobotSpec, Scenario


def test_defaults_are_valid_and_documented_ranges():
    cfg = ControllerConfig()
    assert cfg.dt == pytest.approx(0.1)
    assert cfg.horizon >= 10
    assert cfg.safety_distance_m == pytest.approx(0.6)
    assert cfg.obstacle_clearance_m == pytest.approx(0.35)
    assert cfg.v_min <= cfg.v_max and cfg.a_min < 0 < cfg.a_max
    assert 0 < cfg.beta * cfg.dt < 1


def test_overrides_apply_and_coerce_numbers():
    cfg = ControllerConfig.from_overrides({"horizon": 15, "beta": 1, "deadlock_resolution": False})
    assert cfg.horizon == 15
    assert isinstance(cfg.beta, float) and cfg.beta == 1.0
    assert cfg.deadlock_resolution is False


def test_unknown_key_is_rejected_with_the_valid_keys():
    with pytest.raises(ValueError) as err:
        ControllerConfig.from_overrides({"horizn": 15})
    message = str(err.value)
    assert "horizn" in message and "horizon" in message and "beta" in message


@pytest.mark.parametrize(
    "overrides",
    [{"horizon": 1.5}, {"beta": "fast"}, {"deadlock_resolution": 1}, {"v_max": True}, {"solver": "magic"}],
)
def test_bad_values_are_rejected(overrides):
    with pytest.raises(ValueError):
        ControllerConfig.from_overrides(overrides)


def test_inconsistent_limits_are_rejected():
    with pytest.raises(ValueError):
        ControllerConfig(v_min=1.0, v_max=0.5)
    with pytest.raises(ValueError):
        ControllerConfig(beta=20.0)  # beta*dt >= 1


def test_config_for_scenario_takes_radii_then_table_then_flags():
    scenario = Scenario(
        name="s",
        robots=(RobotSpec(id="a", goal=(1.0, 0.0)),),
        safety_distance_m=0.8,
        obstacle_clearance_m=0.4,
        controller={"horizon": 14, "cbf_alpha": 3.0},
    )
    cfg = config_for_scenario(scenario, {"cbf_alpha": 4.0, "safety_filter": "nominal"})
    assert cfg.safety_distance_m == pytest.approx(0.8)
    assert cfg.obstacle_clearance_m == pytest.approx(0.4)
    assert cfg.horizon == 14
    assert cfg.cbf_alpha == pytest.approx(4.0)
    assert cfg.safety_filter == "nominal"
    with pytest.raises(ValueError):
        config_for_scenario(Scenario(name="bad", robots=scenario.robots, controller={"nope": 1}))


def test_replace_validates():
    cfg = ControllerConfig().replace(deadlock_rotation_rad=math.pi / 2)
    assert cfg.deadlock_rotation_rad == pytest.approx(math.pi / 2)
    with pytest.raises(ValueError):
        ControllerConfig().replace(unknown=1)


def test_the_footprint_follows_the_robot_type_and_a_file_or_flag_overrides_it():
    from agent.config import config_for_scenario
    from scenarios.model import ROBOT_FOOTPRINTS
    from scenarios.registry import load_scenario

    black = load_scenario("circle-swap", {"robots": "4", "robot_type": "xg-black"})
    cfg = config_for_scenario(black, robot_id="r1")
    assert (cfg.footprint_front_m, cfg.footprint_rear_m, cfg.footprint_half_width_m) == (
        ROBOT_FOOTPRINTS["xg-black"].front, ROBOT_FOOTPRINTS["xg-black"].rear, ROBOT_FOOTPRINTS["xg-black"].half_width)
    assert config_for_scenario(load_scenario("circle-swap", {"robots": "4"})).footprint_rear_m == ROBOT_FOOTPRINTS["xg"].rear
    assert config_for_scenario(black, {"footprint_rear_m": 0.5}, "r1").footprint_rear_m == 0.5
    # Neighbours are taken at the envelope of the scenario's types.
    assert cfg.neighbour_footprint_rear_m == ROBOT_FOOTPRINTS["xg-black"].rear
    assert config_for_scenario(load_scenario("circle-swap", {"robots": "4"}), robot_id="r1").neighbour_footprint_half_width_m == (
        ROBOT_FOOTPRINTS["xg"].half_width)
