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


def test_a_group_too_big_for_its_ring_goes_in_two_alternating_waves():
    # 32 robots on a 4 m circle: one ring within the room (3.4 m) would seat them 0.67 m
    # apart, under the 0.85 m avoidance radius; half of them fit at the spacing.
    sc = circle_swap(robots=32)
    cfg = config_for_scenario(sc)
    (rotary,) = find_rotaries(_routes(sc), 0.7, 1.2, cfg.dt, cfg.omega_max, min_chord=0.85)
    assert len(rotary.members) == 32 and sorted(set(rotary.waves)) == [0, 1]
    assert math.isclose(2 * rotary.radius * math.sin(math.pi / 16), 1.2, rel_tol=1e-6)
    # Every other robot round the circle: each one that waits stands between two that go.
    by_angle = sorted(sc.robots, key=lambda r: math.atan2(r.start[1], r.start[0]))
    waves = [rotary.waves[rotary.members.index(r.id)] for r in by_angle]
    assert all(a != b for a, b in zip(waves, waves[1:] + waves[:1]))
    # The second leaves once the first has walked its route (about 12 m at 0.7 m/s).
    second = next(r.id for r in sc.robots if rotary.waves[rotary.members.index(r.id)] == 1)
    assert 15.0 < rotary.departure_s(second) < 25.0
    # Groups that fit stay one wave: 16 on the same circle.
    (small,) = find_rotaries(_routes(circle_swap(robots=16)), 0.7, 1.2, cfg.dt, cfg.omega_max, min_chord=0.85)
    assert small.waves == () and small.departure_s(small.members[0]) == 0.0


def test_a_wave_approaches_along_the_line_to_the_centre_then_merges_and_leaves_the_same_way():
    sc = circle_swap(robots=32)
    (rotary,) = find_rotaries(_routes(sc), 0.7, 1.2, min_chord=0.85)
    start, goal = np.array(sc.robots[0].start[:2]), np.array(sc.robots[0].goal)
    route = np.array([start, *route_round(tuple(start), tuple(goal), rotary)])
    entry, leave = route[1], route[-2]
    # The first leg is radial, to half a spacing outside the ring; the last the same, outwards.
    assert np.isclose(np.linalg.norm(entry), rotary.radius + 0.6) and np.isclose(start[0] * entry[1] - start[1] * entry[0], 0.0)
    assert np.isclose(np.linalg.norm(leave), rotary.radius + 0.6) and np.isclose(goal[0] * leave[1] - goal[1] * leave[0], 0.0)
    assert np.allclose(route[-1], goal)
    fine = np.concatenate([np.linspace(a, b, 50) for a, b in zip(route[:-1], route[1:])])
    assert np.min(np.linalg.norm(fine, axis=1)) >= 0.99 * rotary.radius


def test_the_second_wave_stands_at_its_start_while_the_first_goes():
    sc = circle_swap(robots=32)
    cfg = config_for_scenario(sc)
    result = simulate(sc, cfg, 3.0)
    moved = np.linalg.norm(result.states[-1, :, :2] - result.states[0, :, :2], axis=1)
    turned = np.abs(result.states[-1, :, 2] - result.states[0, :, 2])
    waiting = moved < 0.01
    assert waiting.sum() == 16 and np.all(moved[~waiting] > 0.5)
    assert np.all(turned[waiting] < 1e-6)  # heading held: no turning beside its neighbours


def test_only_the_large_circle_swaps_of_the_shipped_suites_go_in_waves():
    from agent.rotary import scenario_rotaries
    from deploy.suites import load_suite, scenario_ref
    waved = set()
    for name in ("smoke", "standard", "robustness", "scale"):
        suite = load_suite(name)
        for entry in suite.entries:
            for seed in entry.seeds:
                sc = scenario_ref(suite, entry, seed).load()
                if any(r.waves for r in scenario_rotaries(sc, config_for_scenario(sc))):
                    waved.add((name, entry.label))
    assert waved == {("scale", f"circle-swap-{n}") for n in (32, 64, 128)}
