"""The safety-filter contract, and the `nominal` and `analytic` filters.

THE SHARED FILTER CONTRACT: ``Observation``, ``FilterResult`` and ``SafetyFilter`` are
used by the controller and implemented by every filter, among them
``agent.sapie.runtime.SapieFilter`` (the learned SAPIE-CBF); :mod:`agent.filters` makes
one by name. Keep their shape stable.

A filter turns the MPC's nominal input û = (a m/s^2, omega rad/s) into
ǔ = argmin ||u - û||^2 s.t. L_f h + L_g h u + alpha h >= 0 and input bounds
(paper section III.B-C). World frame, SI units throughout.

The analytic filter is the classical distance CBF, made velocity-aware because a pure
distance barrier has relative degree 2 on the unicycle-with-speed model (L_g h = 0 for
u = (a, omega)). For every neighbour / obstacle point it uses a braking (backup) barrier

    h = min_{0 <= tau <= T} |p_me(tau) - p_other(tau)| - D

with the robot braking at b m/s^2 along its heading and obstacles keeping their
velocity; other robots are taken both keeping their velocity and braking at b (the smaller
barrier counts, ``cbf_neighbour_either``): "if I brake now I still keep D, whatever the
robot ahead does". D for robots adds ``neighbour_margin_m`` for the legs' reach. For a static point
straight ahead it is d - D - v^2/(2b); moving obstacles enter through their predicted
path, so a robot stops short of a crossing obstacle's path instead of running along it.
With ``footprint_barrier`` obstacle points are also kept from the robot's footprint, and
with ``neighbour_footprint_barrier`` other robots' footprints from it (footprint to
footprint, ``footprints_distance``), since the legged bodies reach beyond the centre
distances nose to tail.
"""

from __future__ import annotations

import functools
import logging
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from agent.config import ControllerConfig

try:  # the compiled backup barrier (agent/_barrier.c, built by setup.py)
    from agent import _barrier as _kernel
except ImportError:  # installed without a C compiler: the numpy reference, same numbers
    _kernel = None

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class Observation:
    """One robot's view at a control tick. World frame, SI units."""

    state: np.ndarray  # (4,) px m, py m, theta rad, v m/s
    neighbour_states: np.ndarray  # (K,4) same layout, K >= 0
    neighbour_velocities: np.ndarray  # (K,2) world-frame velocity m/s
    obstacle_points: np.ndarray  # (M,2) world m (scan points, neighbours removed)
    obstacle_velocities: np.ndarray  # (M,2) world m/s (estimated, zeros if static)
    # The yaw rate commanded last tick, rad/s (None: unknown). The robot slews its yaw
    # rate at ``yaw_accel_max``, so the filter may only pick omega within that of it.
    yaw_rate_command: float | None = None
    # The robot's yaw rate now, rad/s (the controller follows it from its commands with
    # the robot's slew, ``turn_sweep_accel_rad_s2``); None: unknown, no turn sweep.
    yaw_rate: float | None = None


@dataclass(frozen=True)
class FilterResult:
    u: np.ndarray  # (2,) filtered (a m/s^2, omega rad/s): finite, within bounds
    h: float  # barrier value (>= 0 safe)
    active: bool  # the constraint changed u
    correction: float  # ||u - u_nom||
    braking: bool  # no input satisfies the condition: the braking fallback


class SafetyFilter(ABC):
    name: str

    @abstractmethod
    def filter(self, obs: Observation, u_nom: np.ndarray) -> FilterResult: ...


# --- helpers shared by the filters (agent.sapie.runtime uses them too) -----------------------


