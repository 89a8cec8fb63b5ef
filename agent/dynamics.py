"""Planning model (paper eq. 1): unicycle with a speed state, control-affine.

State x = (px m, py m, theta rad, v m/s), world frame, theta counter-clockwise from +x.
Input u = (a m/s^2, omega rad/s).

    x_dot = f(x) + g(x) u,   f(x) = (v cos theta, v sin theta, 0, 0),
                             g(x) = [[0, 0], [0, 0], [0, 1], [1, 0]]

Every function takes the array module as ``xp`` (``numpy`` or ``casadi``, or ``math`` for
plain floats in a tuple) so the numpy simulation/prediction, the CasADi MPC and the SAPIE
filter's per-tick rows share one definition.
"""

from __future__ import annotations

import math
from types import ModuleType
from typing import Any

import casadi as ca
import numpy as np

STATE_DIM = 4
INPUT_DIM = 2


def _stack(xp: ModuleType, items: list[Any]) -> Any:
    if xp is ca:
        return ca.vertcat(*items)
    if xp is math:  # a few scalars per tick: numpy's per-call cost would dominate
        return tuple(items)
    return np.array(items, dtype=float)


def drift(x: Any, xp: ModuleType = np) -> Any:
    """f(x): the input-free part of x_dot."""
    return _stack(xp, [x[3] * xp.cos(x[2]), x[3] * xp.sin(x[2]), 0 * x[3], 0 * x[3]])


def input_matrix(x: Any, xp: ModuleType = np) -> Any:
    """g(x) (4x2): how u = (a, omega) enters x_dot (constant for this model)."""
    g = [[0.0, 0.0], [0.0, 0.0], [0.0, 1.0], [1.0, 0.0]]
    return ca.DM(g) if xp is ca else np.array(g)


def continuous(x: Any, u: Any, xp: ModuleType = np) -> Any:
    """x_dot = f(x) + g(x) u."""
    if xp is ca:
        return drift(x, ca) + ca.mtimes(input_matrix(x, ca), u)
    return drift(x, np) + input_matrix(x, np) @ np.asarray(u, dtype=float)


def step(x: Any, u: Any, dt: float, xp: ModuleType = np) -> Any:
    """One discrete step of length dt s with u held constant (zero-order hold).

    Second-order (midpoint) discretisation: theta and v are integrated exactly, the
    position with the mid-step heading and mean speed. This is what the MPC predicts and
    what the plan published to neighbours contains.
    """
    theta_next = x[2] + dt * u[1]
    v_next = x[3] + dt * u[0]
    theta_mid = x[2] + 0.5 * dt * u[1]
    v_mean = 0.5 * (x[3] + v_next)
    return _stack(
        xp,
        [
            x[0] + dt * v_mean * xp.cos(theta_mid),
            x[1] + dt * v_mean * xp.sin(theta_mid),
            theta_next,
            v_next,
        ],
    )


def step_jacobian(x: Any, u: Any, dt: float) -> np.ndarray:
    """d step(x, u, dt) / d u (4, 2), numpy, for state x and input u (a, omega)."""
    th_mid = x[2] + 0.5 * dt * u[1]
    c, s = math.cos(th_mid), math.sin(th_mid)
    length = dt * x[3] + 0.5 * dt * dt * u[0]
    return np.array([[0.5 * dt * dt * c, -0.5 * dt * length * s],
                     [0.5 * dt * dt * s, 0.5 * dt * length * c],
                     [0.0, dt],
                     [dt, 0.0]])


def rollout(x0: np.ndarray, inputs: np.ndarray, dt: float) -> np.ndarray:
    """States (N+1, 4) from x0 under inputs (N, 2), numpy."""
    start = np.asarray(x0, dtype=float).reshape(STATE_DIM).tolist()
    steps = np.asarray(inputs, dtype=float).reshape(-1, INPUT_DIM).tolist()
    if all(map(math.isfinite, start)) and all(math.isfinite(a) and math.isfinite(w) for a, w in steps):
        # Plain floats: the same arithmetic (math's cos and sin are numpy's), without
        # numpy's per-call cost on every scalar. math.cos raises on inf, numpy does not.
        rows = [tuple(start)]
        for u in steps:
            rows.append(step(rows[-1], u, dt, xp=math))
        return np.array(rows, dtype=float)
    states = np.empty((len(inputs) + 1, STATE_DIM))
    states[0] = x0
    for k, u in enumerate(inputs):
        states[k + 1] = step(states[k], u, dt)
    return states


def velocity(x: np.ndarray) -> np.ndarray:
    """World-frame velocity (vx, vy) m/s of state(s) x (..., 4)."""
    x = np.asarray(x, dtype=float)
    return np.stack([x[..., 3] * np.cos(x[..., 2]), x[..., 3] * np.sin(x[..., 2])], axis=-1)


def wrap_angle(angle: Any, xp: ModuleType = np) -> Any:
    """Angle wrapped to (-pi, pi] rad."""
    if xp is ca:
        return ca.atan2(ca.sin(angle), ca.cos(angle))
    wrapped = np.mod(np.asarray(angle, dtype=float) + math.pi, 2.0 * math.pi) - math.pi
    return np.where(wrapped == -math.pi, math.pi, wrapped)
