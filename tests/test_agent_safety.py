"""The safety-filter contract and the analytic (hand-written CBF) and nominal filters."""

import dataclasses
import math

import numpy as np
import pytest

from agent import dynamics
from agent.config import ControllerConfig
from agent.filters import FILTER_NAMES, make_filter
from agent.safety import (FilterResult, Observation, SafetyFilter, barrier_now, clearances, footprint_clearance,
                          gather_others, input_bounds, solve_filter_qp)

CFG = ControllerConfig()


def _obs(state, neighbours=(), points=(), point_vel=None):
    nb = np.array(neighbours, dtype=float).reshape(-1, 4)
    pts = np.array(points, dtype=float).reshape(-1, 2)
    return Observation(
        state=np.array(state, dtype=float),
        neighbour_states=nb,
        neighbour_velocities=dynamics.velocity(nb).reshape(-1, 2),
        obstacle_points=pts,
        obstacle_velocities=np.zeros_like(pts) if point_vel is None else np.array(point_vel, dtype=float).reshape(-1, 2),
    )


def test_make_filter_by_name():
    assert FILTER_NAMES == ("sapie", "analytic", "nominal", "orca", "cbf-qp")
    for name in FILTER_NAMES:
        f = make_filter(name, CFG)
        assert isinstance(f, SafetyFilter) and f.name == name
    with pytest.raises(ValueError, match="valid: sapie, analytic, nominal, orca, cbf-qp"):
        make_filter("magic", CFG)


def test_nominal_filter_passes_through_within_bounds():
    f = make_filter("nominal", CFG)
    res = f.filter(_obs([0, 0, 0, 0.5], neighbours=[[0.7, 0, np.pi, 0.5]]), np.array([0.5, 0.2]))
    assert isinstance(res, FilterResult)
    np.testing.assert_allclose(res.u, [0.5, 0.2])
    assert not res.active and res.correction == 0.0 and res.h < 0.5
    clipped = f.filter(_obs([0, 0, 0, 0.5]), np.array([10.0, -10.0]))
    lo, hi = input_bounds(np.array([0, 0, 0, 0.5]), CFG)
    np.testing.assert_allclose(clipped.u, np.clip([10.0, -10.0], lo, hi))


@pytest.mark.parametrize("name", ["nominal", "analytic", "orca", "cbf-qp"])
def test_output_is_finite_and_bounded_for_any_input(name):
    f = make_filter(name, CFG)
    rng = np.random.default_rng(5)
    for k in range(60):
        state = [*rng.uniform(-1, 1, 2), rng.uniform(-4, 4), rng.uniform(CFG.v_min, CFG.v_max)]
        nb = [[*rng.uniform(-2, 2, 2), rng.uniform(-4, 4), rng.uniform(0, 0.8)] for _ in range(rng.integers(0, 4))]
        pts = rng.uniform(-2, 2, (rng.integers(0, 30), 2))
        u_nom = rng.normal(size=2) * 3
        if k % 7 == 0:
            u_nom[k % 2] = np.nan
        res = f.filter(_obs(state, nb, pts), u_nom)
        lo, hi = input_bounds(np.array(state), CFG)
        assert res.u.shape == (2,) and np.all(np.isfinite(res.u))
        assert np.all(res.u >= lo - 1e-9) and np.all(res.u <= hi + 1e-9)
        assert np.isfinite(res.h) and np.isfinite(res.correction)


def test_analytic_filter_inactive_when_far():
    f = make_filter("analytic", CFG)
    res = f.filter(_obs([0, 0, 0, 0.5], neighbours=[[0, 2.5, 0, 0.5]]), np.array([0.3, 0.1]))
    assert not res.active and not res.braking
    np.testing.assert_allclose(res.u, [0.3, 0.1])


def test_analytic_filter_brakes_for_a_wall_ahead():
    f = make_filter("analytic", CFG)
    wall = [[0.8, y] for y in np.linspace(-1, 1, 21)]
    res = f.filter(_obs([0, 0, 0, 0.8], points=wall), np.array([1.0, 0.0]))
    assert res.active and res.u[0] < 0


