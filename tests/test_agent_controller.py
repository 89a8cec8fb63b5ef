"""Controller.step end to end, and small closed-loop runs on the planning model."""

import dataclasses
import math

import numpy as np
import pytest

from agent.config import config_for_scenario
from agent.controller import ControlOutput, Controller
from agent.neighbours import NeighbourInfo
from agent.perception import Obstacles
from agent.planning_sim import simulate
from scenarios.model import Formation, RobotSpec, Scenario


def _goal_scenario():
    return Scenario("one", (RobotSpec("a", start=(0.0, 0.0, 0.0), goal=(3.0, 0.0)), RobotSpec("b", start=(0.0, 2.0, 0.0), goal=(3.0, 2.0))))


def _assert_finite(out: ControlOutput):
    assert math.isfinite(out.forward_speed) and math.isfinite(out.yaw_rate)
    assert np.all(np.isfinite(out.u)) and np.all(np.isfinite(out.plan))
    for field in dataclasses.fields(out.status):
        value = getattr(out.status, field.name)
        if isinstance(value, float):
            assert math.isfinite(value), field.name


def test_step_outputs_command_plan_and_status():
    sc = _goal_scenario()
    cfg = config_for_scenario(sc)
    ctl = Controller(cfg, "a", sc)
    nb = {"b": NeighbourInfo(state=np.array([0.0, 2.0, 0.0, 0.0]), time_s=0.0)}
    first = ctl.step(np.array([0.0, 0.0, 0.0, 0.0]), nb, Obstacles(), 0.0)
    np.testing.assert_allclose(first.plan[0], [0.0, 0.0, 0.0, 0.0])  # first tick: the measurement
    out = ctl.step(np.array([0.0, 0.0, 0.0, 0.0]), nb, Obstacles(), 0.1)
    _assert_finite(out)
    assert out.plan.shape == (cfg.horizon + 1, 4)
    # Later ticks plan from the last command corrected towards the measured speed.
    np.testing.assert_allclose(out.plan[0, :3], [0.0, 0.0, 0.0])
    v_plan = first.forward_speed + cfg.speed_feedback_gain * (0.0 - first.forward_speed)
    assert out.plan[0, 3] == pytest.approx(v_plan)
    assert out.forward_speed == pytest.approx(v_plan + out.u[0] * cfg.dt)  # v_cmd = v + a dt
    assert cfg.v_min <= out.forward_speed <= cfg.v_max and abs(out.yaw_rate) <= cfg.omega_max
    assert out.reference is not None  # every robot with its own goal is its own leader
    assert out.status.neighbours == 1 and out.status.mpc_solve_ms > 0


def test_non_finite_state_gives_a_stop():
    sc = _goal_scenario()
    ctl = Controller(config_for_scenario(sc), "a", sc)
    out = ctl.step(np.array([np.nan, 0.0, 0.0, 0.3]), {}, None, 0.0)
    assert out.forward_speed == 0.0 and out.yaw_rate == 0.0
    assert out.plan.shape == (0, 4) and out.status.mpc_fallback


def test_non_finite_neighbour_and_obstacles_are_ignored():
    sc = _goal_scenario()
    ctl = Controller(config_for_scenario(sc), "a", sc)
    nb = {"b": NeighbourInfo(state=np.array([np.nan, 2.0, 0.0, 0.0]), time_s=0.0)}
    obs = Obstacles(points=np.array([[np.nan, 1.0], [1.0, 1.0]]), velocities=np.array([[0.0, np.inf], [0.0, 0.0]]))
    out = ctl.step(np.array([0.0, 0.0, 0.0, 0.2]), nb, obs, 0.0)
    _assert_finite(out)
    assert out.status.neighbours == 0


def _run(sc, seconds, **overrides):
    cfg = config_for_scenario(sc, overrides)
    return simulate(sc, cfg, seconds), cfg


