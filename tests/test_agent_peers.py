"""The peer baselines behind the filter contract: ORCA (agent.orca, RVO2) and the
classical pairwise CBF-QP (agent.cbf_qp), in closed loop on the planning model."""

import math

import numpy as np
import pytest

from agent.config import ControllerConfig, config_for_scenario
from agent.filters import make_filter
from agent.planning_sim import simulate
from agent.safety import Observation, clearances
from scenarios.registry import load_scenario

CFG = ControllerConfig()


def _obs(state, neighbours=(), velocities=(), points=()):
    nb = np.array(neighbours, dtype=float).reshape(-1, 4)
    pts = np.array(points, dtype=float).reshape(-1, 2)
    return Observation(state=np.array(state, dtype=float), neighbour_states=nb,
                       neighbour_velocities=np.array(velocities, dtype=float).reshape(-1, 2),
                       obstacle_points=pts, obstacle_velocities=np.zeros_like(pts))


def test_cbf_qp_gives_a_robot_half_of_the_pair_condition_and_an_obstacle_point_all_of_it():
    d_nb = clearances(CFG)[0]  # one distance D for both
    same = ControllerConfig(obstacle_clearance_m=d_nb - CFG.cbf_margin_m - CFG.obstacle_margin_m)
    assert clearances(same)[1] == pytest.approx(d_nb)
    f = make_filter("cbf-qp", same)
    state = [0.0, 0.0, 0.0, 0.6]
    other = [1.2, 0.1]
    G_nb, c_nb, _ = f.constraints(_obs(state, neighbours=[[*other, math.pi, 0.0]], velocities=[[0.0, 0.0]]))
    G_ob, c_ob, margin = f.constraints(_obs(state, points=[other]))
    np.testing.assert_allclose(G_nb, G_ob)
    assert c_ob[0] > 0 and c_nb[0] == pytest.approx(0.5 * c_ob[0])  # closing fast: it must brake
    assert margin[0] == pytest.approx(math.hypot(*other) - clearances(same)[1])
    # Heading at the point it brakes; with the point behind it, it is left alone.
    ahead = f.filter(_obs(state, points=[other]), np.array([0.5, 0.0]))
    assert ahead.active and ahead.u[0] < 0.0
    behind = f.filter(_obs(state, points=[[-1.2, 0.1]]), np.array([0.5, 0.0]))
    assert not behind.active and behind.u[0] == pytest.approx(0.5)


def test_orca_slows_or_turns_a_robot_walking_at_a_robot_and_leaves_a_free_one_alone():
    f = make_filter("orca", CFG)
    free = f.filter(_obs([0.0, 0.0, 0.0, 0.5]), np.array([0.3, 0.0]))
    assert not free.active and free.u == pytest.approx([0.3, 0.0], abs=1e-3)
    head_on = f.filter(_obs([0.0, 0.0, 0.0, 0.8], neighbours=[[1.2, 0.0, math.pi, 0.8]],
                            velocities=[[-0.8, 0.0]]), np.array([0.5, 0.0]))
    assert head_on.active and (head_on.u[0] < 0.0 or abs(head_on.u[1]) > 0.1)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["orca", "cbf-qp"])
def test_a_circle_swap_on_the_planning_model_keeps_apart_and_arrives(name):
    scenario = load_scenario("circle-swap", {"robots": "4", "radius": "3.0"})
    cfg = config_for_scenario(scenario, {"safety_filter": name})
    result = simulate(scenario, cfg, 25.0)
    assert result.min_separation_m >= clearances(cfg)[0] - 0.1
    final = result.final_positions()
    assert all(np.linalg.norm(final[r.id] - np.array(r.goal)) < 0.3 for r in scenario.robots)