def _simulate_pair(filter_name, steps, starts, accelerate=True, cfg=CFG):
    """Two robots on the planning model, each wanting to drive straight (û = full speed
    ahead), both filtered; returns the smallest centre distance."""
    f = make_filter(filter_name, cfg)
    x = [np.array(s, dtype=float) for s in starts]
    closest = np.inf
    for _ in range(steps):
        u = []
        for i in range(2):
            other = x[1 - i]
            obs = _obs(x[i], neighbours=[other])
            u_nom = np.array([cfg.a_max if accelerate else 0.0, 0.0])
            u.append(f.filter(obs, u_nom).u)
        x = [dynamics.step(x[i], u[i], cfg.dt) for i in range(2)]
        for xi in x:
            xi[3] = np.clip(xi[3], cfg.v_min, cfg.v_max)
        closest = min(closest, float(np.linalg.norm(x[0][:2] - x[1][:2])))
    return closest


def test_head_on_pair_never_violates_the_safety_distance():
    closest = _simulate_pair("analytic", 60, [[-2.0, 0.0, 0.0, 0.8], [2.0, 0.0, np.pi, 0.8]])
    assert closest >= CFG.safety_distance_m
    # Without a filter the same pair collides: the test can fail.
    assert _simulate_pair("nominal", 60, [[-2.0, 0.0, 0.0, 0.8], [2.0, 0.0, np.pi, 0.8]]) < CFG.safety_distance_m


def test_slightly_offset_head_on_pair_is_safe():
    closest = _simulate_pair("analytic", 60, [[-2.0, 0.05, 0.0, 0.8], [2.0, -0.05, np.pi, 0.8]])
    assert closest >= CFG.safety_distance_m


def test_crossing_obstacle_is_avoided():
    """A point obstacle crossing the robot's path at 1 m/s: the robot stops short of it."""
    f = make_filter("analytic", CFG)
    x = np.array([-2.0, 0.0, 0.0, 0.5])
    obstacle = np.array([0.0, 2.5])
    vel = np.array([0.0, -1.0])
    closest = np.inf
    for _ in range(60):
        res = f.filter(_obs(x, points=[obstacle], point_vel=[vel]), np.array([0.3, 0.0]))
        x = dynamics.step(x, res.u, CFG.dt)
        x[3] = np.clip(x[3], CFG.v_min, CFG.v_max)
        obstacle = obstacle + vel * CFG.dt
        closest = min(closest, float(np.linalg.norm(x[:2] - obstacle)))
    assert closest >= CFG.obstacle_clearance_m


def test_barrier_is_velocity_aware():
    far_slow, _ = barrier_now(_obs([0, 0, 0, 0.1], points=[[1.0, 0.0]]), CFG)
    far_fast, _ = barrier_now(_obs([0, 0, 0, 0.8], points=[[1.0, 0.0]]), CFG)
    assert far_fast[0] < far_slow[0]
    # Driving away from it, speed does not hurt.
    away, _ = barrier_now(_obs([0, 0, np.pi, 0.8], points=[[1.0, 0.0]]), CFG)
    # (The point is then behind it: the footprint's rear, the knees, is what keeps away.)
    assert away[0] == pytest.approx(1.0 - CFG.footprint_rear_m - footprint_clearance(CFG))


def test_two_variable_qp_is_exact():
    # min (a-1)^2 + (w-1)^2 s.t. a + w <= 1 (i.e. -a - w >= -1): optimum (0.5, 0.5).
    u = solve_filter_qp(np.array([1.0, 1.0]), np.array([[-1.0, -1.0]]), np.array([-1.0]),
                        np.array([-2.0, -2.0]), np.array([2.0, 2.0]), 1.0)
    np.testing.assert_allclose(u, [0.5, 0.5], atol=1e-9)
    # Infeasible together with the box.
    assert solve_filter_qp(np.zeros(2), np.array([[1.0, 0.0]]), np.array([5.0]),
                           np.array([-1.0, -1.0]), np.array([1.0, 1.0]), 1.0) is None


def test_filter_contract_is_frozen():
    res = make_filter("analytic", CFG).filter(_obs([0, 0, 0, 0.0]), np.zeros(2))
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.h = 1.0  # type: ignore[misc]