def test_two_robots_head_on_swap_without_violating_the_safety_distance():
    sc = Scenario("swap", (RobotSpec("a", start=(-3, 0, 0), goal=(3, 0)), RobotSpec("b", start=(3, 0, math.pi), goal=(-3, 0))))
    # Without the avoidance's right-hand rule and the roundabout (which pass without a jam).
    result, cfg = _run(sc, 30.0, mpc_avoid_pass_bias_m=0.0, rotary=False)
    assert result.min_separation_m >= cfg.safety_distance_m
    final = result.outputs[-1]
    assert all(o.status.at_goal for o in final.values())
    assert sum(o.status.deadlocks_detected for o in final.values()) >= 1  # the symmetric jam happened...
    assert sum(o.status.deadlocks_resolved for o in final.values()) >= 1  # ...and was resolved


def test_head_on_robots_keep_right_when_passing():
    # Right-hand rule of the MPC's avoidance: at the meeting point (x = 0) robot a (going +x)
    # is on the -y side and b (going -x) on the +y side: each passes the other on its right.
    sc = Scenario("swap", (RobotSpec("a", start=(-3, 0, 0), goal=(3, 0)), RobotSpec("b", start=(3, 0, math.pi), goal=(-3, 0))))
    result, _ = _run(sc, 30.0)
    a, b = result.states[:, 0, :2], result.states[:, 1, :2]
    k = int(np.argmin(np.abs(a[:, 0] - b[:, 0])))  # where they are abreast
    assert a[k, 1] < -0.1 and b[k, 1] > 0.1
    unbiased, _ = _run(sc, 30.0, mpc_avoid_pass_bias_m=0.0)
    assert result.outputs[-1]["a"].status.deadlocks_detected <= unbiased.outputs[-1]["a"].status.deadlocks_detected


def test_head_on_without_deadlock_resolution_stays_stuck_but_safe():
    sc = Scenario("swap", (RobotSpec("a", start=(-3, 0, 0), goal=(3, 0)), RobotSpec("b", start=(3, 0, math.pi), goal=(-3, 0))))
    result, cfg = _run(sc, 20.0, deadlock_resolution=False)
    assert result.min_separation_m >= cfg.safety_distance_m
    final = result.outputs[-1]
    assert not any(o.status.at_goal for o in final.values())
    assert all(o.status.deadlocks_detected >= 1 for o in final.values())


def test_four_robot_crossing_reaches_goals_safely():
    robots = tuple(
        RobotSpec(f"r{i}", start=(4 * math.cos(a), 4 * math.sin(a), a + math.pi), goal=(-4 * math.cos(a), -4 * math.sin(a)))
        for i, a in enumerate(np.arange(4) * math.pi / 2)
    )
    result, cfg = _run(Scenario("cross", robots), 40.0)
    assert result.min_separation_m >= cfg.safety_distance_m
    assert all(o.status.at_goal for o in result.outputs[-1].values())


def test_three_robot_formation_reaches_goal_in_formation():
    robots = (RobotSpec("l", start=(0, 0, 0)), RobotSpec("f1", start=(-1.5, 0.5, 0)), RobotSpec("f2", start=(-0.5, -1.5, 0)))
    formation = Formation(
        leader="l",
        offsets={"l": (0, 0), "f1": (-1, 1), "f2": (-1, -1)},
        topology={"l": (), "f1": ("l",), "f2": ("l", "f1")},
        hears_leader=("f1",),
        waypoints=((4.0, 0.0), (8.0, 3.0)),
    )
    result, cfg = _run(Scenario("form", robots, formation=formation), 35.0)
    assert result.min_separation_m >= cfg.safety_distance_m
    final = result.outputs[-1]
    assert all(o.status.at_goal for o in final.values())
    pos = result.final_positions()
    heading = math.atan2(3.0, 4.0)  # last leg of the path
    rot = np.array([[math.cos(heading), -math.sin(heading)], [math.sin(heading), math.cos(heading)]])
    np.testing.assert_allclose(pos["l"], [8.0, 3.0], atol=0.3)
    for rid, off in (("f1", (-1, 1)), ("f2", (-1, -1))):
        np.testing.assert_allclose(pos[rid], pos["l"] + rot @ np.array(off), atol=0.3)