def input_bounds(
    state: np.ndarray, config: ControllerConfig, yaw_rate_command: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Box (lo, hi) on u = (a, omega) for this tick: input limits, and a also limited so
    the next speed v + a*dt stays in [v_min, v_max]. With ``yaw_rate_command`` (the last
    tick's omega, rad/s) omega is also kept within ``yaw_accel_max * dt`` of it (the
    robot's yaw slew)."""
    a_lo, w_lo, a_hi, w_hi = input_limits(state, config, yaw_rate_command)
    return (np.array([a_lo, w_lo]), np.array([a_hi, w_hi]))


def input_limits(
    state: Sequence[float], config: ControllerConfig, yaw_rate_command: float | None = None
) -> tuple[float, float, float, float]:
    """input_bounds as plain floats (a_lo, omega_lo, a_hi, omega_hi): it runs on every tick
    of every filter, where numpy's scalar calls cost."""
    v = float(state[3])
    v = v if math.isfinite(v) else 0.0
    a_lo = min(max((config.v_min - v) / config.dt, config.a_min), config.a_max)
    a_hi = min(max((config.v_max - v) / config.dt, config.a_min), config.a_max)
    w_lo, w_hi = -config.omega_max, config.omega_max
    if yaw_rate_command is not None and math.isfinite(yaw_rate_command) and config.yaw_accel_max > 0:
        slew = config.yaw_accel_max * config.dt
        w_prev = min(max(float(yaw_rate_command), w_lo), w_hi)
        w_lo, w_hi = max(w_lo, w_prev - slew), min(w_hi, w_prev + slew)
    return a_lo, w_lo, a_hi, w_hi


def braking_input(
    state: np.ndarray, config: ControllerConfig, yaw_rate_command: float | None = None
) -> np.ndarray:
    """The safe fallback u: strongest allowed deceleration (towards v_min), turning as
    little as the yaw slew allows (no turning without ``yaw_rate_command``)."""
    return braking_within(*input_bounds(state, config, yaw_rate_command))


def braking_within(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The braking input inside the box (lo, hi): its lowest a, omega nearest 0."""
    return np.array([lo[0], min(max(0.0, lo[1]), hi[1])])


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
    box_c = np.array([lo[0], -hi[0], lo[1], -hi[1]])
    A = np.vstack([G.reshape(-1, 2), _BOX_G]) / scale  # rows in z coordinates
    b = np.concatenate([c.reshape(-1), box_c])
    z_nom = u_nom * scale
    norms = np.einsum("ij,ij->i", A, A)
    ok = norms > 1e-12
    if not ok.all():
        A, b, norms = A[ok], b[ok], norms[ok]
    n = len(b)
    Z = np.empty((1 + n + n * (n - 1) // 2, 2))
    Z[0] = z_nom
    Z[1:n + 1] = z_nom + ((b - A @ z_nom) / norms)[:, None] * A
    # Every pair of lines (i < j) crosses at the vertex v = (b_i A_j1 - b_j A_i1,
    # A_i0 b_j - A_j0 b_i) / det: each product once, as outer products, then the pairs'
    # entries (the same numbers as pair by pair, fewer numpy calls).
    pairs = _pairs(n)  # flat indices i * n + j
    a0, a1 = A[:, 0], A[:, 1]
    a0_a1 = np.multiply.outer(a0, a1)  # [i, j] = A_i0 A_j1
    b_a1 = np.multiply.outer(b, a1)  # [i, j] = b_i A_j1
    a0_b = np.multiply.outer(a0, b)  # [i, j] = A_i0 b_j
    det = (a0_a1 - a0_a1.T).take(pairs)  # A_i0 A_j1 - A_i1 A_j0
    good = np.abs(det) > 1e-12
    vx = (b_a1 - b_a1.T).take(pairs)  # b_i A_j1 - b_j A_i1
    vy = (a0_b - a0_b.T).take(pairs)  # A_i0 b_j - A_j0 b_i
    if not good.all():
        det, vx, vy = det[good], vx[good], vy[good]
        Z = Z[:n + 1 + len(det)]
    Z[n + 1:, 0] = vx / det
    Z[n + 1:, 1] = vy / det
    slack = Z @ A.T - b  # (n_cand, n_rows)
    scale_tol = tol * (1.0 + np.abs(b))
    feasible = np.all(slack >= -scale_tol, axis=1)
    if not np.any(feasible):
        return None
    Zf = Z[feasible]
    best = Zf[np.argmin(np.sum((Zf - z_nom) ** 2, axis=1))]
    return np.clip(best / scale, lo, hi)


# solve_filter_qp's box rows: a >= lo_a, -a >= -hi_a, omega >= lo_w, -omega >= -hi_w.
_BOX_G = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
_BOX_G.flags.writeable = False


@functools.lru_cache(maxsize=32)
def _pairs(n: int) -> np.ndarray:
    """Flat indices i * n + j of the pairs i < j of n rows, in np.triu_indices' order
    (read-only)."""
    i, j = np.triu_indices(n, k=1)
    out = i * n + j
    out.flags.writeable = False
    return out


def clearances(config: ControllerConfig) -> tuple[float, float]:
    """(D to other robots, D to obstacle points), m: the distances every barrier keeps
    (analytic filter, SAPIE labels) and the MPC's avoidance rings start from."""
    d_nb = config.safety_distance_m + config.cbf_margin_m + config.neighbour_margin_m
    d_ob = config.obstacle_clearance_m + config.cbf_margin_m + config.obstacle_margin_m
    return d_nb, d_ob


def sanitised_input(u_nom: np.ndarray, state: np.ndarray, config: ControllerConfig) -> np.ndarray:
    """``u_nom`` as a (2,) array, or the braking input if it is not two finite numbers."""
    u = np.asarray(u_nom, dtype=float).reshape(-1)
    if u.shape != (2,) or not np.all(np.isfinite(u)):
        return braking_input(state, config)
    return u


@dataclass(frozen=True)
class FilterInputs:
    """What a filter starts from: the state (4,), the nominal input made finite (2,), the
    tick's input box (lo, hi) and the nominal input clipped to it."""

    state: np.ndarray
    u_in: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    u_box: np.ndarray


def filter_inputs(obs: Observation, u_nom: np.ndarray, config: ControllerConfig) -> FilterInputs | None:
    """The FilterInputs of this tick; None when the state is not four finite numbers (the
    filter then brakes blind: ``blind_braking``)."""
    state = np.asarray(obs.state, dtype=float)
    if state.shape != (4,) or not np.all(np.isfinite(state)):
        return None
    u_in = sanitised_input(u_nom, state, config)
    lo, hi = input_bounds(state, config, obs.yaw_rate_command)
    return FilterInputs(state, u_in, lo, hi, np.clip(u_in, lo, hi))


def blind_braking(config: ControllerConfig, filter_name: str) -> FilterResult:
    """Full braking, straight: what a filter answers when it cannot read the state."""
    log.warning("%s filter: non-finite state, braking", filter_name)
    return FilterResult(u=np.array([config.a_min, 0.0]), h=-1.0, active=True, correction=0.0, braking=True)


@dataclass(frozen=True)
class Others:
    """Everything the robot must keep away from: positions (N,2) m, velocities (N,2) m/s,
    required centre distance D (N,) m (-inf: none), whether each is a cooperating robot
    (N,) bool, and whether ``footprint_clearance`` is also kept from the robot's
    footprint: to the point (``body``, obstacle points with ``footprint_barrier``) or to
    the other's footprint at heading ``theta`` (N,) rad (``robot_body``, robots with
    ``neighbour_footprint_barrier``)."""

    pos: np.ndarray
    vel: np.ndarray
    D: np.ndarray
    cooperative: np.ndarray
    body: np.ndarray
    robot_body: np.ndarray
    theta: np.ndarray
    # What every barrier of these others shares (their paths by elapsed time, the rows of
    # each body barrier): a filter evaluates many candidate inputs against the same others.
    # The arrays above are not changed after construction.
    _memo: dict = field(default_factory=dict, compare=False, repr=False)

    def path(self, elapsed: float, tau: np.ndarray, decel: float) -> tuple[np.ndarray, np.ndarray, int]:
        """(x, y) (N, K) world m of each other at ``elapsed + tau`` s (K,) from the
        observation, keeping its velocity or, cooperating, braking at ``decel`` m/s^2; and
        the first sample from which none of them moves any more (K if one keeps moving)."""
        key = ("path", elapsed, len(tau), float(tau[-1]), decel)
        out = self._memo.get(key)
        if out is None:
            t_abs = elapsed + tau  # (K,)
            coop = self.cooperative
            o_speed, stop, moving = self._speeds(decel)
            if o_speed is not None:
                braked = _braking_distance(o_speed, t_abs, decel) / np.maximum(o_speed, 1e-9)  # time-equivalent
                move = np.where(coop[:, None], braked, t_abs[None, :])  # (N,K) s
                # A braking one stands from min(t_abs, speed / decel) = speed / decel on.
                still = int(np.searchsorted(t_abs, stop))
            else:
                move = np.broadcast_to(t_abs, (len(self.D), len(tau)))
                still = 0
            if moving:
                still = len(tau)
            out = (self.pos[:, 0:1] + move * self.vel[:, 0:1], self.pos[:, 1:2] + move * self.vel[:, 1:2], still)
            self._memo[key] = out
        return out

    def _speeds(self, decel: float) -> tuple[np.ndarray | None, float, bool]:
        """(speeds (N, 1) m/s, None without a cooperating other; the time by which the
        cooperating ones have braked to a stop at ``decel``, s; whether one that does not
        brake moves)."""
        key = ("speeds", decel)
        out = self._memo.get(key)
        if out is None:
            coop = self.cooperative
            moving = bool(np.any(~coop & np.any(self.vel != 0.0, axis=1)))
            if np.any(coop):
                o_speed = np.hypot(self.vel[:, 0], self.vel[:, 1])[:, None]
                out = (o_speed, float(np.max(o_speed[coop, 0] / decel)), moving)
            else:
                out = (None, 0.0, moving)
            self._memo[key] = out
        return out

    def kernel_arrays(self) -> tuple[np.ndarray, ...]:
        """pos, vel, cooperative, D, body, robot_body, theta as contiguous float arrays
        (the masks 1.0 where set), in the compiled kernel's order."""
        out = self._memo.get("kernel_arrays")
        if out is None:
            out = self._memo["kernel_arrays"] = tuple(
                np.ascontiguousarray(a, dtype=float)
                for a in (self.pos, self.vel, self.cooperative, self.D, self.body, self.robot_body, self.theta))
        return out

    def rows(self, name: str) -> slice | np.ndarray:
        """The rows where the mask ``name`` (``body`` or ``robot_body``) holds: a slice when
        they are one run (robots come first, then points), which indexes without a copy."""
        out = self._memo.get(name)
        if out is None:
            mask = getattr(self, name)
            idx = np.flatnonzero(mask)
            out = slice(int(idx[0]), int(idx[-1]) + 1) if len(idx) and idx[-1] - idx[0] + 1 == len(idx) else mask
            self._memo[name] = out
        return out


def gather_others(obs: Observation, config: ControllerConfig, neighbour_centres: bool = True) -> Others:
    """Neighbours and obstacle points within the sensing radius (finite entries only).

    ``neighbour_centres`` False (the SAPIE guard): robots only by their footprints, and
    only braking (the footprints stay apart if both stop). The learned filter keeps the
    centre distance whatever the neighbour does; taken as keeping its velocity too, the
    footprint barrier brakes robots heading for each other seconds early and the fleet
    slows down (circle swaps 1.19 -> 1.59 x the ideal time in a development run of the
    standard suite)."""
    state = np.asarray(obs.state, dtype=float)
    nb = np.asarray(obs.neighbour_states, dtype=float).reshape(-1, 4)
    nv = np.asarray(obs.neighbour_velocities, dtype=float).reshape(-1, 2)
    op = np.asarray(obs.obstacle_points, dtype=float).reshape(-1, 2)
    ov = np.asarray(obs.obstacle_velocities, dtype=float).reshape(-1, 2)
    d_nb, d_ob = clearances(config)
    n = len(nb)
    # Every neighbour twice with cbf_neighbour_either: once keeping its velocity, once
    # braking (min of both). One concatenation each: numpy's per-call cost dominates.
    copies = 2 if config.cbf_neighbour_either and neighbour_centres else 1
    robots = copies * n
    pos = np.concatenate([nb[:, :2]] * copies + [op])
    vel = np.concatenate([nv] * copies + [ov])
    theta = np.zeros(len(pos))
    theta[:robots] = nb[:, 2] if copies == 1 else np.tile(nb[:, 2], copies)
    body = np.zeros(len(pos), dtype=bool)
    robot_body = np.zeros(len(pos), dtype=bool)
    if config.footprint_barrier:
        body[robots:] = True
    if config.neighbour_footprint_barrier:
        robot_body[:robots] = np.isfinite(theta[:robots])
    D = np.full(len(pos), d_ob)
    D[:robots] = d_nb if neighbour_centres else -np.inf
    coop = np.zeros(len(pos), dtype=bool)
    if not neighbour_centres:
        coop[:n] = True
    elif config.cbf_neighbour_either:
        coop[n : 2 * n] = True
    else:
        coop[:n] = config.cbf_neighbour_braking
    vel = np.where(np.isfinite(vel), vel, 0.0)
    theta = np.where(robot_body, theta, 0.0)
    finite = np.isfinite(pos)
    keep = finite.all(axis=1)
    keep &= np.linalg.norm(np.where(finite, pos, 0.0) - state[:2], axis=1) <= config.sensing_radius_m
    if not neighbour_centres:
        keep[:robots] &= robot_body[:robots]
    if keep.all():
        return Others(pos, vel, D, coop, body, robot_body, theta)
    return Others(pos[keep], vel[keep], D[keep], coop[keep], body[keep], robot_body[keep], theta[keep])


def footprint_clearance(config: ControllerConfig) -> float:
    """Distance the footprint barriers keep from the robot's footprint to obstacle points
    and to other robots' footprints, m."""
    return config.cbf_margin_m + config.footprint_margin_m


def rectangle_distance(
    ahead: np.ndarray, aside: np.ndarray, front: float, rear: float, half_width: float
) -> np.ndarray:
    """Signed distance (m, negative inside) from points at (ahead, aside), in a body frame
    (m), to the rectangle from ``rear`` behind to ``front`` ahead of its origin and
    ``half_width`` to each side."""
    # In place where the arrays are new: the barriers call this on thousands of samples.
    qx = ahead - 0.5 * (front - rear)
    np.abs(qx, out=qx)
    qx -= 0.5 * (front + rear)
    qy = np.abs(aside)
    qy -= half_width
    inside = np.maximum(qx, qy)
    np.minimum(inside, 0.0, out=inside)
    np.maximum(qx, 0.0, out=qx)
    np.maximum(qy, 0.0, out=qy)
    outside = np.hypot(qx, qy)
    outside += inside
    return outside


def footprint_distance(
    rel_x: np.ndarray, rel_y: np.ndarray, theta: np.ndarray, config: ControllerConfig,
    trig: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Signed distance (m, negative inside) from points to the robot's footprint rectangle.

    ``rel_x``, ``rel_y``: point minus trunk centre, world frame, m (any shape whose leading
    axis matches ``theta`` (C,), heading rad; or ``theta`` already broadcastable to them,
    e.g. (C, 1, K) for a heading per time sample). The rectangle spans
    ``footprint_rear_m`` behind to ``footprint_front_m`` ahead and
    ``footprint_half_width_m`` to each side. ``trig``: (cos, sin) of ``theta`` where the
    caller has them.
    """
    theta = np.asarray(theta)
    c, s = (np.cos(theta), np.sin(theta)) if trig is None else trig
    if theta.ndim == 1:
        c, s = (a.reshape((-1,) + (1,) * (rel_x.ndim - 1)) for a in (c, s))
    return rectangle_distance(rel_x * c + rel_y * s, rel_y * c - rel_x * s,
                              config.footprint_front_m, config.footprint_rear_m, config.footprint_half_width_m)


def turn_room(config: ControllerConfig) -> float:
    """How much farther a neighbour's rear corners reach than its rear edge when it turns
    in place, m. A robot keeps this much more room ahead of its nose to other robots, so
    one it walked up behind can still turn (without it, a robot stopped at an obstacle
    with another at its tail is pinned: it never reverses)."""
    rear, half = config.neighbour_footprint_rear_m, config.neighbour_footprint_half_width_m
    return math.hypot(rear, half) - rear


@functools.lru_cache(maxsize=16)
def _outline(front: float, rear: float, half_width: float) -> np.ndarray:
    """Corners and centre of a footprint rectangle, body frame (5, 2) m (read-only)."""
    out = np.array([[front, half_width], [front, -half_width], [-rear, half_width],
                    [-rear, -half_width], [0.0, 0.0]])
    out.flags.writeable = False
    return out


def footprints_distance(
    dx: np.ndarray, dy: np.ndarray, theta: np.ndarray, theta_other: np.ndarray, config: ControllerConfig,
    trig: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Distance (m; <= 0 when they overlap) between the robot's footprint, its front
    lengthened by ``turn_room``, and other robots' footprints.

    ``dx``, ``dy`` (C, N, K): robot centre minus other centre, world frame, m; ``theta``
    (C,) the robot's heading, or (C, K) one per time sample, ``theta_other`` (N,) the
    others', rad. Two disjoint convex
    polygons are closest at a corner of one, so the smallest distance of either's corners
    to the other's rectangle is exact; each centre is checked too, so that crossed
    rectangles (no corner inside) still read as overlapping. ``trig``: (cos, sin) of
    ``theta`` where the caller has them.
    """
    front = config.footprint_front_m + turn_room(config)
    mine = _outline(front, config.footprint_rear_m, config.footprint_half_width_m)
    theirs = _outline(config.neighbour_footprint_front_m, config.neighbour_footprint_rear_m,
                      config.neighbour_footprint_half_width_m)
    theta = np.asarray(theta)
    c, s = (np.cos(theta), np.sin(theta)) if trig is None else trig
    c, s = (c[:, None, None], s[:, None, None]) if theta.ndim == 1 else (c[:, None, :], s[:, None, :])  # (C,1,1|K)
    co, so = np.cos(theta_other)[:, None], np.sin(theta_other)[:, None]  # (N,1)
    # Both directions in one stack, corners before samples (numpy's per-call cost
    # dominates at this size, and long inner rows are fast): [0] their outline, relative
    # to the robot's centre, in the robot's body frame, against the robot's rectangle;
    # [1] the robot's outline, relative to their centre, in their body frame, against
    # theirs. The same operations, in the same order, as one direction at a time.
    shape = (2, 1) + np.broadcast_shapes(c.shape, co.shape)  # (2,1,C,N,1|K)
    rot_c, rot_s = np.empty(shape), np.empty(shape)
    rot_c[0, 0], rot_c[1, 0], rot_s[0, 0], rot_s[1, 0] = c, co, s, so
    corners = (2, 5) + shape[2:]
    off_x0, off_x1, off_y0, off_y1 = (np.empty(corners) for _ in range(4))
    t0, t1 = theirs[:, 0, None, None, None], theirs[:, 1, None, None, None]  # (5,1,1,1)
    m0, m1 = mine[:, 0, None, None, None], mine[:, 1, None, None, None]
    np.multiply(co, t0, out=off_x0[0])
    np.multiply(c, m0, out=off_x0[1])
    np.multiply(so, t1, out=off_x1[0])
    np.multiply(s, m1, out=off_x1[1])
    np.multiply(so, t0, out=off_y0[0])
    np.multiply(s, m0, out=off_y0[1])
    np.multiply(co, t1, out=off_y1[0])
    np.multiply(c, m1, out=off_y1[1])
    # x = ±e + off_x0 - off_x1, y = ±e + off_y0 + off_y1 (-e: their corners from the robot)
    x = np.add(_TOWARDS * dx, off_x0)
    x -= off_x1
    y = np.add(_TOWARDS * dy, off_y0)
    y += off_y1
    ahead = x * rot_c
    ahead += y * rot_s
    aside = y * rot_c
    aside -= x * rot_s
    dist = rectangle_distance(ahead, aside, *_pair_box(front, config))
    return dist.min(axis=(0, 1))


# The sign of (robot centre - other centre) in footprints_distance's two directions.
_TOWARDS = np.array([-1.0, 1.0]).reshape(2, 1, 1, 1, 1)
_TOWARDS.flags.writeable = False


def _pair_box(front: float, config: ControllerConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(front, rear, half width) (2,1,1,1,1) m of the rectangles of footprints_distance's
    two directions: the robot's (front lengthened by turn_room), then the neighbour's."""
    return _box_pair(front, config.footprint_rear_m, config.footprint_half_width_m,
                     config.neighbour_footprint_front_m, config.neighbour_footprint_rear_m,
                     config.neighbour_footprint_half_width_m)


@functools.lru_cache(maxsize=16)
def _box_pair(*sides: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(front, rear, half width) (2,1,1,1,1) of two rectangles given as (front, rear,
    half width) of each in turn, m (read-only)."""
    out = np.array(sides, dtype=float).reshape(2, 3).T.reshape(3, 2, 1, 1, 1, 1)
    out.flags.writeable = False
    return out[0], out[1], out[2]


def _braking_distance(speed: np.ndarray, tau: np.ndarray, decel: float) -> np.ndarray:
    """Distance covered after tau s braking at decel m/s^2 from speed >= 0 (broadcast)."""
    t = np.minimum(tau, speed / decel)
    return t * (speed - 0.5 * decel * t)


@functools.lru_cache(maxsize=8)
def _tau(lookahead_s: float, samples: int) -> np.ndarray:
    return np.linspace(0.0, lookahead_s, samples)


def turn_profile(omega: np.ndarray, tau: np.ndarray, config: ControllerConfig) -> np.ndarray:
    """(C, K) heading change (rad) at times ``tau`` (K,) s of a robot whose yaw rate
    ``omega`` (C,) rad/s slews to zero at ``turn_sweep_accel_rad_s2`` (alpha > 0) from
    tau = 0; it ends at omega|omega| / (2 alpha)."""
    alpha = config.turn_sweep_accel_rad_s2
    omega = np.asarray(omega, dtype=float)
    t = np.minimum(tau[None, :], (np.abs(omega) / alpha)[:, None])
    return omega[:, None] * t - np.sign(omega)[:, None] * (0.5 * alpha) * t * t


def backup_barrier(
    p: np.ndarray, theta: np.ndarray, v: np.ndarray, others: Others, elapsed: float, config: ControllerConfig,
    omega: np.ndarray | None = None, with_body: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """h (C, N) for C robot states against N others (see ``backup_barrier_reference``,
    whose numbers these are): by the compiled kernel where it is built."""
    tau = _tau(config.cbf_lookahead_s, config.cbf_samples)
    if _kernel is None or not 0 < len(others.D) <= KERNEL_MAX_OTHERS or len(tau) > KERNEL_MAX_SAMPLES:
        return backup_barrier_reference(p, theta, v, others, elapsed, config, omega, with_body)
    p = np.ascontiguousarray(p, dtype=float)
    C, N = len(p), len(others.D)
    elapsed = np.full(C, float(elapsed)) if np.ndim(elapsed) == 0 else np.ascontiguousarray(elapsed, dtype=float)
    h = np.empty((C, N))
    body = np.empty_like(h) if with_body else None
    _kernel.backup_barrier(
        C, N, len(tau), _kernel_params(config),
        p, np.ascontiguousarray(theta, dtype=float), np.ascontiguousarray(v, dtype=float),
        None if omega is None else np.ascontiguousarray(omega, dtype=float), elapsed,
        *others.kernel_arrays(), tau, h, body)
    return (h, body) if with_body else h


# The kernel's fixed buffers (agent/_barrier.c); past them the reference runs.
KERNEL_MAX_OTHERS, KERNEL_MAX_SAMPLES = 4096, 64


def _kernel_params(config: ControllerConfig) -> tuple[float, ...]:
    """The kernel's scalars, in agent/_barrier.c's order (P_DECEL ... P_N_HALF); kept per
    config object (hashing a config costs more than the kernel's call)."""
    held = _KERNEL_PARAMS.get(id(config))
    if held is not None and held[0] is config:
        return held[1]
    params = (float(config.cbf_brake_decel), float(config.turn_sweep_accel_rad_s2), footprint_clearance(config),
              config.footprint_front_m, config.footprint_rear_m, config.footprint_half_width_m,
              config.footprint_front_m + turn_room(config),
              config.neighbour_footprint_front_m, config.neighbour_footprint_rear_m,
              config.neighbour_footprint_half_width_m)
    if len(_KERNEL_PARAMS) > 64:
        _KERNEL_PARAMS.clear()
    _KERNEL_PARAMS[id(config)] = (config, params)
    return params


_KERNEL_PARAMS: dict[int, tuple[ControllerConfig, tuple[float, ...]]] = {}


def backup_barrier_reference(
    p: np.ndarray, theta: np.ndarray, v: np.ndarray, others: Others, elapsed: float, config: ControllerConfig,
    omega: np.ndarray | None = None, with_body: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """h (C, N) for C robot states (p (C,2), theta (C,), v (C,)) against N others.

    h = min over tau in [0, cbf_lookahead_s] of |p_me(tau) - p_other(tau)| - D: the
    smallest distance margin while the robot brakes at ``cbf_brake_decel`` along its
    heading (its backup manoeuvre); others keep their velocity, except cooperating robots
    when ``cbf_neighbour_braking`` (then they brake the same way). ``elapsed`` s: how far
    the others have moved since the observation (0 now, dt for the next step), or (C,) one
    per robot state. ``omega`` (C,): the robot's yaw rate as the backup starts, rad/s; its
    footprint then turns on while that rate slews to zero (``turn_profile``: the heading
    at each time sample), against obstacle points. Against other robots' footprints the heading is
    held: both robots keep that barrier, each from its own side. None: the heading is
    held.
    ``with_body``: also return the footprint barriers alone (C, N), m (+inf for others
    without one): the bodies' own clearance, without the centre-distance spacing.
    """
    b = config.cbf_brake_decel
    tau = _tau(config.cbf_lookahead_s, config.cbf_samples)  # (K,)
    if np.ndim(elapsed) == 0:
        o_x, o_y, others_still = others.path(float(elapsed), tau, b)
        o_x, o_y = o_x[None], o_y[None]  # (1,N,K)
    else:  # one elapsed time per robot state (C,)
        paths = [others.path(e, tau, b) for e in np.asarray(elapsed, dtype=float).tolist()]
        o_x, o_y = np.stack([q[0] for q in paths]), np.stack([q[1] for q in paths])  # (C,N,K)
        others_still = max(q[2] for q in paths)
    turning = omega is not None and config.turn_sweep_accel_rad_s2 > 0 and np.any(omega != 0.0)
    # Once the robot has stopped (and stopped turning) and the others stand too, every
    # later sample repeats the last, bit for bit (each is min(tau, stop time) there): only
    # the samples up to the first such one are computed, and the minima over them are the
    # minima over all.
    speed = np.abs(v)
    stop = speed / b  # as _braking_distance computes it
    still = max(others_still, int(np.searchsorted(tau, np.max(stop, initial=0.0))))
    if turning:
        still = max(still, int(np.searchsorted(tau, np.max(np.abs(omega) / config.turn_sweep_accel_rad_s2))))
    if still + 1 < len(tau):
        tau, o_x, o_y = tau[:still + 1], o_x[..., :still + 1], o_y[..., :still + 1]
    s_me = np.sign(v)[:, None] * _braking_distance(speed[:, None], tau, b)  # (C,K)
    trig = np.cos(theta), np.sin(theta)
    me_x = p[:, 0:1] + s_me * trig[0][:, None]
    me_y = p[:, 1:2] + s_me * trig[1][:, None]
    dx = me_x[:, None, :] - o_x  # (C,N,K)
    dy = me_y[:, None, :] - o_y
    h = np.sqrt(np.min(dx * dx + dy * dy, axis=2)) - others.D[None, :]
    # The backup manoeuvre brakes straight: the heading holds, or turns on while the
    # robot's yaw rate slews to zero.
    heading = theta
    if turning:
        heading = theta[:, None] + turn_profile(omega, tau, config)  # (C,K)
    body = np.full_like(h, np.inf) if with_body else None
    clearance = footprint_clearance(config)
    if others.body.any():
        points = others.rows("body")
        th = heading if heading.ndim == 1 else heading[:, None, :]
        # point - robot: -dx (but for the sign of a zero, which the distance does not see)
        rect = np.min(footprint_distance(o_x[:, points] - me_x[:, None, :], o_y[:, points] - me_y[:, None, :],
                                         th, config, None if turning else trig), axis=2) - clearance
        h[:, points] = np.minimum(h[:, points], rect)
        if body is not None:
            body[:, points] = rect
    if others.robot_body.any():
        robots = others.rows("robot_body")
        rects = np.min(footprints_distance(dx[:, robots], dy[:, robots], theta, others.theta[robots], config, trig),
                       axis=2) - clearance
        h[:, robots] = np.minimum(h[:, robots], rects)
        if body is not None:
            body[:, robots] = rects
    return (h, body) if with_body else h


def barrier_now(
    obs: Observation, config: ControllerConfig, neighbour_centres: bool = True
) -> tuple[np.ndarray, Others]:
    """h (N,) for every neighbour / obstacle point within the sensing radius, and them
    (``neighbour_centres``: see ``gather_others``)."""
    state = np.asarray(obs.state, dtype=float)
    others = gather_others(obs, config, neighbour_centres)
    omega = None if obs.yaw_rate is None else np.array([float(obs.yaw_rate)])
    h = backup_barrier(state[None, :2], state[2:3], state[3:4], others, 0.0, config, omega)[0]
    return h, others


def barrier_next(state: np.ndarray, inputs: np.ndarray, others: Others, config: ControllerConfig,
                 yaw_rate: float | None = None, with_body: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """h after one step dt (C, N) for candidate inputs (C, 2), the robot moving with the
    planning model (agent.dynamics.step) under the held input. ``yaw_rate``: the robot's
    yaw rate now (rad/s); with ``turn_sweep_accel_rad_s2`` the backup starts from the rate
    the robot reaches towards omega in one step at its slew, clip(omega, yaw_rate -+
    alpha dt) (``turn_profile``). None: no sweep. ``with_body``: also the footprint
    barriers alone (``backup_barrier``)."""
    p_next, theta_next, v_next, omega = _next_states(state, inputs, config, yaw_rate)
    return backup_barrier(p_next, theta_next, v_next, others, config.dt, config, omega, with_body)


def _next_states(state: np.ndarray, inputs: np.ndarray, config: ControllerConfig, yaw_rate: float | None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """barrier_next's robot states one step ahead under inputs (C, 2): positions (C, 2) m,
    headings (C,) rad, speeds (C,) m/s, and the yaw rates (C,) rad/s the backup starts
    from (None: no sweep)."""
    dt = config.dt
    a, w = inputs[:, 0], inputs[:, 1]
    omega = None
    if yaw_rate is not None and config.turn_sweep_accel_rad_s2 > 0:
        step = config.turn_sweep_accel_rad_s2 * dt
        omega = np.clip(w, yaw_rate - step, yaw_rate + step)
    theta_mid = state[2] + 0.5 * dt * w
    v_next = state[3] + dt * a
    step_len = dt * 0.5 * (state[3] + v_next)
    p_next = np.stack([state[0] + step_len * np.cos(theta_mid), state[1] + step_len * np.sin(theta_mid)], axis=1)
    return p_next, state[2] + dt * w, v_next, omega


def barrier_now_and_next(obs: Observation, inputs: np.ndarray, others: Others, config: ControllerConfig
                         ) -> tuple[np.ndarray, np.ndarray]:
    """(barrier_now's h (N,), barrier_next's h (C, N) for inputs (C, 2)) against
    ``others`` (gather_others of obs), in one evaluation: the same numbers, computed
    row by row alike, for about half the numpy calls."""
    state = np.asarray(obs.state, dtype=float)
    p_next, theta_next, v_next, omega_next = _next_states(state, inputs, config, obs.yaw_rate)
    omega = None
    if obs.yaw_rate is not None:
        # Now: the yaw rate itself; ahead: as barrier_next (no sweep without the slew,
        # where backup_barrier does not read omega either).
        omega_ahead = omega_next if omega_next is not None else np.zeros(len(inputs))
        omega = np.concatenate([[float(obs.yaw_rate)], omega_ahead])
    elapsed = np.concatenate([[0.0], np.full(len(inputs), config.dt)])
    h = backup_barrier(np.vstack([state[None, :2], p_next]), np.concatenate([state[2:3], theta_next]),
                       np.concatenate([state[3:4], v_next]), others, elapsed, config, omega)
    return h[0], h[1:]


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
        u_in = sanitised_input(u_nom, obs.state, self.config)
        lo, hi = input_bounds(obs.state, self.config, obs.yaw_rate_command)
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
    """Hand-written distance CBF on neighbours and scan points (the classical baseline).

    Barrier: ``backup_barrier``, the smallest distance margin while the robot brakes
    (velocity-aware, so it acts on u = (a, omega) although a distance has relative
    degree 2; moving obstacles enter through their predicted motion).
    Sampled-data condition: h(x_{k+1}) >= (1 - alpha dt) h(x_k) with x_{k+1} from the
    planning model under the held input (the continuous condition lets a stopped robot
    creep into the boundary one zero-order-hold step at a time). Inside the unsafe set
    (h < 0) it only forbids getting worse. The condition is linearised in u (finite
    differences) and re-linearised ``filter_iterations`` times; each linearisation is a
    2-variable QP solved exactly (``solve_filter_qp``) on the ``filter_max_constraints``
    most binding others. When no input satisfies it (``braking`` = True) the command
    brakes, steering in whichever of a few ways violates the least.
    """

    name = "analytic"
    _EPS = np.array([[1e-4, 0.0], [0.0, 1e-4]])

    def __init__(self, config: ControllerConfig, neighbour_centres: bool = True) -> None:
        """``neighbour_centres`` False: other robots only by their footprints (the SAPIE
        guard, where the learned filter keeps the centre distance)."""
        self.config = config
        self.neighbour_centres = neighbour_centres
        self._turn = 0.0  # sense (+1 left, -1 right) of the last hard turn of the fallback

    def filter(self, obs: Observation, u_nom: np.ndarray) -> FilterResult:
        cfg = self.config
        state = np.asarray(obs.state, dtype=float)
        if state.shape != (4,) or not np.all(np.isfinite(state)):
            log.warning("analytic filter: non-finite state, braking")
            u = np.array([cfg.a_min, 0.0])
            return FilterResult(u=u, h=-1.0, active=True, correction=0.0, braking=True)
        u_in = sanitised_input(u_nom, state, cfg)
        lo, hi = input_bounds(state, cfg, obs.yaw_rate_command)
        u_box = np.clip(u_in, lo, hi)
        others = gather_others(obs, cfg, self.neighbour_centres)
        if len(others.D) == 0:
            return FilterResult(u=u_box, h=_neutral_h(cfg), active=False,
                                correction=float(np.linalg.norm(u_box - u_in)), braking=False)
        # h now and the first linearisation's h ahead at once (barrier_now, barrier_next).
        cand = np.vstack([u_box, u_box + self._EPS])
        h, hn = barrier_now_and_next(obs, cand, others, cfg)
        h_min = float(np.min(h))
        # Inside the unsafe set a robot may be unable to recover at once (nonholonomic):
        # there the condition only forbids getting worse.
        target = np.where(h >= 0.0, (1.0 - cfg.cbf_alpha * cfg.dt) * h, h)
        tol = cfg.filter_tolerance_m
        u = u_box
        solved, verified = True, False
        for iteration in range(cfg.filter_iterations):
            if iteration > 0:
                cand = np.vstack([u, u + self._EPS])
                hn = barrier_next(state, cand, others, cfg, obs.yaw_rate)
            margin = hn[0] - target
            if np.all(margin >= -tol):
                verified = True
                break
            G = (hn[1:] - hn[0]).T / self._EPS.diagonal()  # (N, 2) d h_next / d u
            rows = np.argsort(margin)[: cfg.filter_max_constraints]
            # Aim a little inside so the linearisation error does not fail the final check.
            c = target[rows] + 2.0 * tol - hn[0, rows] + G[rows] @ u
            u_new = solve_filter_qp(u_box, G[rows], c, lo, hi, cfg.filter_weight_omega)
            if u_new is None:
                solved = False
                break
            u = u_new
        if solved and not verified:
            margin = barrier_next(state, u[None, :], others, cfg, obs.yaw_rate)[0] - target
        braking = not solved or bool(np.any(margin < -tol))
        if braking:
            u = self._least_violating_brake(state, u_box, others, target, lo, hi, obs.yaw_rate)
        changed = float(np.linalg.norm(u - u_box)) > 1e-9
        return FilterResult(
            u=u,
            h=h_min,
            active=bool(changed or braking),
            correction=float(np.linalg.norm(u - u_in)),
            braking=bool(braking),
        )

    def _least_violating_brake(
        self, state: np.ndarray, u_box: np.ndarray, others: Others, target: np.ndarray, lo: np.ndarray, hi: np.ndarray,
        yaw_rate: float | None = None,
    ) -> np.ndarray:
        """Fallback input: strongest allowed deceleration, steering as û asks, straight, or
        hard left/right, or (``reverse_speed_m_s`` > 0) a straight reverse, whichever keeps
        the worst barrier margin largest (û's steering, then straight, win ties). Never
        accelerates: accelerating candidates chatter against braking ones and creep into
        the boundary.

        With ``fallback_keeps_bodies`` the bodies come first: only candidates that keep
        every footprint barrier at zero or more (or, one already below, no lower than now)
        compete on the worst margin, so a violated centre-distance spacing, which no
        candidate can restore at once, is never traded for a body clearance (a hard turn
        that swings the rear into an obstacle to gain a centimetre on a neighbour's
        spacing). If none keeps the bodies, the one that keeps them farthest apart."""
        w_max = self.config.omega_max
        cand = np.array(
            [
                [lo[0], u_box[1]],
                [lo[0], 0.0],
                [lo[0], w_max],
                [lo[0], -w_max],
            ]
        )
        cand = np.clip(cand, lo, hi)
        if self.config.reverse_speed_m_s > 0.0:
            cand = np.vstack([cand, self._reverse_input(state)])
        if self.config.fallback_keeps_bodies:
            h_next, body_next = barrier_next(state, cand, others, self.config, yaw_rate, with_body=True)
            worst = np.min(h_next - target[None, :], axis=1)
            body_worst = np.min(body_next - self._body_floor(state, others, yaw_rate)[None, :], axis=1)
            keeps = body_worst >= 0.0
            if not keeps.any():
                return cand[int(np.argmax(body_worst))]
            worst = np.where(keeps, worst, -np.inf)
        else:
            worst = np.min(barrier_next(state, cand, others, self.config, yaw_rate) - target[None, :], axis=1)
        best = int(np.argmax(worst))
        tie = self.config.filter_tie_m
        if worst[0] >= worst[best] - tie:
            return cand[0]
        if worst[1] >= worst[best] - tie:
            return cand[1]
        # Keep turning the way it turned last time unless the other way is clearly better:
        # alternating hard left/right each tick wiggles the robot in place.
        same = 2 if self._turn >= 0 else 3
        if self._turn != 0 and worst[same] >= worst[best] - tie:
            best = same
        if best in (2, 3):
            self._turn = 1.0 if best == 2 else -1.0
        return cand[best]

    def _reverse_input(self, state: np.ndarray) -> np.ndarray:
        """(a, 0): the fallback's straight reverse towards -``reverse_speed_m_s`` (m/s) at
        the strongest allowed deceleration, m/s^2."""
        cfg = self.config
        a = (-cfg.reverse_speed_m_s - float(state[3])) / cfg.dt
        return np.array([min(max(a, cfg.a_min), cfg.a_max), 0.0])

    def _body_floor(self, state: np.ndarray, others: Others, yaw_rate: float | None) -> np.ndarray:
        """(N,) the lowest each footprint barrier may reach in a fallback, m: zero, or its
        value now (less the tolerance) where it is already below; others without a body
        barrier (+inf) always pass."""
        omega = None if yaw_rate is None else np.array([float(yaw_rate)])
        _, body_now = backup_barrier(state[None, :2], state[2:3], state[3:4], others, 0.0, self.config, omega,
                                     with_body=True)
        return np.minimum(0.0, body_now[0]) - self.config.filter_tolerance_m
