"""The safety-filter contract, and the `nominal` and `analytic` filters.

THE SHARED FILTER CONTRACT: ``Observation``, ``FilterResult``, ``SafetyFilter`` and
``make_filter`` are used by the controller and implemented by ``models.runtime.SapieFilter``
(the learned SAPIE-CBF). Keep their shape stable.

A filter turns the MPC's nominal input û = (a m/s^2, omega rad/s) into
ǔ = argmin ||u - û||^2 s.t. L_f h + L_g h u + alpha h >= 0 and input bounds
(paper section III.B-C). World frame, SI units throughout.

The analytic filter is the classical distance CBF, made velocity-aware because a pure
distance barrier has relative degree 2 on the unicycle-with-speed model (L_g h = 0 for
u = (a, omega)). For every neighbour / obstacle point it uses the braking-distance barrier

    h = d - D - r^2 / (2 b),   r = max(0, -d_dot)   (closing speed, m/s)

"the distance left after braking the closing speed at b m/s^2 still exceeds D", whose
derivative contains d_ddot and therefore the inputs. The other party is assumed to keep
its velocity (its acceleration is unknown); moving parties enter through d_dot.
"""

from __future__ import annotations

import importlib
import logging
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from agent.config import ControllerConfig

log = logging.getLogger(__name__)

FILTER_NAMES = ("nominal", "analytic", "sapie")


@dataclass(frozen=True)
class Observation:
    """One robot's view at a control tick. World frame, SI units."""

    state: np.ndarray  # (4,) px m, py m, theta rad, v m/s
    neighbour_states: np.ndarray  # (K,4) same layout, K >= 0
    neighbour_velocities: np.ndarray  # (K,2) world-frame velocity m/s
    obstacle_points: np.ndarray  # (M,2) world m (scan points, neighbours removed)
    obstacle_velocities: np.ndarray  # (M,2) world m/s (estimated, zeros if static)


@dataclass(frozen=True)
class FilterResult:
    u: np.ndarray  # (2,) filtered (a m/s^2, omega rad/s): finite, within bounds
    h: float  # barrier value (>= 0 safe)
    active: bool  # the constraint changed u
    correction: float  # ||u - u_nom||
    braking: bool  # already unsafe: braking command


class SafetyFilter(ABC):
    name: str

    @abstractmethod
    def filter(self, obs: Observation, u_nom: np.ndarray) -> FilterResult: ...


def make_filter(name: str, config: ControllerConfig) -> SafetyFilter:
    """The filter called ``name``: "nominal" (none), "analytic" (distance CBF), "sapie"."""
    if name == "nominal":
        return NominalFilter(config)
    if name == "analytic":
        return AnalyticFilter(config)
    if name == "sapie":
        try:
            runtime = importlib.import_module("models.runtime")
        except ImportError as exc:
            raise RuntimeError(
                "the 'sapie' filter needs models.runtime.SapieFilter (the learned SAPIE-CBF), "
                f"which could not be imported: {exc}"
            ) from exc
        cls = getattr(runtime, "SapieFilter", None)
        if cls is None:
            raise RuntimeError("models.runtime has no SapieFilter class yet")
        return cls(config)
    raise ValueError(f"unknown safety filter {name!r}; valid: {list(FILTER_NAMES)}")


# --- helpers shared by the filters (also usable by models.runtime) --------------------------


