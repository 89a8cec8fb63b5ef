"""Settling on a nominal point that has stopped (agent.settle), alone and in closed loop."""

import dataclasses
import math

import numpy as np

from agent.config import ControllerConfig, config_for_scenario
from agent.planning_sim import simulate
from agent.settle import Settler
from scenarios.registry import load_scenario
from scenarios.scoring import formation_slots

CFG = ControllerConfig()


def _standing(point, heading=0.0, n=CFG.horizon + 1):
    return np.tile(np.array([point[0], point[1], heading, 0.0]), (n, 1))


def test_a_point_behind_the_robot_is_aimed_at_until_the_exit_distance():
    settler = Settler(CFG, (0.0, 0.0))
    x = np.array([0.2, 0.0, 0.0, 0.0])  # 0.2 m past its point, facing away from it
    out = settler.aim(x, _standing((0.0, 0.0)), finished=True)
    assert settler.settling and settler.aiming
    np.testing.assert_allclose(out[:, 2], math.pi)
    np.testing.assert_array_equal(out[:, :2], _standing((0.0, 0.0))[:, :2])
    # Latched: the aim holds below the tolerance, and is given back inside the exit distance.
    near = np.array([CFG.settle_exit_m + 0.005, 0.0, 0.0, 0.0])
    assert settler.aim(near, _standing((0.0, 0.0)), finished=True)[0, 2] == math.pi
    np.testing.assert_array_equal(settler.aim(np.zeros(4), _standing((0.01, 0.0)), finished=True)[:, 2], 0.0)
    assert settler.settling and not settler.aiming


def test_no_settling_while_the_task_runs_or_far_from_the_point_or_from_the_goal():
    settler = Settler(CFG, (0.0, 0.0))
    x = np.array([0.2, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(settler.aim(x, _standing((0.0, 0.0)), finished=False)[:, 2], 0.0)
    assert not settler.settling
    # A formation standing at its start: the nominal is still, but nowhere near the end.
    before = Settler(CFG, (10.0, 0.0))
    np.testing.assert_array_equal(before.aim(x, _standing((0.0, 0.0)), finished=True)[:, 2], 0.0)
    assert not before.settling
    far = np.array([CFG.settle_radius_m + 0.1, 0.0, 0.0, 0.0])
    settler.aim(far, _standing((0.0, 0.0)), finished=True)
    assert not settler.settling and not settler.aiming


def test_settling_latches_while_a_follower_s_finished_flag_flickers():
    settler = Settler(CFG, (0.0, 0.0))
    x = np.array([0.3, 0.0, 0.0, 0.0])
    settler.aim(x, _standing((0.0, 0.0)), finished=True)
    out = settler.aim(x, _standing((0.0, 0.0)), finished=False)  # a neighbour moved
    assert settler.settling and out[0, 2] == math.pi
    settler.aim(np.array([2.0, 0.0, 0.0, 0.0]), _standing((0.0, 0.0)), finished=False)
    assert not settler.settling  # left the radius: the task moves again


def _wedge_at_goal(displaced):
    """Paper scenario 1's wedge with its leader already at the goal (heading 0) and each
    follower standing ``displaced[id]`` (m) off its slot, heading 0."""
    scenario = load_scenario("paper-scenario-1")
    form = dataclasses.replace(scenario.formation, waypoints=((8.01, 0.0),))
    slots = formation_slots(form, (8.0, 0.0), 0.0)
    robots = []
    for spec in scenario.robots:
        if spec.id == form.leader:
            start = (8.0, 0.0, 0.0)
        else:
            dx, dy = displaced[spec.id]
            start = (slots[spec.id][0] + dx, slots[spec.id][1] + dy, 0.0)
        robots.append(dataclasses.replace(spec, start=start))
    return dataclasses.replace(scenario, robots=tuple(robots), formation=form), slots


def _arrived_wedge():
    """Every follower stopped 0.15-0.3 m past or beside its slot, facing away from it."""
    return _wedge_at_goal({"r2": (0.25, 0.1), "r3": (0.2, -0.1), "r4": (0.3, 0.05), "r5": (0.15, -0.25)})


def _slot_errors(overrides):
    scenario, slots = _arrived_wedge()
    result = simulate(scenario, config_for_scenario(scenario, overrides), 20.0)
    end = result.final_positions()
    return {rid: float(np.hypot(*(end[rid] - np.array(slots[rid])))) for rid in slots if rid != "r1"}


def test_followers_past_their_slots_settle_onto_them():
    """With v >= 0 a robot past its slot cannot reach it by driving on: with settling every
    follower ends within the goal tolerance of its true slot (the consensus errors do not
    add up along the wedge); without, the followers stay off or are thrown out by deadlock
    rotations."""
    settled = _slot_errors({})
    assert max(settled.values()) < 0.15, settled
    unsettled = _slot_errors({"settle_radius_m": 0.0})
    assert max(unsettled.values()) > 0.3, unsettled


def test_a_robot_held_at_a_passage_settles_on_its_waiting_point_and_is_no_jam():
    settler = Settler(CFG, (20.0, 0.0))  # its goal is far beyond the door
    x = np.array([0.3, 0.0, 0.0, 0.0])
    out = settler.aim(x, _standing((0.0, 0.0)), finished=False, waiting=True)
    assert settler.settling and settler.aiming and out[0, 2] == math.pi
    settler.aim(x, _standing((1.0, 0.0)), finished=False, waiting=False)  # the door opened: on it goes
    assert not settler.settling


def test_at_the_end_followers_settle_on_their_slots_not_on_their_neighbours_residuals():
    # Every follower 0.35 m to the left: each one's nominal point, built from its
    # neighbours, inherits their shift.
    scenario, slots = _wedge_at_goal({rid: (0.0, 0.35) for rid in ("r2", "r3", "r4", "r5")})

    def errors(on_goal):
        result = simulate(scenario, config_for_scenario(scenario, {"settle_on_goal": on_goal}), 20.0)
        end = result.final_positions()
        return {rid: float(np.hypot(*(end[rid] - np.array(slots[rid])))) for rid in ("r4", "r5")}

    assert max(errors(True).values()) < 0.05
    # On the neighbours' points the tail stands as soon as it is within settle_tolerance_m
    # of a point that still carries part of the shift.
    assert min(errors(False).values()) > 0.06


def test_settling_at_the_end_aims_at_the_goal_and_at_a_hold_point_at_the_point():
    settler = Settler(CFG, (0.0, 0.0))
    x = np.array([0.0, 0.3, 0.0, 0.0])
    out = settler.aim(x, _standing((0.0, 0.25)), finished=True)  # the neighbours' point, 0.25 m off
    assert settler.settling
    np.testing.assert_allclose(out[:, :2], 0.0)
    np.testing.assert_allclose(out[:, 2], -math.pi / 2)
    held = Settler(CFG, (20.0, 0.0))
    out = held.aim(x, _standing((0.0, 0.25)), finished=False, waiting=True)
    np.testing.assert_allclose(out[:, :2], _standing((0.0, 0.25))[:, :2])
    off = Settler(CFG.replace(settle_on_goal=False), (0.0, 0.0))
    np.testing.assert_allclose(off.aim(x, _standing((0.0, 0.25)), finished=True)[:, :2], _standing((0.0, 0.25))[:, :2])
