"""Yielding (agent.yielding): a robot parked on its goal steps aside for a stuck neighbour,
alone and in closed loop in a corridor too narrow to pass a robot standing in it."""

import math

import numpy as np

from agent.config import ControllerConfig, config_for_scenario
from agent.neighbours import NeighbourInfo
from agent.planning_sim import simulate
from agent.safety import clearances
from agent.yielding import Yielder, segment_distance
from scenarios.model import Box, RobotSpec, Scenario, World

CFG = ControllerConfig()
CLEAR = clearances(CFG)[0] + CFG.yield_margin_m
GOALS = {"a": (0.0, 0.0), "b": (-3.0, 0.0)}


def _yielder(config=CFG):
    return Yielder(config, "a", GOALS, goal_tolerance_m=0.3, clearance_m=clearances(config)[0])


def _feed(yielder, track, parked=True, t0=0.0, dt=0.1):
    """Feed b's positions ``track`` (one per tick); the outputs, one per tick."""
    out = []
    for k, p in enumerate(track):
        info = {"b": NeighbourInfo(state=np.array([p[0], p[1], math.pi, 0.0]), time_s=t0 + k * dt)}
        out.append(yielder.update(t0 + k * dt, np.array([0.0, 0.0, 0.0, 0.0]), info, parked))
    return out


def _standing(p, seconds):
    return [p] * int(round(seconds / 0.1))


def test_a_stuck_neighbour_with_the_parked_robot_in_its_way_is_yielded_to():
    y = _yielder()
    out = _feed(y, _standing((0.9, 0.3), CFG.yield_stuck_s + 0.2))
    assert all(p is None for p in out[: int(CFG.yield_stuck_s / 0.1) - 1])  # not a whole window yet
    point = out[-1]
    assert point is not None and y.yielding_to == "b" and y.episodes == 1
    # Just clear of b's straight way, on the side the goal already is (b is north of it).
    d, _ = segment_distance(point, np.array([0.9, 0.3]), np.array(GOALS["b"]))
    assert abs(d - CLEAR) < 0.05
    assert point[1] < 0.0


def test_on_the_line_the_parked_robot_steps_to_the_stuck_robot_s_right():
    y = _yielder()
    point = _feed(y, _standing((0.9, 0.0), CFG.yield_stuck_s + 0.2))[-1]
    # b heads west (-x): its right is +y, where its own deadlock rotation does not send it.
    np.testing.assert_allclose(point, [0.0, CLEAR], atol=1e-9)


def test_no_yielding_to_a_moving_neighbour_off_the_goal_or_out_of_the_way_or_when_not_parked():
    moving = [(1.4 - 0.03 * k, 0.3) for k in range(40)]  # 0.3 m/s: not stuck
    assert all(p is None for p in _feed(_yielder(), moving))
    assert all(p is None for p in _feed(_yielder(), _standing((0.9, 0.3), 4.0), parked=False))
    assert all(p is None for p in _feed(_yielder(), _standing((-3.1, 0.0), 4.0)))  # b at its goal
    aside = Yielder(CFG, "a", {"a": (0.0, 0.0), "b": (1.0, 3.0)}, 0.3, clearances(CFG)[0])
    assert all(p is None for p in _feed(aside, _standing((1.2, 0.3), 4.0)))  # its way is north
    off = _yielder(CFG.replace(yield_to_stuck=False))
    assert all(p is None for p in _feed(off, _standing((0.9, 0.3), 4.0)))


def test_the_episode_ends_once_the_neighbour_is_past_and_a_long_jam_cools_down():
    y = _yielder()
    _feed(y, _standing((0.9, 0.3), CFG.yield_stuck_s + 0.2))
    assert y.yielding_to == "b"
    assert _feed(y, [(-0.5, 0.4)], t0=5.0)[-1] is not None  # passing: still in its way
    assert _feed(y, [(-1.2, 0.3)], t0=6.0)[-1] is None  # past: the goal is behind its way
    assert y.yielding_to is None
    long = _yielder()
    out = _feed(long, _standing((0.9, 0.3), CFG.yield_stuck_s + CFG.yield_max_s + 0.5))
    assert out[-1] is None and long.episodes == 1
    again = _feed(long, _standing((0.9, 0.3), CFG.yield_max_s - 1.0), t0=CFG.yield_stuck_s + CFG.yield_max_s + 0.6)
    assert all(p is None for p in again) and long.episodes == 1  # cooling down


def _corridor(half_width_m):
    """A parked at its goal in the middle of a corridor, B walking through from the east."""
    wall = 0.1
    world = World(size=(12.0, 6.0), boxes=(
        Box(centre=(0.0, half_width_m + wall), half_size=(4.0, wall)),
        Box(centre=(0.0, -half_width_m - wall), half_size=(4.0, wall)),
    ))
    return Scenario(name="corridor-parked", world=world, time_limit_s=60.0, robots=(
        RobotSpec("a", start=(0.0, 0.0, 0.0), goal=(0.0, 0.0)),
        RobotSpec("b", start=(2.5, 0.0, math.pi), goal=(-2.5, 0.0)),
    ))


def test_in_a_corridor_the_parked_robot_makes_room_and_goes_back():
    # 1.7 m between the walls: B needs 0.7 m from A's centre and its half width plus 0.08 m
    # from a wall, 0.88 m on one side of A standing in the middle: it cannot pass.
    scenario = _corridor(0.85)
    config = config_for_scenario(scenario, {}, "a")
    result = simulate(scenario, config, 30.0)
    final = result.final_positions()
    assert np.linalg.norm(final["b"] - np.array([-2.5, 0.0])) < scenario.goal_tolerance_m
    assert np.linalg.norm(final["a"]) < scenario.goal_tolerance_m  # back on its goal
    assert result.min_separation_m >= clearances(config)[0] - 0.02
    off = simulate(scenario, config.replace(yield_to_stuck=False), 20.0)
    assert np.linalg.norm(off.final_positions()["b"] - np.array([-2.5, 0.0])) > 2.0  # stuck at A
    assert np.allclose(off.states[:, 0, :2], 0.0, atol=1e-6)  # A never moved