def _reference_others(obs, config, neighbour_centres=True):
    """gather_others written step by step (more numpy calls): the reference the faster one
    must match bit for bit."""
    state = np.asarray(obs.state, dtype=float)
    nb, nv = obs.neighbour_states.reshape(-1, 4), obs.neighbour_velocities.reshape(-1, 2)
    op, ov = obs.obstacle_points.reshape(-1, 2), obs.obstacle_velocities.reshape(-1, 2)
    d_nb, d_ob = clearances(config)
    if not neighbour_centres:  # the guard: each neighbour once, braking
        nb_pos, nb_vel, nb_theta = nb[:, :2], nv, nb[:, 2]
        nb_coop = np.ones(len(nb), dtype=bool)
    elif config.cbf_neighbour_either:
        nb_pos, nb_vel = np.vstack([nb[:, :2], nb[:, :2]]), np.vstack([nv, nv])
        nb_theta = np.concatenate([nb[:, 2], nb[:, 2]])
        nb_coop = np.concatenate([np.zeros(len(nb), dtype=bool), np.ones(len(nb), dtype=bool)])
    else:
        nb_pos, nb_vel, nb_theta = nb[:, :2], nv, nb[:, 2]
        nb_coop = np.full(len(nb), config.cbf_neighbour_braking)
    pos, vel = np.vstack([nb_pos, op]), np.vstack([nb_vel, ov])
    D = np.concatenate([np.full(len(nb_pos), d_nb if neighbour_centres else -np.inf), np.full(len(op), d_ob)])
    coop = np.concatenate([nb_coop, np.zeros(len(op), dtype=bool)])
    nb_body = np.isfinite(nb_theta) & config.neighbour_footprint_barrier
    body = np.concatenate([np.zeros(len(nb_theta), dtype=bool), np.full(len(op), config.footprint_barrier)])
    robot_body = np.concatenate([nb_body, np.zeros(len(op), dtype=bool)])
    theta = np.concatenate([np.where(nb_body, nb_theta, 0.0), np.zeros(len(op))])
    vel = np.where(np.isfinite(vel), vel, 0.0)
    keep = np.all(np.isfinite(pos), axis=1)
    keep &= np.linalg.norm(np.where(np.isfinite(pos), pos, 0.0) - state[:2], axis=1) <= config.sensing_radius_m
    if not neighbour_centres:
        keep &= np.concatenate([nb_body, np.ones(len(op), dtype=bool)])
    return pos[keep], vel[keep], D[keep], coop[keep], body[keep], robot_body[keep], theta[keep]


@pytest.mark.parametrize("footprint,robots,centres", [(True, True, True), (False, False, True), (True, True, False),
                                                      (True, False, False)])
@pytest.mark.parametrize("either,braking", [(True, False), (False, False), (False, True)])
def test_gather_others_matches_the_reference_bit_for_bit(either, braking, footprint, robots, centres):
    cfg = dataclasses.replace(CFG, cbf_neighbour_either=either, cbf_neighbour_braking=braking,
                              footprint_barrier=footprint, neighbour_footprint_barrier=robots)
    rng = np.random.default_rng(11)
    for _ in range(200):
        state = np.array([*rng.normal(0, 2, 2), rng.uniform(-3, 3), rng.uniform(0, 0.8)])
        n_nb, n_ob = int(rng.integers(0, 6)), int(rng.integers(0, 20))
        nb = np.hstack([state[:2] + rng.uniform(-4, 4, (n_nb, 2)), rng.uniform(-3, 3, (n_nb, 2))])
        op = state[:2] + rng.uniform(-4, 4, (n_ob, 2))
        nv, ov = rng.normal(0, 0.5, (n_nb, 2)), rng.normal(0, 0.2, (n_ob, 2))
        for a in (nb, nv, op, ov):
            if a.size and rng.random() < 0.3:
                a.flat[rng.integers(a.size)] = rng.choice([np.nan, np.inf])
        obs = Observation(state=state, neighbour_states=nb, neighbour_velocities=nv,
                          obstacle_points=op, obstacle_velocities=ov)
        got = gather_others(obs, cfg, centres)
        fields = (got.pos, got.vel, got.D, got.cooperative, got.body, got.robot_body, got.theta)
        for g, w in zip(fields, _reference_others(obs, cfg, centres)):
            assert g.dtype == w.dtype and np.array_equal(g, w)


def _outline_samples(x, y, theta, front, rear, half_width, n=400):
    """Points densely along a footprint rectangle's boundary (world frame, m)."""
    t = np.linspace(0.0, 1.0, n)
    body = np.vstack([np.column_stack([front - t * (front + rear), np.full(n, sign * half_width)]) for sign in (1, -1)]
                     + [np.column_stack([np.full(n, end), -half_width + 2 * half_width * t]) for end in (front, -rear)])
    c, s = math.cos(theta), math.sin(theta)
    return np.column_stack([x + c * body[:, 0] - s * body[:, 1], y + s * body[:, 0] + c * body[:, 1]])


