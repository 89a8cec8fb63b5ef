"""What the controller assumes about the legged robot: limits, the planning speed, yaw slew,
the formation frame of followers that do not hear the leader, creeping jams, and the
barrier against neighbours that may brake."""

import dataclasses
import math

import numpy as np
import pytest

from agent import dynamics
from agent.config import ControllerConfig, config_for_scenario
from agent.controller import Controller
from agent.deadlock import DeadlockResolver
from agent.mpc import MpcClf
from agent.neighbours import NeighbourInfo
from agent.nominal import nominal_state
from agent.perception import Obstacles
from agent.reference import nearest_segment_heading
from agent.safety import Observation, barrier_now, braking_input, footprint_clearance, input_bounds, turn_room
from scenarios.model import Formation, RobotSpec, Scenario
from simhost.gait import CommandLimits

CFG = ControllerConfig()


def test_planning_limits_match_the_robots_locomotion():
    limits = CommandLimits()
    assert CFG.a_max <= limits.accel_x and -CFG.a_min <= limits.accel_x
    assert CFG.cbf_brake_decel <= limits.accel_x  # the barrier's stop is one the robot makes
    assert CFG.omega_max <= limits.max_wz and CFG.v_max <= limits.max_vx


@pytest.mark.parametrize("bad", [{"speed_feedback_gain": 1.5}, {"follower_frame": "x"}, {"nominal_heading": "x"},
                                 {"yaw_accel_max": -1.0}, {"neighbour_margin_m": -0.1}])
def test_new_fields_are_validated(bad):
    with pytest.raises(ValueError):
        CFG.replace(**bad)


def _one_robot():
    sc = Scenario("one", (RobotSpec("a", start=(0.0, 0.0, 0.0), goal=(5.0, 0.0)),))
    return Controller(config_for_scenario(sc), "a", sc), config_for_scenario(sc)


def test_planning_speed_follows_the_last_command_not_the_noisy_measurement():
    ctl, cfg = _one_robot()
    state = np.zeros(4)
    ctl.step(state, {}, Obstacles(), 0.0)
    commanded = [ctl.step(np.array([0, 0, 0, 0.0]), {}, Obstacles(), 0.1 * k).forward_speed for k in range(1, 6)]
    v_cmd = commanded[-1]
    noisy = v_cmd + 0.1  # a measurement 0.1 m/s off (within the reset error)
    out = ctl.step(np.array([0.0, 0.0, 0.0, noisy]), {}, Obstacles(), 0.6)
    assert out.plan[0, 3] == pytest.approx(v_cmd + cfg.speed_feedback_gain * 0.1)
    # A robot that is not tracking its command at all (blocked, standing): the measurement.
    far = ctl.step(np.array([0.0, 0.0, 0.0, 0.0]), {}, Obstacles(), 0.7)
    far = ctl.step(np.array([0.0, 0.0, 0.0, far.forward_speed + cfg.speed_reset_error_m_s + 0.1]), {}, Obstacles(), 0.8)
    assert far.plan[0, 3] == pytest.approx(min(cfg.v_max, far.plan[0, 3]))


def test_command_rate_is_within_the_robots_slew():
    ctl, cfg = _one_robot()
    x = np.zeros(4)
    speeds = []
    for k in range(30):  # ideal tracking: the measurement equals the command
        out = ctl.step(x, {}, Obstacles(), 0.1 * k)
        x = np.array([*out.plan[1, :3], out.forward_speed])
        speeds.append(out.forward_speed)
    assert np.max(np.abs(np.diff(speeds))) <= CommandLimits().accel_x * cfg.dt + 1e-9


def test_yaw_slew_bounds_in_filter_box_and_mpc():
    cfg = CFG.replace(yaw_accel_max=2.5)
    lo, hi = input_bounds(np.array([0, 0, 0, 0.3]), cfg, yaw_rate_command=1.0)
    assert lo[1] == pytest.approx(0.75) and hi[1] == pytest.approx(1.25)
    assert braking_input(np.array([0, 0, 0, 0.3]), cfg, 1.0)[1] == pytest.approx(0.75)
    lo0, hi0 = input_bounds(np.array([0, 0, 0, 0.3]), cfg)
    assert lo0[1] == -cfg.omega_max and hi0[1] == cfg.omega_max  # unknown: no slew box
    mpc = MpcClf(cfg)
    xhat = np.zeros((cfg.horizon + 1, 4))
    xhat[:, 1] = 2.0  # far to the left: wants to turn hard
    res = mpc.solve(np.zeros(4), xhat, omega_prev=-1.0)
    w = np.concatenate([[-1.0], res.inputs[:, 1]])
    assert np.max(np.abs(np.diff(w))) <= cfg.yaw_accel_max * cfg.dt + 1e-6