def test_formation_passes_a_crossing_obstacle_safely():
    from scenarios.model import MovingObstacle, World

    robots = (RobotSpec("l", start=(-4, 0.5, 0)), RobotSpec("f", start=(-4, -0.5, 0)))
    formation = Formation(leader="l", offsets={"l": (0, 0), "f": (0, -1)}, topology={"f": ()}, hears_leader=("f",), waypoints=((4.0, 0.5),))
    mover = MovingObstacle(waypoints=((0.0, 3.2), (0.0, -3.2)), speed=1.0, radius=0.3, start_time_s=5.0)
    scenario = Scenario("chair", robots, world=World(moving=(mover,)), formation=formation)
    result, cfg = _run(scenario, 25.0)
    assert result.min_clearance_m >= cfg.obstacle_clearance_m
    assert result.min_separation_m >= cfg.safety_distance_m
    # Reached as the eval scores it (within the scenario's goal tolerance): a follower
    # that stops a few cm past its slot does not turn round for them (v_min = 0).
    assert all(o.status.formation_error_m <= scenario.goal_tolerance_m for o in result.outputs[-1].values())


def test_measured_speed_outside_the_model_range_is_planned_from_the_bound():
    sc = _goal_scenario()
    # No solve deadline: a cold first solve on a loaded machine can run past it and brake.
    cfg = config_for_scenario(sc, {"solve_deadline_s": math.inf})
    ctl = Controller(cfg, "a", sc)
    for k, v in enumerate((-0.4, 1.5)):
        out = ctl.step(np.array([0.0, 0.0, 0.0, v]), {}, None, 0.1 * k)
        _assert_finite(out)
        assert not out.status.mpc_fallback, out.status.mpc_status
        assert cfg.v_min <= out.forward_speed <= cfg.v_max


def test_neighbour_order_does_not_change_the_command_bit_for_bit():
    # In lockstep the order neighbours were first heard in is timing; a command that
    # depends on it (floating-point sums in another order) makes seeded runs differ.
    robots = (RobotSpec("a", start=(0.0, 0.0, 0.0), goal=(4.0, 0.0)),
              RobotSpec("b", start=(1.2, 0.5, math.pi), goal=(-3.0, 0.5)),
              RobotSpec("c", start=(1.0, -0.7, 2.5), goal=(-3.0, 2.0)),
              RobotSpec("d", start=(1.6, 0.1, -2.8), goal=(-3.0, -2.0)))
    sc = Scenario("crowd", robots)
    neighbours = {
        r.id: NeighbourInfo(state=np.array([*r.start, 0.3]), time_s=0.0,
                                  velocity=0.3 * np.array([math.cos(r.start[2]), math.sin(r.start[2])]))
        for r in robots[1:]
    }
    reordered = {k: neighbours[k] for k in ("d", "b", "c")}
    obstacles = Obstacles(points=np.array([[0.9, 0.9], [1.1, -1.4]]), velocities=np.zeros((2, 2)))
    for filter_name in ("sapie", "analytic"):
        # No solve deadline, as in lockstep: on a loaded machine a solve past it would
        # brake in one order and not the other, which is timing, not order.
        cfg = config_for_scenario(sc, {"safety_filter": filter_name, "solve_deadline_s": math.inf})
        outputs = []
        for order in (neighbours, reordered):
            ctl = Controller(cfg, "a", sc)
            x = np.array([0.0, 0.0, 0.0, 0.4])
            outs = [ctl.step(x, order, obstacles, 0.1 * k) for k in range(4)]
            outputs.append([(o.forward_speed, o.yaw_rate, o.plan.tobytes()) for o in outs])
        assert outputs[0] == outputs[1], filter_name


def _reference_observation(ctl, x, neighbours, obstacles):
    """Controller._observation written one neighbour at a time: the reference the vectorised
    one must match bit for bit."""
    states, vels = [], []
    for info in neighbours.values():
        s = np.asarray(info.state, dtype=float)
        if np.linalg.norm(s[:2] - x[:2]) <= ctl.config.sensing_radius_m:
            states.append(s)
            vels.append(info.world_velocity())
    obs = obstacles if obstacles is not None else Obstacles()
    return (np.array(states).reshape(-1, 4), np.array(vels).reshape(-1, 2),
            np.asarray(obs.points, dtype=float).reshape(-1, 2),
            np.asarray(obs.velocities, dtype=float).reshape(-1, 2))