def test_footprints_distance_is_the_gap_between_the_two_rectangles():
    """Against brute force (boundary samples of both rectangles) over random poses of an
    XG Black next to an XG; nose to tail the gap is centre distance minus front (with the
    room the other needs to turn) and rear."""
    from agent.safety import footprints_distance, turn_room

    cfg = dataclasses.replace(CFG, footprint_front_m=0.25, footprint_rear_m=0.435, footprint_half_width_m=0.19,
                              neighbour_footprint_front_m=0.23, neighbour_footprint_rear_m=0.40,
                              neighbour_footprint_half_width_m=0.155)
    room = turn_room(cfg)
    assert room == pytest.approx(math.hypot(0.40, 0.155) - 0.40)
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(300):
        me = (0.0, 0.0, rng.uniform(-math.pi, math.pi))
        other = (*rng.uniform(-1.5, 1.5, 2), rng.uniform(-math.pi, math.pi))
        got = footprints_distance(np.array([[[-other[0]]]]), np.array([[[-other[1]]]]), np.array([me[2]]),
                                  np.array([other[2]]), cfg)[0, 0, 0]
        a = _outline_samples(*me, 0.25 + room, 0.435, 0.19)
        b = _outline_samples(*other, 0.23, 0.40, 0.155)
        brute = np.min(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2))
        if got > 0:
            assert got == pytest.approx(brute, abs=3e-3)
            checked += 1
        else:
            assert brute < 3e-3  # overlapping rectangles touch at their boundaries
    assert checked > 100
    nose_to_tail = footprints_distance(np.array([[[-0.8]]]), np.zeros((1, 1, 1)), np.zeros(1), np.zeros(1), cfg)
    assert nose_to_tail[0, 0, 0] == pytest.approx(0.8 - 0.25 - room - 0.40)


def _turn_past(point, config, steps=40, w_start=0.0, nominal=None):
    """A robot standing at the origin (heading 0), its yaw rate ``w_start`` and slewing at
    the locomotion's 2.5 rad/s^2 towards each filtered command, asked by ``nominal(k)``
    (default: turn right at full rate) to turn past an obstacle point: the closest its
    footprint comes to the point (m)."""
    from agent.safety import AnalyticFilter, footprint_distance

    nominal = nominal or (lambda k: -config.omega_max)
    filt, theta, w_robot, w_cmd, closest = AnalyticFilter(config), 0.0, w_start, w_start, np.inf
    step = 2.5 * config.dt
    for k in range(steps):
        obs = Observation(np.array([0.0, 0.0, theta, 0.0]), np.zeros((0, 4)), np.zeros((0, 2)),
                          np.array([point]), np.zeros((1, 2)), yaw_rate_command=w_cmd,
                          yaw_rate=w_robot if config.turn_sweep_accel_rad_s2 > 0 else None)
        w_cmd = float(filt.filter(obs, np.array([0.0, nominal(k)])).u[1])
        w_robot += min(max(w_cmd - w_robot, -step), step)
        theta += w_robot * config.dt
        d = footprint_distance(np.array([[[point[0]]]]), np.array([[[point[1]]]]), np.array([theta]), config)
        closest = min(closest, float(d[0, 0, 0]))
    return closest


def test_the_footprint_barrier_takes_the_turn_the_robot_makes_while_its_yaw_rate_slews_down():
    # A point 0.5 m to the left: turning right swings the rear into it. The robot cannot
    # stop turning at once, so a barrier that holds the heading lets it in past the margin.
    from agent.safety import footprint_clearance

    config = ControllerConfig(turn_sweep_accel_rad_s2=2.5)  # the locomotion's yaw slew
    assert _turn_past((0.0, 0.5), config) >= footprint_clearance(config) - 1e-6
    assert _turn_past((0.0, 0.5), config.replace(turn_sweep_accel_rad_s2=0.0)) < footprint_clearance(config) - 0.005