def test_nominal_frame_and_heading_overrides():
    # One neighbour heading +y; the frame overridden to 0: the offset is not rotated.
    nb = np.array([[[1.0, 0.0, math.pi / 2, 0.5]]])
    xhat = nominal_state(nb, np.array([[-1.0, 0.0]]), np.array([1.0]), None, np.zeros(2), 0.0,
                         frame_heading=0.0, formation_heading=True)
    np.testing.assert_allclose(xhat, [[0.0, 0.0, 0.0, 0.5]], atol=1e-12)


def test_nearest_segment_heading():
    route = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]])
    assert nearest_segment_heading(route, np.array([1.0, -0.5])) == pytest.approx(0.0)
    assert nearest_segment_heading(route, np.array([4.5, 3.0])) == pytest.approx(math.pi / 2)
    assert nearest_segment_heading(route[:1], np.zeros(2)) is None


def _chain_scenario():
    # Leader L, f1 hears it, f2 only hears f1; the route runs along +x.
    robots = (RobotSpec("L", start=(0, 0, 0)), RobotSpec("f1", start=(-1, 1, 0)), RobotSpec("f2", start=(-2, 2, 0)))
    formation = Formation(leader="L", offsets={"f1": (-1.0, 1.0), "f2": (-2.0, 2.0)}, topology={"f1": ("L",), "f2": ("f1",)},
                          hears_leader=("f1",), waypoints=((10.0, 0.0),), cruise_speed=0.5)
    return Scenario("chain", robots, formation=formation)


def test_follower_without_the_leader_uses_the_route_frame_not_neighbour_headings():
    sc = _chain_scenario()
    # f1 exactly at its slot but turned 60 degrees (avoiding something): f2's slot stays put.
    f1 = NeighbourInfo(state=np.array([-1.0, 1.0, math.radians(60), 0.0]), time_s=0.0)
    ctl = Controller(config_for_scenario(sc), "f2", sc)
    out = ctl.step(np.array([-2.0, 2.0, 0.0, 0.0]), {"f1": f1}, Obstacles(), 0.0)
    assert out.status.formation_error_m == pytest.approx(0.0, abs=1e-9)
    paper = Controller(config_for_scenario(sc, {"follower_frame": "neighbours", "nominal_heading": "mean"}), "f2", sc)
    out = paper.step(np.array([-2.0, 2.0, 0.0, 0.0]), {"f1": f1}, Obstacles(), 0.0)
    assert out.status.formation_error_m > 0.5  # 1.41 m lever x 60 degrees


def test_creeping_counts_as_not_moving():
    resolver = DeadlockResolver(CFG)
    n = int(round(3 * CFG.deadlock_detect_s / CFG.dt))
    detected = False
    p = np.zeros(2)
    for k in range(n):  # commands alternate 0 and 0.2 m/s: 0.05 m/s on average
        speed = 0.2 if k % 2 else 0.0
        p = p + np.array([0.5 * speed * CFG.dt, 0.0])
        detected |= resolver.update(k * CFG.dt, speed, 1.0, p).detected
    assert detected
    steady = DeadlockResolver(CFG)
    p = np.zeros(2)
    for k in range(n):  # 0.3 m/s steadily: progress
        p = p + np.array([0.3 * CFG.dt, 0.0])
        assert not steady.update(k * CFG.dt, 0.3, 1.0, p).detected


def test_barrier_assumes_a_neighbour_ahead_may_brake():
    # Following a slower robot 1.2 m ahead (me 0.8 m/s, it 0.4 m/s), both braking at b:
    # I cover 0.8^2/2b = 0.32 m, it 0.4^2/2b = 0.08 m, so 0.96 m is left; had it kept its
    # speed the gap would not fall below 1.2 + 0.4*0.4 - (0.32 - 0.08) = 1.12 m.
    assert CFG.cbf_brake_decel == pytest.approx(1.0)
    me = np.array([0.0, 0.0, 0.0, 0.8])
    ahead = np.array([[1.2, 0.0, 0.0, 0.4]])
    obs = Observation(state=me, neighbour_states=ahead, neighbour_velocities=dynamics.velocity(ahead),
                      obstacle_points=np.zeros((0, 2)), obstacle_velocities=np.zeros((0, 2)))
    d = CFG.safety_distance_m + CFG.cbf_margin_m + CFG.neighbour_margin_m
    centres = CFG.replace(neighbour_footprint_barrier=False)
    keep = centres.replace(cbf_neighbour_either=False, cbf_neighbour_braking=False)
    h_keep, _ = barrier_now(obs, keep)
    h_either, _ = barrier_now(obs, centres)
    assert np.min(h_keep) == pytest.approx(1.12 - d, abs=0.01)  # sampled in tau
    assert np.min(h_either) == pytest.approx(0.96 - d, abs=0.01)
    # Nose to tail the footprints (with the turning room of the one ahead) need more than
    # the centre distance: the smaller barrier counts.
    reach = CFG.footprint_front_m + turn_room(CFG) + CFG.neighbour_footprint_rear_m + footprint_clearance(CFG)
    assert reach > d
    h_body, _ = barrier_now(obs, CFG.replace(cbf_neighbour_either=False))
    assert np.min(h_body) == pytest.approx(1.12 - reach, abs=0.01)