def test_observation_matches_the_reference_bit_for_bit():
    sc = _goal_scenario()
    ctl = Controller(config_for_scenario(sc, {"safety_filter": "nominal"}), "a", sc)
    r = ctl.config.sensing_radius_m
    rng = np.random.default_rng(5)
    for i in range(300):
        x = np.array([*rng.normal(0, 3, 2), rng.uniform(-3, 3), rng.uniform(0, 0.8)])
        neighbours = {}
        for j in range(int(rng.integers(0, 9))):
            ang = rng.uniform(-np.pi, np.pi)
            # some exactly at the radius as float arithmetic sees it, where the last bit decides
            d = r if rng.random() < 0.3 else rng.uniform(0, 2 * r)
            state = np.array([x[0] + d * math.cos(ang), x[1] + d * math.sin(ang),
                              rng.uniform(-3, 3), rng.uniform(-0.2, 0.8)])
            choice = rng.integers(3)
            vel = None if choice == 0 else rng.normal(0, 0.5, 2)
            if choice == 2:
                vel[rng.integers(2)] = np.nan
            neighbours[f"n{j}"] = NeighbourInfo(state=state, time_s=0.0, velocity=vel)
        n_pts = int(rng.integers(0, 6))
        obstacles = None if i % 4 == 0 else Obstacles(rng.normal(0, 3, (n_pts, 2)), np.zeros((n_pts, 2)))
        obs = ctl._observation(x, neighbours, obstacles)
        want = _reference_observation(ctl, x, neighbours, obstacles)
        got = (obs.neighbour_states, obs.neighbour_velocities, obs.obstacle_points, obs.obstacle_velocities)
        for g, w in zip(got, want):
            assert g.shape == w.shape and np.array_equal(g, w), i


def test_a_formation_leader_walks_round_a_cylinder_on_its_path():
    from agent.routes import formation_route, segment_clearance
    from agent.safety import clearances
    from scenarios.model import Cylinder, World

    robots = (RobotSpec("l", start=(-4, 0.0, 0)), RobotSpec("f", start=(-5, -1.0, 0)))
    formation = Formation(leader="l", offsets={"l": (0, 0), "f": (-1, -1)}, topology={"f": ("l",)},
                          hears_leader=("f",), waypoints=((4.0, 0.0),))
    world = World(cylinders=(Cylinder(centre=(0.0, 0.1), radius=0.3),))
    scenario = Scenario("post", robots, world=world, formation=formation)
    assert formation_route(scenario, config_for_scenario(scenario, {"formation_routes": False})) is None
    cfg = config_for_scenario(scenario)
    route = formation_route(scenario, cfg)
    assert route[-1] == (4.0, 0.0) and len(route) > 1
    need = clearances(cfg)[1] + cfg.map_margin_m
    legs = list(zip(((-4.0, 0.0),) + route[:-1], route))
    assert min(segment_clearance(list(world.cylinders), a, b) for a, b in legs) >= need - 1e-9
    # It ends along the task's last leg, the heading the formation's slots are laid out in.
    (ax, ay), (gx, gy) = route[-2], route[-1]
    assert math.atan2(gy - ay, gx - ax) == pytest.approx(0.0, abs=1e-9) and gx - ax >= 2.0
    # The leader tracks that route, and a follower takes it as the formation's path.
    leader, follower = Controller(cfg, "l", scenario), Controller(cfg, "f", scenario)
    np.testing.assert_allclose(leader.reference.points[1:], np.array(route))
    np.testing.assert_allclose(follower.route[1:], np.array(route))
    # Closed loop on the planning model: the leader never comes within the clearance.
    result = simulate(scenario, cfg, 30.0)
    leader_path = result.states[:, list(result.robot_ids).index("l"), :2]
    gap = np.hypot(leader_path[:, 0] - 0.0, leader_path[:, 1] - 0.1) - 0.3
    assert gap.min() >= clearances(cfg)[1] - 0.02
    assert np.linalg.norm(leader_path[-1] - [4.0, 0.0]) < 0.3