def test_barrier_next_takes_the_turn_a_spinning_robot_still_makes_before_it_stops():
    from agent.safety import Others, barrier_next

    config = ControllerConfig(turn_sweep_accel_rad_s2=2.5)
    # One obstacle point off the footprint's rear right corner.
    others = Others(np.array([[-0.45, -0.45]]), np.zeros((1, 2)), np.array([0.0]), np.zeros(1, bool),
                    np.ones(1, bool), np.zeros(1, bool), np.zeros(1))
    state = np.array([0.0, 0.0, 0.0, 0.0])
    turns = np.array([[0.0, -1.5], [0.0, 1.5]])
    # Spinning left at 1.5 rad/s, even a hard-right command leaves the robot turning left
    # at 1.25 rad/s after one step, and 0.31 rad more before it stops: the rear swings
    # towards the point. Held headings do not see it.
    swept = barrier_next(state, turns, others, config, yaw_rate=1.5)[:, 0]
    held = barrier_next(state, turns, others, config.replace(turn_sweep_accel_rad_s2=0.0))[:, 0]
    assert swept[0] < held[0] - 0.08
    assert swept[1] < held[1] - 0.03
    # Against another robot's footprint the heading is held (both robots keep that one).
    robot = Others(np.array([[-0.45, -0.75]]), np.zeros((1, 2)), np.array([-np.inf]), np.ones(1, bool),
                   np.zeros(1, bool), np.ones(1, bool), np.zeros(1))
    np.testing.assert_array_equal(barrier_next(state, turns, robot, config, yaw_rate=1.5),
                                  barrier_next(state, turns, robot, config.replace(turn_sweep_accel_rad_s2=0.0)))


def test_the_turn_sweep_is_the_heading_turned_while_slewing_to_zero():
    from agent.safety import Others, backup_barrier, turn_profile

    config = ControllerConfig(turn_sweep_accel_rad_s2=2.5)
    tau = np.linspace(0.0, 2.0, 21)
    np.testing.assert_allclose(turn_profile(np.array([1.5, -1.0, 0.0]), tau, config)[:, -1], [0.45, -0.2, 0.0])
    # 0: the heading is held whatever the yaw rate.
    held = config.replace(turn_sweep_accel_rad_s2=0.0)
    point = Others(np.array([[-0.45, -0.45]]), np.zeros((1, 2)), np.array([0.0]), np.zeros(1, bool),
                   np.ones(1, bool), np.zeros(1, bool), np.zeros(1))
    args = (np.zeros((1, 2)), np.zeros(1), np.zeros(1), point, 0.0, held)
    assert backup_barrier(*args, np.array([1.5]))[0, 0] == backup_barrier(*args)[0, 0]


def test_the_fallback_never_trades_a_body_clearance_for_the_centre_spacing():
    # A neighbour beside the robot, its centre 0.58 m away (inside the 0.6 m spacing, which
    # no input restores in one step), an obstacle point ahead on the left, and a nominal
    # that turns hard right, towards the neighbour. Braking while turning right would gain
    # a little on the spacing but swing the nose into the neighbour's footprint; the
    # fallback brakes without breaking a footprint barrier that holds now.
    from agent.safety import AnalyticFilter, backup_barrier, barrier_next, gather_others

    config = ControllerConfig(fallback_keeps_bodies=True)
    state = np.array([0.0, 0.0, 0.0, 0.069])
    obs = Observation(state, np.array([[-0.025, -0.582, -2.622, 0.0]]), np.zeros((1, 2)),
                      np.array([[0.316, 0.212]]), np.zeros((1, 2)))
    others = gather_others(obs, config)
    _, body_now = backup_barrier(state[None, :2], state[2:3], state[3:4], others, 0.0, config, with_body=True)
    assert np.min(body_now) > 0.0
    out = AnalyticFilter(config).filter(obs, np.array([0.0, -config.omega_max]))
    assert out.braking
    _, body_next = barrier_next(state, out.u[None, :], others, config, with_body=True)
    assert np.min(body_next) >= -config.filter_tolerance_m
    # The worst margin alone (the default) turns right into it.
    default = AnalyticFilter(config.replace(fallback_keeps_bodies=False)).filter(obs, np.array([0.0, -config.omega_max]))
    _, body_default = barrier_next(state, default.u[None, :], others, config, with_body=True)
    assert np.min(body_default) < -0.01


def _wall(x, n=41):
    return [[x, y] for y in np.linspace(-1.0, 1.0, n)]


def test_the_fallback_backs_away_only_when_enabled_and_only_where_the_way_back_is_clear():
    from agent.safety import AnalyticFilter, barrier_next, gather_others

    # Stopped 0.36 m from a wall ahead: inside the clearance, every forward or turning
    # input keeps the barrier where it is at best, so the default stands pinned.
    obs = _obs([0.0, 0.0, 0.0, 0.0], points=_wall(0.36))
    stands = AnalyticFilter(CFG).filter(obs, np.array([0.5, 0.0]))
    assert stands.braking and stands.u[0] == 0.0
    config = CFG.replace(reverse_speed_m_s=0.2)
    backs = AnalyticFilter(config).filter(obs, np.array([0.5, 0.0]))
    assert backs.braking and backs.u[0] == config.a_min and backs.u[1] == 0.0
    others = gather_others(obs, config)
    h_stand, h_back = barrier_next(obs.state, np.vstack([stands.u, backs.u]), others, config).min(axis=1)
    assert h_back > h_stand + config.filter_tie_m
    # A second wall 0.40 m behind: backing away would close on it faster than the barrier
    # condition allows, so the robot stands.
    boxed = _obs([0.0, 0.0, 0.0, 0.0], points=_wall(0.36) + _wall(-0.40))
    assert AnalyticFilter(config).filter(boxed, np.array([0.5, 0.0])).u[0] == 0.0



