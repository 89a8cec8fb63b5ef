"""MPC-CLF: bounds, CLF decrease, warm start, braking fallback on bad input or failure."""

import dataclasses
import math

import numpy as np
import pytest

from agent import dynamics
from agent.config import ControllerConfig
from agent.mpc import MpcClf, braking_plan, clf_value

# The plans, not the wall clock: on a loaded machine a solve can run past the real-time
# deadline and fall back to braking (the deadline has its own test below).
NO_DEADLINE = math.inf


@pytest.fixture(scope="module")
def mpc():
    return MpcClf(ControllerConfig(solve_deadline_s=NO_DEADLINE))


def _moving_nominal(cfg, start, t0=0.0, speed=0.4):
    times = t0 + cfg.dt * np.arange(cfg.horizon + 1)
    xhat = np.zeros((cfg.horizon + 1, 4))
    xhat[:, 0] = start[0] + speed * times
    xhat[:, 1] = start[1]
    xhat[:, 3] = speed
    return xhat


def test_plan_respects_input_and_speed_bounds(mpc):
    cfg = mpc.config
    rng = np.random.default_rng(3)
    for _ in range(15):
        x0 = np.array([*rng.uniform(-2, 2, 2), rng.uniform(-np.pi, np.pi), rng.uniform(cfg.v_min, cfg.v_max)])
        xhat = _moving_nominal(cfg, rng.uniform(-4, 4, 2))
        res = mpc.solve(x0, xhat)
        assert np.all(np.isfinite(res.inputs)) and np.all(np.isfinite(res.states))
        assert np.all(res.inputs[:, 0] >= cfg.a_min - 1e-9) and np.all(res.inputs[:, 0] <= cfg.a_max + 1e-9)
        assert np.all(np.abs(res.inputs[:, 1]) <= cfg.omega_max + 1e-9)
        assert np.all(res.states[:, 3] >= cfg.v_min - 1e-3) and np.all(res.states[:, 3] <= cfg.v_max + 1e-3)
        np.testing.assert_allclose(res.states, dynamics.rollout(x0, res.inputs, cfg.dt))


def test_closed_loop_reduces_v_and_tracks(mpc):
    cfg = mpc.config
    mpc.reset()
    x = np.array([0.0, 0.0, 0.5, 0.0])
    values = []
    for k in range(100):
        res = mpc.solve(x, _moving_nominal(cfg, (1.0, 1.0), t0=k * cfg.dt))
        assert not res.fallback
        values.append(res.clf)
        x = dynamics.step(x, res.u, cfg.dt)
    assert values[0] > 1.0
    assert values[-1] < 0.01 * values[0]
    assert values[-1] < 0.01


def test_clf_constraint_holds_when_feasible(mpc):
    cfg = mpc.config
    mpc.reset()
    x0 = np.array([0.0, 0.0, 0.0, 0.4])
    xhat = _moving_nominal(cfg, (0.3, 0.02), speed=0.3)  # close and slower: a feasible decrease
    for _ in range(3):  # in operation every solve is warm-started from the previous one
        res = mpc.solve(x0, xhat)
    assert not res.slack_active
    v = [clf_value(res.states[k], xhat[k], cfg) for k in range(cfg.horizon + 1)]
    for k in range(cfg.horizon):
        assert v[k + 1] <= (1 - cfg.beta * cfg.dt) * v[k] + 1e-4


def test_slack_reported_when_decrease_is_impossible(mpc):
    cfg = mpc.config
    mpc.reset()
    # A nominal state 20 m away: V cannot shrink 1-beta*dt per step at v_max.
    res = mpc.solve(np.array([0.0, 0.0, 0.0, 0.0]), _moving_nominal(cfg, (20.0, 0.0), speed=0.0))
    assert not res.fallback
    assert res.slack_active and res.slack > cfg.slack_active_tol


@pytest.mark.parametrize("bad", ["nan_state", "nan_nominal", "shape"])
def test_bad_input_gives_braking_fallback(mpc, bad):
    cfg = mpc.config
    x0 = np.array([0.0, 0.0, 0.0, 0.6])
    xhat = _moving_nominal(cfg, (1.0, 0.0))
    if bad == "nan_state":
        x0[1] = np.nan
    elif bad == "nan_nominal":
        xhat[3, 0] = np.inf
    else:
        xhat = xhat[:-2]
    res = mpc.solve(x0, xhat)
    assert res.fallback
    assert np.all(np.isfinite(res.u)) and np.all(np.isfinite(res.inputs)) and np.all(np.isfinite(res.states))
    assert res.u[0] < 0 and res.u[1] == 0.0  # braking, no turning


