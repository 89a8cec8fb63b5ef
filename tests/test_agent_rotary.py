"""Roundabouts for conflicting straight routes (agent.rotary), and the circle swap they unjam."""

import math

import numpy as np

from agent.config import ControllerConfig, config_for_scenario
from agent.planning_sim import simulate
from agent.rotary import find_rotaries, rotary_route, route_round
from scenarios.families import circle_swap
from scenarios.scoring import ideal_makespan


def _routes(sc):
    return {r.id: (r.start[:2], r.goal) for r in sc.robots}


def test_a_circle_swap_shares_one_roundabout_that_seats_everyone_at_the_spacing():
    for n in (8, 16):
        rotaries = find_rotaries(_routes(circle_swap(robots=n)), speed=0.7, spacing=1.0)
        assert len(rotaries) == 1 and len(rotaries[0].members) == n
        assert np.allclose(rotaries[0].centre, (0.0, 0.0), atol=1e-6)
        # n robots on the ring are a regular n-gon with sides of the spacing (radius 4 m leaves room).
        assert math.isclose(2 * rotaries[0].radius * math.sin(math.pi / n), 1.0, rel_tol=1e-6)


def test_routes_that_do_not_meet_get_no_roundabout():
    parallel = {"a": ((0.0, 0.0), (6.0, 0.0)), "b": ((0.0, 2.0), (6.0, 2.0))}
    assert find_rotaries(parallel, speed=0.7, spacing=1.2) == []
    # Crossing paths at different times (b passes the crossing 5 s after a) do not conflict.
    late = {"a": ((-3.0, 0.0), (3.0, 0.0)), "b": ((0.0, -6.5), (0.0, 3.0))}
    assert find_rotaries(late, speed=0.7, spacing=1.2) == []


def test_the_route_goes_counter_clockwise_round_the_ring_and_ends_at_the_goal():
    sc = circle_swap(robots=8)
    rotary = find_rotaries(_routes(sc), speed=0.7, spacing=1.2)[0]
    start, goal = sc.robots[0].start[:2], sc.robots[0].goal
    route = np.array([start, *route_round(start, goal, rotary)])
    assert np.allclose(route[-1], goal)
    fine = np.concatenate([np.linspace(a, b, 50) for a, b in zip(route[:-1], route[1:])])
    # Never inside the ring (chords of the arc cut it by < 1 %).
    assert np.min(np.linalg.norm(fine, axis=1)) >= 0.99 * rotary.radius
    # Counter-clockwise about the centre: the angular momentum p x dp is positive throughout.
    d = np.diff(fine, axis=0)
    assert np.all(fine[:-1, 0] * d[:, 1] - fine[:-1, 1] * d[:, 0] >= -1e-9)
    assert rotary_route(sc, sc.robots[0].id, ControllerConfig(deadlock_resolution=False)) is None


def test_eight_robot_circle_swap_flows_round_the_roundabout_without_a_jam():
    # The planning model (ideal tracking): straight routes jam in the centre (measured
    # 31 s, 9 deadlocks at cruise 0.5; 22 s, 7 deadlocks at 0.8 without the roundabout).
    sc = circle_swap(robots=8)
    cfg = config_for_scenario(sc)
    limit = 2.0 * ideal_makespan(sc, cfg.v_max)
    result = simulate(sc, cfg, limit)
    goals = np.array([r.goal for r in sc.robots])
    final = np.linalg.norm(result.states[-1, :, :2] - goals, axis=1)
    assert np.all(final <= sc.goal_tolerance_m)
    assert result.min_separation_m >= cfg.safety_distance_m
    assert sum(o.status.deadlocks_detected for o in result.outputs[-1].values()) == 0