def _random_scene(rng):
    """An observation with neighbours (some standing) and obstacle points (sometimes
    moving) around a robot that may be turning."""
    state = np.array([*rng.normal(0, 1, 2), rng.uniform(-3.5, 3.5), rng.choice([0.0, rng.uniform(-0.2, 1.2)])])
    n_nb, n_ob = int(rng.integers(0, 5)), int(rng.integers(0, 25))
    nb = np.hstack([state[:2] + rng.uniform(-2.5, 2.5, (n_nb, 2)), rng.uniform(-3, 3, (n_nb, 1)),
                    rng.uniform(0, 1, (n_nb, 1))])
    nv = rng.normal(0, 0.5, (n_nb, 2)) * (rng.random((n_nb, 1)) < 0.7)
    op = state[:2] + rng.uniform(-2.5, 2.5, (n_ob, 2))
    ov = np.zeros((n_ob, 2)) if rng.random() < 0.7 else rng.normal(0, 0.5, (n_ob, 2))
    yaw = None if rng.random() < 0.2 else float(rng.uniform(-1.5, 1.5))
    return Observation(state, nb, nv, op, ov, yaw_rate_command=yaw, yaw_rate=yaw)


@pytest.mark.parametrize("config", [CFG, CFG.replace(turn_sweep_accel_rad_s2=2.5),
                                    CFG.replace(cbf_neighbour_either=False, cbf_neighbour_braking=True)])
def test_backup_barrier_past_the_stop_matches_every_sample_bit_for_bit(config):
    # backup_barrier leaves out the samples after everything has stopped (they repeat the
    # last one). A far point that keeps moving makes it compute every sample; the
    # others' barriers must not change by a bit.
    from agent.safety import Others, backup_barrier, barrier_next, gather_others

    rng = np.random.default_rng(21)
    for _ in range(150):
        for centres in (True, False):
            obs = _random_scene(rng)
            o = gather_others(obs, config, centres)
            extra = (np.array([[50.0, 50.0]]), np.array([[0.3, 0.0]]), np.array([0.4]), np.zeros(1, bool),
                     np.zeros(1, bool), np.zeros(1, bool), np.zeros(1))
            fields = (o.pos, o.vel, o.D, o.cooperative, o.body, o.robot_body, o.theta)
            far = Others(*(np.concatenate([a, e]) for a, e in zip(fields, extra)))
            n = len(o.D)
            omega = None if obs.yaw_rate is None else np.array([obs.yaw_rate])
            state = obs.state
            for elapsed in (0.0, config.dt):
                got = backup_barrier(state[None, :2], state[2:3], state[3:4], o, elapsed, config, omega, with_body=True)
                full = backup_barrier(state[None, :2], state[2:3], state[3:4], far, elapsed, config, omega,
                                      with_body=True)
                for g, f in zip(got, full):
                    assert np.array_equal(g, f[:, :n])
            inputs = rng.uniform(-1.5, 1.5, (4, 2))
            assert np.array_equal(barrier_next(state, inputs, o, config, obs.yaw_rate),
                                  barrier_next(state, inputs, far, config, obs.yaw_rate)[:, :n])


def test_barriers_now_and_next_at_once_match_them_one_by_one_bit_for_bit():
    from agent.safety import barrier_next, barrier_now_and_next, gather_others

    rng = np.random.default_rng(22)
    for config in (CFG, CFG.replace(turn_sweep_accel_rad_s2=2.5)):
        for _ in range(150):
            centres = bool(rng.random() < 0.5)
            obs = _random_scene(rng)
            inputs = rng.uniform(-1.5, 1.5, (3, 2))
            h_now, others = barrier_now(obs, config, centres)
            h, hn = barrier_now_and_next(obs, inputs, gather_others(obs, config, centres), config)
            assert np.array_equal(h, h_now)
            assert np.array_equal(hn, barrier_next(obs.state, inputs, others, config, obs.yaw_rate))