def input_bounds(state: np.ndarray, config: ControllerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Box (lo, hi) on u = (a, omega) for this tick: input limits, and a also limited so
    the next speed v + a*dt stays in [v_min, v_max]."""
    v = float(state[3]) if np.isfinite(state[3]) else 0.0
    a_lo = np.clip((config.v_min - v) / config.dt, config.a_min, config.a_max)
    a_hi = np.clip((config.v_max - v) / config.dt, config.a_min, config.a_max)
    return (np.array([a_lo, -config.omega_max]), np.array([a_hi, config.omega_max]))


def braking_input(state: np.ndarray, config: ControllerConfig) -> np.ndarray:
    """The safe fallback u: strongest allowed deceleration (towards v_min), no turning."""
    lo, _ = input_bounds(state, config)
    return np.array([lo[0], 0.0])


def solve_filter_qp(
    u_nom: np.ndarray,
    G: np.ndarray,
    c: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    weight_omega: float,
    tol: float = 1e-9,
) -> np.ndarray | None:
    """argmin (a-â)^2 + w (omega-ω̂)^2 s.t. G u >= c, lo <= u <= hi; None if infeasible.

    Exact for 2 variables: the optimum is the unconstrained point, a projection onto one
    constraint line, or a vertex of two lines; enumerate and keep the best feasible one.
    """
    scale = np.array([1.0, np.sqrt(weight_omega)])  # z = scale*u makes the cost Euclidean
    box_G = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    box_c = np.array([lo[0], -hi[0], lo[1], -hi[1]])
    A = np.vstack([G.reshape(-1, 2), box_G]) / scale  # rows in z coordinates
    b = np.concatenate([c.reshape(-1), box_c])
    z_nom = u_nom * scale
    norms = np.einsum("ij,ij->i", A, A)
    ok = norms > 1e-12
    A, b, norms = A[ok], b[ok], norms[ok]
    candidates = [z_nom[None, :]]
    candidates.append(z_nom + ((b - A @ z_nom) / norms)[:, None] * A)
    i, j = np.triu_indices(len(b), k=1)
    det = A[i, 0] * A[j, 1] - A[i, 1] * A[j, 0]
    good = np.abs(det) > 1e-12
    i, j, det = i[good], j[good], det[good]
    vx = (b[i] * A[j, 1] - b[j] * A[i, 1]) / det
    vy = (A[i, 0] * b[j] - A[j, 0] * b[i]) / det
    candidates.append(np.stack([vx, vy], axis=1))
    Z = np.vstack(candidates)
    slack = Z @ A.T - b  # (n_cand, n_rows)
    scale_tol = tol * (1.0 + np.abs(b))
    feasible = np.all(slack >= -scale_tol, axis=1)
    if not np.any(feasible):
        return None
    Zf = Z[feasible]
    best = Zf[np.argmin(np.sum((Zf - z_nom) ** 2, axis=1))]
    return np.clip(best / scale, lo, hi)


def _sanitise(u_nom: np.ndarray, state: np.ndarray, config: ControllerConfig) -> np.ndarray:
    u = np.asarray(u_nom, dtype=float).reshape(-1)
    if u.shape != (2,) or not np.all(np.isfinite(u)):
        return braking_input(state, config)
    return u


def _others(obs: Observation, config: ControllerConfig):
    """Stack neighbours and obstacle points: positions (N,2), velocities (N,2), D (N,)."""
    nb = np.asarray(obs.neighbour_states, dtype=float).reshape(-1, 4)
    nv = np.asarray(obs.neighbour_velocities, dtype=float).reshape(-1, 2)
    op = np.asarray(obs.obstacle_points, dtype=float).reshape(-1, 2)
    ov = np.asarray(obs.obstacle_velocities, dtype=float).reshape(-1, 2)
    pos = np.vstack([nb[:, :2], op])
    vel = np.vstack([nv, ov])
    D = np.concatenate(
        [
            np.full(len(nb), config.safety_distance_m + config.cbf_margin_m),
            np.full(len(op), config.obstacle_clearance_m + config.cbf_margin_m),
        ]
    )
    finite = np.all(np.isfinite(pos), axis=1)
    vel = np.where(np.isfinite(vel), vel, 0.0)
    return pos[finite], vel[finite], D[finite]


def _relative(state: np.ndarray, pos: np.ndarray, vel: np.ndarray):
    """Distance (N,), unit vector other->me (N,2), d_dot (N,) for one robot state."""
    delta = state[:2] - pos
    dist = np.maximum(np.linalg.norm(delta, axis=-1), 1e-9)
    n = delta / dist[..., None]
    v_me = state[3] * np.array([np.cos(state[2]), np.sin(state[2])])
    d_dot = np.einsum("...j,...j->...", n, v_me - vel)
    return dist, n, d_dot


def _barrier(dist: np.ndarray, d_dot: np.ndarray, D: np.ndarray, config: ControllerConfig) -> np.ndarray:
    """h = d - D - max(0, -d_dot)^2 / (2 b): distance left after braking the closing speed."""
    closing = np.maximum(0.0, -d_dot)
    return dist - D - closing**2 / (2.0 * config.cbf_brake_decel)


def barrier_now(obs: Observation, config: ControllerConfig) -> tuple[np.ndarray, tuple]:
    """h (N,) for every neighbour / obstacle point within the sensing radius, and the
    (positions, velocities, D) of those others."""
    state = np.asarray(obs.state, dtype=float)
    pos, vel, D = _others(obs, config)
    near = np.linalg.norm(pos - state[:2], axis=1) <= config.sensing_radius_m
    pos, vel, D = pos[near], vel[near], D[near]
    dist, _, d_dot = _relative(state, pos, vel)
    return _barrier(dist, d_dot, D, config), (pos, vel, D)


def barrier_next(
    state: np.ndarray, inputs: np.ndarray, others: tuple, config: ControllerConfig
) -> np.ndarray:
    """h after one step dt (C, N) for candidate inputs (C, 2): the robot moves with the
    planning model (agent.dynamics.step), the others at constant velocity."""
    pos, vel, D = others
    dt = config.dt
    a, w = inputs[:, 0:1], inputs[:, 1:2]  # (C, 1)
    theta_mid = state[2] + 0.5 * dt * w
    theta_next = state[2] + dt * w
    v_next = state[3] + dt * a
    step_len = dt * 0.5 * (state[3] + v_next)
    # Relative position and velocity after the step, (C, N) per axis.
    dx = state[0] + step_len * np.cos(theta_mid) - (pos[:, 0] + dt * vel[:, 0])
    dy = state[1] + step_len * np.sin(theta_mid) - (pos[:, 1] + dt * vel[:, 1])
    rvx = v_next * np.cos(theta_next) - vel[:, 0]
    rvy = v_next * np.sin(theta_next) - vel[:, 1]
    dist = np.maximum(np.sqrt(dx * dx + dy * dy), 1e-9)
    d_dot = (dx * rvx + dy * rvy) / dist
    return _barrier(dist, d_dot, D[None, :], config)


def _neutral_h(config: ControllerConfig) -> float:
    """h reported when nothing is in range: the barrier of something at the sensing radius."""
    return float(config.sensing_radius_m - config.safety_distance_m)


# --- filters -----------------------------------------------------------------------------------


class NominalFilter(SafetyFilter):
    """No safety filter: û clipped to the input bounds. Reports the analytic h for monitoring."""

    name = "nominal"

    def __init__(self, config: ControllerConfig) -> None:
        self.config = config

    def filter(self, obs: Observation, u_nom: np.ndarray) -> FilterResult:
        u_in = _sanitise(u_nom, obs.state, self.config)
        lo, hi = input_bounds(obs.state, self.config)
        u = np.clip(u_in, lo, hi)
        state = np.asarray(obs.state, dtype=float)
        h_min = _neutral_h(self.config)
        if state.shape == (4,) and np.all(np.isfinite(state)):
            h, _ = barrier_now(obs, self.config)
            h_min = float(np.min(h)) if h.size else h_min
        return FilterResult(
            u=u,
            h=h_min,
            active=False,
            correction=float(np.linalg.norm(u - u_in)),
            braking=False,
        )


class AnalyticFilter(SafetyFilter):
    """Hand-written braking-distance CBF on neighbours and scan points (classical baseline).

    Sampled-data form: h(x_{k+1}) >= (1 - alpha dt) h(x_k) with x_{k+1} from the planning
    model under the held input, the others moving at constant velocity. (The continuous
    condition lets a stopped robot creep into the boundary one zero-order-hold step at a
    time, because at zero closing speed h_dot does not depend on u.) The condition is
    linearised in u and re-linearised ``filter_iterations`` times; each linearisation is
    a 2-variable QP solved exactly (``solve_filter_qp``).
    """

    name = "analytic"
    _EPS = np.array([[1e-4, 0.0], [0.0, 1e-4]])

    def __init__(self, config: ControllerConfig) -> None:
        self.config = config

    def filter(self, obs: Observation, u_nom: np.ndarray) -> FilterResult:
        cfg = self.config
        state = np.asarray(obs.state, dtype=float)
        if state.shape != (4,) or not np.all(np.isfinite(state)):
            log.warning("analytic filter: non-finite state, braking")
            u = np.array([cfg.a_min, 0.0])
            return FilterResult(u=u, h=-1.0, active=True, correction=0.0, braking=True)
        u_in = _sanitise(u_nom, state, cfg)
        lo, hi = input_bounds(state, cfg)
        u_box = np.clip(u_in, lo, hi)
        h, others = barrier_now(obs, cfg)
        h_min = float(np.min(h)) if h.size else _neutral_h(cfg)
        if h.size == 0:
            return FilterResult(u=u_box, h=h_min, active=False, correction=float(np.linalg.norm(u_box - u_in)), braking=False)
        # Inside the unsafe set a robot may be unable to recover at once (nonholonomic):
        # there the condition only forbids getting worse.
        target = np.where(h >= 0.0, (1.0 - cfg.cbf_alpha * cfg.dt) * h, h)
        tol = 1e-6
        u = u_box
        solved = True
        for iteration in range(cfg.filter_iterations):
            cand = np.vstack([u, u + self._EPS])
            hn = barrier_next(state, cand, others, cfg)
            margin = hn[0] - target
            if np.all(margin >= -tol):
                break
            G = (hn[1:] - hn[0]).T / self._EPS.diagonal()  # (N, 2) d h_next / d u
            rows = np.argsort(margin)[: cfg.filter_max_constraints]
            c = target[rows] - hn[0, rows] + G[rows] @ u
            u_new = solve_filter_qp(u_box, G[rows], c, lo, hi, cfg.filter_weight_omega)
            if u_new is None:
                solved = False
                break
            u = u_new
        margin = barrier_next(state, u[None, :], others, cfg)[0] - target
        braking = not solved or bool(np.any(margin < -1e-4))
        if braking:
            u = self._least_violating_brake(state, u_box, others, target, lo)
        changed = float(np.linalg.norm(u - u_box)) > 1e-9
        return FilterResult(
            u=u,
            h=h_min,
            active=bool(changed or braking),
            correction=float(np.linalg.norm(u - u_in)),
            braking=bool(braking),
        )

    def _least_violating_brake(
        self, state: np.ndarray, u_box: np.ndarray, others: tuple, target: np.ndarray, lo: np.ndarray
    ) -> np.ndarray:
        """Strongest allowed deceleration, turning as û asks or not at all, whichever leaves
        the worst barrier margin larger (turning in place while stopped is harmless)."""
        cand = np.array([[lo[0], u_box[1]], [lo[0], 0.0]])
        worst = np.min(barrier_next(state, cand, others, self.config) - target[None, :], axis=1)
        return cand[0] if worst[0] >= worst[1] - 1e-9 else cand[1]
