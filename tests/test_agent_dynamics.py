"""Planning model: one definition, numpy and CasADi agree; control-affine form."""

import math

import casadi as ca
import numpy as np
import pytest

from agent import dynamics


def test_numpy_and_casadi_step_agree():
    X, U = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    f = ca.Function("f", [X, U], [dynamics.step(X, U, 0.1, ca)])
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = rng.normal(size=4)
        u = rng.normal(size=2)
        np.testing.assert_allclose(np.asarray(f(x, u)).ravel(), dynamics.step(x, u, 0.1), atol=1e-12)


def test_control_affine_form():
    x = np.array([1.0, 2.0, 0.7, 0.4])
    u = np.array([0.3, -0.2])
    xdot = dynamics.continuous(x, u)
    expected = dynamics.drift(x) + dynamics.input_matrix(x) @ u
    np.testing.assert_allclose(xdot, expected)
    np.testing.assert_allclose(xdot, [0.4 * math.cos(0.7), 0.4 * math.sin(0.7), -0.2, 0.3])
    # Position rows of g are zero: u acts on heading and speed only (relative degree 2 for p).
    assert np.all(dynamics.input_matrix(x)[:2] == 0)


def test_step_matches_continuous_for_small_dt():
    x = np.array([0.0, 0.0, 0.3, 0.5])
    u = np.array([0.2, 0.4])
    dt = 1e-4
    np.testing.assert_allclose((dynamics.step(x, u, dt) - x) / dt, dynamics.continuous(x, u), atol=1e-3)


def test_straight_line_rollout_is_exact():
    states = dynamics.rollout(np.array([0.0, 0.0, 0.0, 0.0]), np.tile([1.0, 0.0], (10, 1)), 0.1)
    assert states[-1, 3] == pytest.approx(1.0)
    assert states[-1, 0] == pytest.approx(0.5)  # 1/2 a t^2


def test_wrap_angle():
    np.testing.assert_allclose(dynamics.wrap_angle(np.array([3 * math.pi, -3.5, 0.2])), [math.pi, 2 * math.pi - 3.5, 0.2])
    assert float(dynamics.wrap_angle(-math.pi)) == pytest.approx(math.pi)
