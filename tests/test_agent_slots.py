"""Formation slots that respect the known map (agent.slots), alone and in closed loop."""

import numpy as np

from agent.config import config_for_scenario
from agent.planning_sim import simulate
from agent.slots import FreeSlots, nearest_on_polyline
from scenarios.model import Box, World
from scenarios.registry import load_scenario

CORRIDOR = World(boxes=(Box(centre=(0.0, 1.5), half_size=(3.0, 0.7)), Box(centre=(0.0, -1.5), half_size=(3.0, 0.7))))
ROUTE = np.array([[-8.0, 0.0], [8.0, 0.0]])


def test_a_blocked_slot_moves_towards_the_route_until_free_and_a_free_one_stays():
    slots = FreeSlots(CORRIDOR, ROUTE, clearance_m=0.45)
    xhat = np.array([[0.0, 1.0, 0.0, 0.5], [-6.0, 1.0, 0.0, 0.5], [1.0, -0.9, 0.3, 0.4]])
    out = slots.adjust(xhat)
    assert slots.clearance(out[0, :2]) >= 0.45 and abs(out[0, 1]) < 0.8 - 0.45 + 1e-9
    assert out[0, 0] == 0.0  # straight towards the route: across the corridor
    np.testing.assert_array_equal(out[1], xhat[1])  # outside the corridor: free, kept
    assert slots.clearance(out[2, :2]) >= 0.45 and out[2, 1] < 0
    np.testing.assert_array_equal(out[:, 2:], xhat[:, 2:])
    assert xhat[0, 1] == 1.0  # the input is not changed in place


def test_nearest_point_on_a_polyline():
    pts = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]])
    np.testing.assert_allclose(nearest_on_polyline(pts, np.array([2.0, 1.0])), [2.0, 0.0])
    np.testing.assert_allclose(nearest_on_polyline(pts, np.array([5.0, 3.0])), [4.0, 3.0])
    np.testing.assert_allclose(nearest_on_polyline(pts[:1], np.array([5.0, 3.0])), [0.0, 0.0])


def _corridor_run(free_slots: bool):
    """(all three at their slots from t s or None, deadlocks detected) on the planning model."""
    scenario = load_scenario("corridor", {"width": "1.5"})
    cfg = config_for_scenario(scenario, {"safety_filter": "sapie", "formation_free_slots": free_slots})
    result = simulate(scenario, cfg, scenario.time_limit_s)
    arrived = next((k * cfg.dt for k, tick in enumerate(result.outputs)
                    if all(o.status.at_goal for o in tick.values())), None)
    return arrived, sum(o.status.deadlocks_detected for o in result.outputs[-1].values())


def test_a_wedge_narrows_through_a_corridor_narrower_than_itself():
    """The wedge's wings (1 m aside) do not fit a 1.5 m corridor: with free slots the
    formation passes and re-forms without a jam; without, the wings stall at the walls
    until deadlock rotations free them, and it takes far longer (or never arrives)."""
    arrived, jams = _corridor_run(True)
    assert arrived is not None and jams == 0
    arrived_blind, jams_blind = _corridor_run(False)
    assert jams_blind > 0
    assert arrived_blind is None or arrived_blind > 1.5 * arrived
