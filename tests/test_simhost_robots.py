"""Every robot type a scenario may name has a model in the simulator, and nothing else."""

import pytest

from scenarios import ROBOT_TYPES, load_scenario
from simhost.robots import ROBOT_MODELS, robot_type


def test_every_scenario_robot_type_has_exactly_one_model():
    assert tuple(ROBOT_MODELS) == ROBOT_TYPES
    for name in ROBOT_TYPES:
        assert robot_type(name).name == name


def test_an_unknown_type_lists_the_known_ones():
    with pytest.raises(KeyError, match="known: xg, xg-black, go2"):
        robot_type("xg-blue")


def test_each_type_builds_a_family():
    for name in ROBOT_TYPES:
        scenario = load_scenario("circle-swap", {"robots": "2", "robot_type": name})
        assert {r.type for r in scenario.robots} == {name}
