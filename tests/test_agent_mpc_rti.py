"""The real-time-iteration MPC backend (solver "rti-daqp", agent.rti): one Gauss-Newton QP
per tick converges to the converged SQP plan along a closed loop, keeps the bounds,
returns finite inputs, and falls back to braking when its QP fails."""

import numpy as np
import pytest

from agent import dynamics
from agent.config import ControllerConfig
from agent.mpc import MpcClf, braking_plan, clf_residuals, clf_value

# The same nominal futures and wall-clock policy as the SQP tests.
from test_agent_mpc import NO_DEADLINE, _moving_nominal  # noqa: E402


@pytest.fixture(scope="module")
def rti():
    return MpcClf(ControllerConfig(solver="rti-daqp", solve_deadline_s=NO_DEADLINE))


def test_default_solver_is_still_sqp():
    assert ControllerConfig().solver == "sqp-daqp"


def test_clf_residuals_square_to_the_clf():
    cfg = ControllerConfig()
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, xhat = rng.uniform(-3, 3, 4), rng.uniform(-3, 3, 4)
        assert sum(r**2 for r in clf_residuals(x, xhat, cfg)) == pytest.approx(clf_value(x, xhat, cfg), rel=1e-12)


def test_rti_converges_to_the_sqp_plan_along_a_closed_loop(rti):
    """Same states for both: the RTI drives the loop, a 30-iteration SQP solves each tick's
    problem to convergence. After a few ticks one QP per tick is as good as converging."""
    cfg = rti.config
    sqp = MpcClf(cfg.replace(solver="sqp-daqp", sqp_max_iter=30))
    rti.reset()
    x = np.array([0.0, 0.0, 0.3, 0.2])
    first, plan = [], []
    for k in range(40):
        xhat = _moving_nominal(cfg, (0.5, 0.4), t0=k * cfg.dt)
        r, s = rti.solve(x, xhat), sqp.solve(x, xhat)
        assert not r.fallback and not s.fallback, (r.status, s.status)
        assert r.status.startswith("rti: ") and (k == 0) == (r.status != "rti: 1 iteration(s)"), r.status
        if k >= 5:
            first.append(np.max(np.abs(r.u - s.u)))
            plan.append(np.max(np.abs(r.inputs - s.inputs)))
        x = dynamics.step(x, r.u, cfg.dt)
    assert max(first) < 0.01, first  # m/s^2 and rad/s
    assert max(plan) < 0.05, plan
    assert np.median(first) < 0.003, first


def test_rti_plans_respect_input_and_speed_bounds(rti):
    cfg = rti.config
    rng = np.random.default_rng(3)
    rti.reset()
    for _ in range(15):  # unrelated problems one after the other: the warm start is poor
        x0 = np.array([*rng.uniform(-2, 2, 2), rng.uniform(-np.pi, np.pi), rng.uniform(cfg.v_min, cfg.v_max)])
        res = rti.solve(x0, _moving_nominal(cfg, rng.uniform(-4, 4, 2)), omega_prev=float(rng.uniform(-1, 1)))
        assert np.all(np.isfinite(res.u)) and np.all(np.isfinite(res.inputs)) and np.all(np.isfinite(res.states))
        assert np.all(res.inputs[:, 0] >= cfg.a_min - 1e-9) and np.all(res.inputs[:, 0] <= cfg.a_max + 1e-9)
        assert np.all(np.abs(res.inputs[:, 1]) <= cfg.omega_max + 1e-9)
        assert np.all(res.states[:, 3] >= cfg.v_min - 1e-3) and np.all(res.states[:, 3] <= cfg.v_max + 1e-3)
        np.testing.assert_allclose(res.states, dynamics.rollout(x0, res.inputs, cfg.dt))


def test_rti_keeps_the_yaw_slew_limit():
    cfg = ControllerConfig(solver="rti-daqp", solve_deadline_s=NO_DEADLINE, yaw_accel_max=3.0)
    mpc = MpcClf(cfg)
    x0 = np.array([0.0, 0.0, 0.0, 0.3])
    xhat = _moving_nominal(cfg, (0.5, 1.5), speed=0.3)  # to the left: wants a hard turn
    res = mpc.solve(x0, xhat, omega_prev=-0.5)
    slew = cfg.yaw_accel_max * cfg.dt
    w = np.concatenate([[-0.5], res.inputs[:, 1]])
    assert not res.fallback and np.all(np.abs(np.diff(w)) <= slew + 1e-6), np.diff(w)


def test_rti_clf_constraint_holds_when_feasible(rti):
    cfg = rti.config
    rti.reset()
    x0 = np.array([0.0, 0.0, 0.0, 0.4])
    xhat = _moving_nominal(cfg, (0.3, 0.02), speed=0.3)
    res = rti.solve(x0, xhat)
    assert not res.slack_active
    v = [clf_value(res.states[k], xhat[k], cfg) for k in range(cfg.horizon + 1)]
    for k in range(cfg.horizon):
        assert v[k + 1] <= (1 - cfg.beta * cfg.dt) * v[k] + 1e-4


def test_rti_failed_qp_gives_braking_and_a_cold_restart(rti, monkeypatch):
    cfg = rti.config
    x0 = np.array([0.0, 0.0, 0.0, 0.5])
    xhat = _moving_nominal(cfg, (1.0, 0.0))
    rti.solve(x0, xhat)
    monkeypatch.setattr(rti._solver._daqp, "solve", lambda *a, **k: (np.zeros(36), 0.0, -1, {"lam": np.zeros(72)}))
    res = rti.solve(x0, xhat)
    assert res.fallback and "DAQP exit flag -1" in res.status
    np.testing.assert_allclose(res.inputs, braking_plan(x0, cfg)[0])
    monkeypatch.undo()
    res = rti.solve(x0, xhat)  # the warm start was dropped: iterates from scratch again
    assert not res.fallback and res.status != "rti: 1 iteration(s)", res.status


def test_plan_cost_ranks_the_converged_plan_first_and_flags_bound_violations():
    """MpcClf.plan_cost (what the do-mpc comparison costs plans with): a converged plan costs
    less than a perturbed one, and a plan outside the input bounds is reported so."""
    cfg = ControllerConfig(solve_deadline_s=NO_DEADLINE, sqp_max_iter=50)
    mpc = MpcClf(cfg)
    x0 = np.array([0.0, 0.0, 0.0, 0.3])
    xhat = _moving_nominal(cfg, (0.6, 0.3), speed=0.3)
    best = mpc.solve(x0, xhat)
    cost, violation = mpc.plan_cost(x0, xhat, best.inputs)
    assert violation == 0.0 and cost > 0
    lo, hi = np.array([cfg.a_min, -cfg.omega_max]), np.array([cfg.a_max, cfg.omega_max])
    for step in ([0.1, -0.1], [-0.1, 0.1], [0.0, 0.05]):  # other plans within the bounds cost more
        worse = np.clip(best.inputs + np.array(step), lo, hi)
        worse_cost, worse_violation = mpc.plan_cost(x0, xhat, worse)
        assert worse_violation == 0.0 and worse_cost > cost, step
    outside = best.inputs.copy()
    outside[3, 0] = cfg.a_max + 0.5
    assert mpc.plan_cost(x0, xhat, outside)[1] == pytest.approx(0.5)