def test_late_solve_gives_braking_fallback():
    cfg = dataclasses.replace(ControllerConfig(), solve_deadline_s=1e-9)  # every solve is late
    mpc = MpcClf(cfg)
    res = mpc.solve(np.array([0.0, 0.0, 0.0, 0.5]), _moving_nominal(cfg, (2.0, 0.0)))
    assert res.fallback and "late" in res.status
    np.testing.assert_allclose(res.inputs, braking_plan(np.array([0.0, 0.0, 0.0, 0.5]), cfg)[0])


def test_braking_plan_stops_within_bounds():
    cfg = ControllerConfig(solve_deadline_s=NO_DEADLINE)
    inputs, states = braking_plan(np.array([0.0, 0.0, 0.0, 0.8]), cfg)
    assert states[-1, 3] == pytest.approx(cfg.v_min)
    assert np.all(inputs[:, 0] >= cfg.a_min) and np.all(inputs[:, 1] == 0)


@pytest.mark.parametrize("solver", ["sqp-qrqp", "sqp-osqp", "ipopt"])
def test_alternative_solvers_give_feasible_plans(solver):
    cfg = ControllerConfig(solver=solver, solve_deadline_s=NO_DEADLINE)
    mpc = MpcClf(cfg)
    res = mpc.solve(np.array([0.0, 0.0, 0.0, 0.2]), _moving_nominal(cfg, (1.0, 0.5)))
    assert not res.fallback, res.status
    assert np.all(res.states[:, 3] <= cfg.v_max + 1e-3) and np.all(res.states[:, 3] >= cfg.v_min - 1e-3)
    assert np.all(np.abs(res.inputs[:, 1]) <= cfg.omega_max + 1e-9)


def _avoid(points, radius, neighbours=None, n_radius=0.85):
    from agent.mpc import AvoidSet

    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    nb = np.zeros((0, 13, 2)) if neighbours is None else np.asarray(neighbours, dtype=float)
    return AvoidSet(pts, np.zeros_like(pts), np.full(len(pts), radius), nb, np.full(len(nb), n_radius))


def test_avoidance_plans_round_an_obstacle_the_nominal_runs_through():
    cfg = ControllerConfig(solve_deadline_s=NO_DEADLINE)
    x0 = np.array([0.0, -0.05, 0.0, 0.5])
    xhat = _moving_nominal(cfg, (1.5, 0.0), speed=0.5)
    obstacle = [[0.9, 0.0], [0.9, 0.15], [0.9, -0.15]]  # a small wall across the nominal's line
    blind = MpcClf(cfg.replace(mpc_avoid_weight=0.0)).solve(x0, xhat, avoid=_avoid(obstacle, 0.55))
    aware = MpcClf(cfg).solve(x0, xhat, avoid=_avoid(obstacle, 0.55))

    def clearance(states):
        return float(np.min(np.linalg.norm(states[:, None, :2] - np.array(obstacle)[None], axis=2)))

    assert not aware.fallback
    assert clearance(blind.states) < 0.3  # the paper's MPC drives straight at it...
    assert clearance(aware.states) > clearance(blind.states) + 0.1  # ...the aware one swerves
    assert aware.states[-1, 1] < -0.05  # to the side the robot already stands on (right)


def test_avoidance_keeps_the_plan_off_a_neighbours_predicted_path():
    cfg = ControllerConfig(solve_deadline_s=NO_DEADLINE)
    x0 = np.array([0.0, 0.0, 0.0, 0.5])
    xhat = _moving_nominal(cfg, (1.0, 0.0), speed=0.5)
    times = cfg.dt * np.arange(cfg.horizon + 1)
    crossing = np.stack([np.full_like(times, 0.9), 0.6 - 0.8 * times], axis=1)[None]  # walks across, -y
    blind = MpcClf(cfg.replace(mpc_avoid_weight=0.0)).solve(x0, xhat)
    aware = MpcClf(cfg).solve(x0, xhat, avoid=_avoid(np.zeros((0, 2)), 0.5, crossing))
    gap = lambda s: float(np.min(np.linalg.norm(s[1:, :2] - crossing[0, 1:], axis=1)))  # noqa: E731
    assert gap(aware.states) > gap(blind.states) + 0.05
