"""Routes round the map (agent.routes) and the order of passage through bottlenecks
(agent.passage): planned from the scenario alone, and in closed loop."""

import math

import numpy as np
import pytest

from agent.config import config_for_scenario
from agent.passage import passage_gate
from agent.planning_sim import simulate
from agent.routes import map_routes, plan_route, segment_is_free
from agent.safety import clearances
from scenarios.geometry import static_obstacles
from scenarios.registry import load_scenario


def _doorway(**params):
    scenario = load_scenario("doorway", {k: str(v) for k, v in params.items()})
    return scenario, config_for_scenario(scenario)


def test_a_route_through_a_door_keeps_the_clearance_and_an_open_line_stays_straight():
    scenario, cfg = _doorway(width=1.2)
    obstacles = [o for _, o in static_obstacles(scenario.world)]
    clearance = clearances(cfg)[1] + cfg.map_margin_m
    start, goal = (-3.0, 1.2), (3.0, 1.2)  # the straight line runs into the wall
    assert not segment_is_free(obstacles, start, goal, clearance)
    route = plan_route(scenario.world, start, goal, clearance)
    assert len(route) >= 2 and route[-1] == goal
    legs = [start, *route]
    assert all(segment_is_free(obstacles, a, b, clearance) for a, b in zip(legs[1:-1], legs[2:]))
    assert segment_is_free(obstacles, legs[0], legs[1], clearances(cfg)[1])
    # Not much longer than the way through the door's middle.
    via_door = math.dist(start, (0.0, 0.0)) + math.dist((0.0, 0.0), goal)
    assert sum(math.dist(a, b) for a, b in zip(legs, legs[1:])) <= via_door + 0.1
    assert plan_route(scenario.world, (-3.0, 0.0), (3.0, 0.0), clearance) == ((3.0, 0.0),)


def test_a_route_runs_through_the_middle_of_a_door_not_along_the_edge_the_filter_allows():
    scenario, cfg = _doorway(width=1.22)
    clearance = clearances(cfg)[1] + cfg.map_margin_m
    start, goal = (-3.0, 0.45), (3.0, 0.45)  # off the door's centre line (y = 0)

    def crossing_y(route):
        legs = [start, *route]
        for a, b in zip(legs, legs[1:]):
            if a[0] <= 0.0 <= b[0]:
                return a[1] + (b[1] - a[1]) * (0.0 - a[0]) / (b[0] - a[0])
        raise AssertionError("the route does not cross the wall")

    edge = crossing_y(plan_route(scenario.world, start, goal, clearance))  # shortest: hugs the post
    middle = crossing_y(plan_route(scenario.world, start, goal, clearance, cfg.route_prefer_clearance_m))
    assert abs(edge) > 0.1 and abs(middle) <= 0.06
    assert abs(middle) <= 0.61 - clearance  # still within the free band


def test_a_doorway_swap_goes_in_two_waves_one_direction_at_a_time():
    scenario, cfg = _doorway(width=1.16, per_side=2)
    routes = map_routes(scenario, cfg)
    assert set(routes) == {"r1", "r2", "r3", "r4"}
    gates = {rid: passage_gate(scenario, rid, routes, cfg) for rid in routes}
    (passage,) = gates["r1"].mine
    waves = passage.wave
    assert waves["r1"] == waves["r2"] != waves["r3"] == waves["r4"]  # r1, r2 start at x < 0
    first = [r for r in waves if waves[r] == 0]
    second = [r for r in waves if waves[r] == 1]
    starts = {r.id: np.array(r.start[:2]) for r in scenario.robots}
    order = passage.order
    assert order[:2] == sorted(first, key=lambda r: (passage.stretches[r].arrival_s, r))
    # Everyone at its start: the first in the order walks, the rest hold before the door.
    assert gates[order[0]].hold_s(starts, 0.0) == math.inf
    for rid in order[1:]:
        hold = gates[rid].hold_s(starts, 0.0)
        assert hold == pytest.approx(max(0.0, passage.stretches[rid].s_in - cfg.passage_hold_m))
    # The first one through the door: the second of its wave follows, the other wave holds.
    lead = order[0]
    inside = dict(starts)
    inside[lead] = np.array([0.5, 0.0])  # past the middle of the door
    assert gates[order[1]].hold_s(inside, 0.5) == math.inf
    for rid in second:
        assert gates[rid].hold_s(inside, 0.5) < math.inf
    # The first wave through the door and past it: the second may go, one after the other.
    through = dict(starts)
    for rid in first:
        through[rid] = np.array(scenario.robot(rid).goal) - (1.5, 0.0)
    assert gates[order[2]].hold_s(through, 1.0) == math.inf
    assert gates[order[3]].hold_s(through, 1.0) < math.inf
    # A first-wave robot never heard is waited for passage_unheard_s, then no longer.
    silent = {r: p for r, p in through.items() if r != order[0]}
    late = passage_gate(scenario, order[2], routes, cfg)
    assert late.hold_s(silent, 0.0) < math.inf
    assert late.hold_s(silent, cfg.passage_unheard_s + 0.1) == math.inf


def test_no_passage_without_static_obstacles():
    scenario = load_scenario("circle-swap", {"robots": "6"})
    assert map_routes(scenario, config_for_scenario(scenario)) == {}


def test_two_robots_swap_through_a_narrow_door_one_after_the_other():
    scenario, _ = _doorway(width=1.1, per_side=1)
    cfg = config_for_scenario(scenario, {"safety_filter": "sapie"})
    result = simulate(scenario, cfg, scenario.time_limit_s)
    assert result.min_clearance_m >= clearances(cfg)[1] - 0.1
    assert result.min_separation_m >= cfg.safety_distance_m
    final = result.final_positions()
    for spec in scenario.robots:
        assert math.dist(final[spec.id], spec.goal) <= scenario.goal_tolerance_m
