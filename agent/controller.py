"""One robot's control step: nominal state -> deadlock -> MPC-CLF -> safety filter -> command.

Pure computation (no networking): the agent process feeds it its robot's state, its
neighbours' published states/plans and the obstacles from the scan, and publishes what
it returns. World frame, SI units; the command is the robot's velocity command (forward
speed m/s, yaw rate rad/s), integrated from the filtered plan's first input.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from typing import Mapping

import numpy as np

from agent import dynamics
from agent.config import ControllerConfig
from agent.deadlock import DeadlockResolver
from agent.mpc import AvoidSet, MpcClf, clf_value
from agent.neighbours import NeighbourInfo, constant_velocity, predict, world_velocities
from agent.nominal import Role, circular_mean, nominal_state, role_from_scenario, rotation
from agent.perception import Obstacles
from agent.reference import Reference, nearest_segment_heading
from agent.passage import PassageGate, passage_gate
from agent.rotary import rotary_route
from agent.routes import formation_route, map_routes, planning_clearance
from agent.filters import make_filter
from agent.safety import Observation, braking_input, clearances, input_limits
from agent.settle import Settler
from agent.slots import FreeSlots
from agent.yielding import Yielder
from scenarios.geometry import goal_positions
from scenarios.model import Scenario

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ControlStatus:
    """Health of one control step (published as the agent status).

    formation_error_m: ||p - p̂|| to the (unperturbed) nominal state, m.
    j_clf: the MPC's control-effort cost J_CLF of the plan. clf: V(e) now.
    slack / slack_active: the largest CLF slack (units of V), and whether it exceeds the
    tolerance. h: barrier value (>= 0 safe). filter_active / correction: the filter
    changed u, by ||ǔ - û||. filter_braking: the filter found no safe input and braked.
    mpc_fallback / mpc_status: the MPC result was replaced by braking, and why.
    deadlock: the rotated nominal state is in use. deadlock_detected: detected this tick.
    hold: there was no nominal state (no reference, no neighbour): the robot stops.
    at_goal: the task's end is reached (leader/own goal within tolerance, or formation
    reference finished and own formation error within tolerance).
    Times are wall-clock milliseconds of this step.
    """

    formation_error_m: float
    j_clf: float
    clf: float
    slack: float
    slack_active: bool
    h: float
    filter_active: bool
    correction: float
    filter_braking: bool
    mpc_fallback: bool
    mpc_status: str
    deadlock: bool
    deadlock_detected: bool
    deadlocks_detected: int
    deadlocks_resolved: int
    hold: bool
    at_goal: bool
    neighbours: int
    mpc_solve_ms: float
    filter_ms: float
    control_step_ms: float


@dataclass(frozen=True)
class ControlOutput:
    """What one step returns.

    forward_speed m/s, yaw_rate rad/s: the robot's velocity command (body frame vx, wz).
    u: filtered input ǔ = (a m/s^2, omega rad/s); u_nominal: the MPC's û.
    plan: (N+1, 4) predicted states at t + k*dt starting from the current state (publish on
    agents/<id>/plan); empty (0, 4) when the own state was unusable (publish nothing). reference: the formation reference x_r (4,) when this robot is the
    leader (publish in AgentState.reference), else None.
    """

    forward_speed: float
    yaw_rate: float
    u: np.ndarray
    u_nominal: np.ndarray
    plan: np.ndarray
    reference: np.ndarray | None
    status: ControlStatus


class Controller:
    """The controller of robot ``robot_id`` in ``scenario``. Call ``step`` every dt s."""

    def __init__(self, config: ControllerConfig, robot_id: str, scenario: Scenario) -> None:
        self.config = config
        self.robot_id = robot_id
        self.scenario = scenario
        self.role: Role = role_from_scenario(scenario, robot_id, config)
        path = formation_route(scenario, config) if self.role.formation else None
        if path is not None:
            self.role = replace(self.role, waypoints=path)
        self.reference: Reference | None = None
        self.gate: PassageGate | None = None
        # Task time s before which the robot stands at its start (a later roundabout wave).
        self.departure_s = 0.0
        if self.role.is_leader:
            routes = map_routes(scenario, config) if not self.role.formation else {}
            # A route round the map is not the straight line the roundabouts are laid on.
            detour = len(routes.get(robot_id, ())) > 1
            rotary = None if detour else rotary_route(scenario, robot_id, config)
            if rotary:  # a roundabout route is conflict-free by construction: walk it near v_max
                waypoints, cruise = rotary.waypoints, config.rotary_cruise_speed
                self.departure_s = rotary.departure_s
            else:
                waypoints, cruise = routes.get(robot_id, self.role.waypoints), self.role.cruise_speed
            self.reference = Reference(self.role.start, waypoints, cruise, config)
            if robot_id in routes and config.passage_order:
                self.gate = passage_gate(scenario, robot_id, routes, config)
        self.mpc = MpcClf(config)
        self.filter = make_filter(config.safety_filter, config)
        self.deadlock = DeadlockResolver(config)
        goals = goal_positions(scenario)
        self.settler = Settler(config, goals.get(robot_id, self.role.waypoints[-1]))
        self.goal_tolerance_m = scenario.goal_tolerance_m
        self.yielder = Yielder(config, robot_id, goals, self.goal_tolerance_m, clearances(config)[0])
        # The formation's route (leader start, waypoints), world m: the frame of followers
        # that do not hear the leader (``follower_frame = "path"``).
        self.route = np.array([self.role.start[:2], *self.role.waypoints], dtype=float).reshape(-1, 2)
        self.free_slots = None
        if config.formation_free_slots and self.role.formation and not self.role.is_leader:
            self.free_slots = FreeSlots(scenario.world, self.route, planning_clearance(config))
        self._frame_heading: float | None = None
        # The last command (forward speed m/s, yaw rate rad/s): what the locomotion tracks.
        self._v_cmd: float | None = None
        self._w_cmd: float | None = None
        # The robot's yaw rate, followed from the commands at its slew (rad/s; the filter's
        # turn sweep, agent.safety.turn_profile).
        self._w_robot = 0.0

    def topology(self) -> frozenset[str]:
        """The other robots this controller needs wherever they are: its formation
        neighbours (c_ij = 1), the leader whose reference it follows, and the robots its
        passage gate waits on. Every other robot matters only when near."""
        role = self.role
        ids = set(role.neighbours)
        if role.hears_leader and not role.is_leader:
            ids.add(role.leader_id)
        if self.gate is not None:
            ids |= self.gate.watched()
        ids.discard(self.robot_id)
        return frozenset(ids)

    # --- the step ------------------------------------------------------------------------------
    def step(
        self,
        own_state: np.ndarray,
        neighbours: Mapping[str, NeighbourInfo],
        obstacles: Obstacles | None,
        t: float,
    ) -> ControlOutput:
        """One control tick at time t s.

        own_state: (px m, py m, theta rad, v m/s) of this robot, world frame (v: the
            forward speed, clipped to [v_min, v_max] for planning).
        neighbours: every other agent heard, by id (states, velocities, optional plans).
            Those in this robot's topology (c_ij = 1) and the leader's reference enter the
            nominal state; all within the sensing radius enter the safety filter.
        obstacles: scan obstacles (agent.perception), None for none.
        Always returns finite numbers; a non-finite own state gives a stop command.
        """
        t0 = time.perf_counter()
        cfg, N = self.config, self.config.horizon
        x = np.asarray(own_state, dtype=float).reshape(-1)
        if x.shape != (4,) or not np.all(np.isfinite(x)) or not np.isfinite(t):
            return self._stop_output("non-finite state", t0)
        x = x.copy()
        x[2] = float(dynamics.wrap_angle(x[2]))
        x[3] = self._planning_speed(float(x[3]))
        # Sorted by id: the order neighbours were first heard in is timing, and sums over
        # them in another order round differently, which a lockstep run must not see.
        valid = {k: neighbours[k] for k in sorted(neighbours) if k != self.robot_id and neighbours[k].is_finite()}

        futures = _Futures(valid, t, cfg)
        if t < self.departure_s:  # its wave has not left: it stands, heading kept
            xhat, reference_now, at_goal_ref = None, None, False
        else:
            xhat, reference_now, at_goal_ref = self._nominal(x, valid, futures, t)
        hold = xhat is None
        aside = None
        if hold:
            xhat = _standing(x[0], x[1], x[2], N)
        if not hold:
            parked = self.reference is not None and at_goal_ref and self._near_goal(x)
            aside = self.yielder.update(t, x, valid, parked)
            if aside is not None:
                xhat = _standing(aside[0], aside[1], x[2], N)
            xhat = self.settler.aim(x, xhat, at_goal_ref or aside is not None, waiting=self._waiting(), goal=aside)
        formation_error = float(np.linalg.norm(x[:2] - xhat[0, :2]))
        clf_now = float(clf_value(x, xhat[0], cfg))
        # Closing the last decimetres is not a jam (agent.settle).
        dl = self.deadlock.update(t, x[3], clf_now, x[:2], settling=self.settler.settling)
        if dl.active:
            xhat = self.deadlock.perturb(x, xhat)

        avoid = self._avoid_set(x, valid, futures, obstacles) if cfg.mpc_avoid_weight > 0 else None
        plan = self.mpc.solve(x, xhat, self._w_cmd, avoid)
        t_filter = time.perf_counter()
        result = self.filter.filter(self._observation(x, valid, obstacles), plan.u)
        filter_ms = (time.perf_counter() - t_filter) * 1e3
        u = np.asarray(result.u, dtype=float)
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            log.warning("filter %s returned a non-finite input; braking", self.filter.name)
            u = braking_input(x, cfg, self._w_cmd)
        # The robot slews omega whatever we send: command what it will do (a filter that
        # ignores Observation.yaw_rate_command is clipped here).
        _, w_lo, _, w_hi = input_limits(x, cfg, self._w_cmd)
        u = np.array([u[0], _clip(float(u[1]), w_lo, w_hi)])
        forward_speed, yaw_rate = self._command(x, u)
        self._v_cmd, self._w_cmd = forward_speed, yaw_rate
        self._w_robot = self._slewed_yaw_rate(yaw_rate)
        inputs = np.vstack([u[None, :], plan.inputs[1:]])
        states = dynamics.rollout(x, inputs, cfg.dt)
        states[:, 3] = np.clip(states[:, 3], cfg.v_min, cfg.v_max)

        at_goal = at_goal_ref and aside is None and formation_error <= min(self.goal_tolerance_m, cfg.settle_tolerance_m)
        status = ControlStatus(
            formation_error_m=formation_error,
            j_clf=_finite(plan.effort),
            clf=_finite(clf_now),
            slack=_finite(plan.slack),
            slack_active=bool(plan.slack_active),
            h=_finite(result.h),
            filter_active=bool(result.active),
            correction=_finite(result.correction),
            filter_braking=bool(result.braking),
            mpc_fallback=bool(plan.fallback),
            mpc_status=plan.status,
            deadlock=dl.active,
            deadlock_detected=dl.detected,
            deadlocks_detected=dl.detections,
            deadlocks_resolved=dl.resolutions,
            hold=hold,
            at_goal=bool(at_goal),
            neighbours=len(valid),
            mpc_solve_ms=plan.solve_ms,
            filter_ms=filter_ms,
            control_step_ms=(time.perf_counter() - t0) * 1e3,
        )
        return ControlOutput(
            forward_speed=forward_speed,
            yaw_rate=yaw_rate,
            u=u,
            u_nominal=_finite_copy(plan.u),
            plan=_finite_copy(states),
            reference=reference_now,
            status=status,
        )

    # --- parts -----------------------------------------------------------------------------------
    def _planning_speed(self, v_meas: float) -> float:
        """The speed state v of the plan, m/s: the last forward command (the locomotion
        tracks it), corrected by ``speed_feedback_gain`` towards the measured speed
        ``v_meas``; the measurement alone at the first tick or when the two differ by more
        than ``speed_reset_error_m_s`` (the robot is not tracking its command)."""
        cfg = self.config
        # A measured speed outside the planning model's range (a legged robot's speed
        # estimate is noisy, and it may step backwards) would make the MPC infeasible.
        v_meas = _clip(float(v_meas), cfg.v_min, cfg.v_max)
        if self._v_cmd is None or abs(v_meas - self._v_cmd) > cfg.speed_reset_error_m_s:
            return v_meas
        v = self._v_cmd + cfg.speed_feedback_gain * (v_meas - self._v_cmd)
        return _clip(v, cfg.v_min, cfg.v_max)

    def _follower_frame(self, neighbours: Mapping[str, NeighbourInfo]) -> float | None:
        """Formation heading psi (rad) of a follower that does not hear the leader, from the
        route: the heading of the route segment nearest the leader position estimated from
        the neighbours (p_j - R(psi) Δ_j, averaged). None: use the paper's neighbour mean."""
        role = self.role
        if self.config.follower_frame != "path" or not role.formation or len(self.route) < 2:
            return None
        ids = [j for j in role.neighbours if j in neighbours]
        if not ids:
            return None
        pos = np.array([np.asarray(neighbours[j].state, dtype=float)[:2] for j in ids])
        offs = np.array([role.offsets.get(j, (0.0, 0.0)) for j in ids], dtype=float)
        psi = self._frame_heading
        if psi is None:
            heads = np.array([[float(neighbours[j].state[2])] for j in ids])
            psi = float(circular_mean(heads, np.ones(len(ids)))[0])
        for _ in range(2):  # the leader estimate depends on psi: a short fixed-point iteration
            leader = np.mean(pos - offs @ rotation(np.array(psi)).T, axis=0)
            heading = nearest_segment_heading(self.route, leader)
            if heading is None:
                return None
            psi = heading
        self._frame_heading = psi
        return psi

    def _nominal(
        self, x: np.ndarray, neighbours: Mapping[str, NeighbourInfo], futures: "_Futures", t: float
    ) -> tuple[np.ndarray | None, np.ndarray | None, bool]:
        """(x̂ over the horizon (N+1, 4) or None, x_r now if leader, reference finished)."""
        cfg, role, N = self.config, self.role, self.config.horizon
        ref_future = None
        reference_now = None
        finished = False
        if self.reference is not None:
            if self.gate is not None:
                self.reference.hold_s = self.gate.hold_s(
                    {j: np.asarray(n.state, dtype=float)[:2] for j, n in neighbours.items()}, t)
            reference_now = self.reference.update(t, x[:2])
            ref_future = self.reference.predict(N, cfg.dt, x[:2])
            if self.gate is not None:
                aside = self.gate.waiting_offset(self.reference.s, self.reference.hold_s)
                reference_now[:2] += aside
                ref_future[:, :2] += aside
            finished = self.reference.finished
        elif role.hears_leader and role.leader_id in neighbours:
            leader = neighbours[role.leader_id]
            if leader.reference is not None and np.all(np.isfinite(leader.reference)):
                xr = np.asarray(leader.reference, dtype=float)
                times = t + cfg.dt * np.arange(N + 1) - leader.time_s
                ref_future = constant_velocity(xr, dynamics.velocity(xr), times)
                finished = abs(float(xr[3])) < cfg.deadlock_speed_m_s
        states, offsets = [], []
        for j in role.neighbours:
            if j in neighbours:
                states.append(futures[j])
                offsets.append(role.offset_between(j))
        frame = None
        if not role.hears_leader and states:
            # Followers that do not hear the leader: done when the neighbours stand still.
            finished = all(abs(float(s[0, 3])) < cfg.deadlock_speed_m_s for s in states)
            frame = self._follower_frame(neighbours)
        xhat = nominal_state(
            np.array(states) if states else np.zeros((0, N + 1, 4)),
            np.array(offsets) if offsets else np.zeros((0, 2)),
            np.full(len(states), cfg.neighbour_weight),
            ref_future,
            role.offset_between(role.leader_id),
            cfg.leader_weight if ref_future is not None else 0.0,
            frame_heading=frame,
            formation_heading=cfg.nominal_heading == "formation" and (ref_future is not None or frame is not None),
        )
        if xhat is not None:
            xhat[:, 2] = x[2] + dynamics.wrap_angle(xhat[:, 2] - x[2])  # nearest branch
            if self.free_slots is not None:
                xhat = self.free_slots.adjust(xhat)
        return xhat, reference_now, finished

    def _near_goal(self, x: np.ndarray) -> bool:
        """Within the scenario's goal tolerance of this robot's goal (world m)."""
        gx, gy = self.settler.goal
        return math.hypot(float(x[0]) - gx, float(x[1]) - gy) <= self.goal_tolerance_m

    def _waiting(self) -> bool:
        """The reference stands at a passage's hold point (the gate keeps it there)."""
        ref = self.reference
        return self.gate is not None and math.isfinite(ref.hold_s) and ref.s >= ref.hold_s - 1e-9

    def _avoid_set(
        self, x: np.ndarray, neighbours: Mapping[str, NeighbourInfo], futures: "_Futures", obstacles: Obstacles | None
    ) -> AvoidSet:
        """The MPC's avoidance set (agent.mpc.AvoidSet): the nearest neighbours within
        ``mpc_avoid_range_m`` with their predicted positions, and the nearest obstacle points
        at least ``mpc_avoid_spacing_m`` apart. Radii: the filter's distances plus
        ``mpc_avoid_buffer_m``."""
        cfg, N = self.config, self.config.horizon
        near = []
        for j, info in neighbours.items():
            d = float(np.linalg.norm(np.asarray(info.state, dtype=float)[:2] - x[:2]))
            if d <= cfg.mpc_avoid_range_m:
                near.append((d, futures[j][:, :2]))
        near.sort(key=lambda item: item[0])
        nb = np.array([p for _, p in near[: cfg.mpc_avoid_neighbours]]).reshape(-1, N + 1, 2)
        if cfg.mpc_avoid_pass_bias_m > 0 and cfg.deadlock_resolution and len(nb):
            # Right-hand rule: each neighbour is seen shifted to this robot's left of the
            # line between them, so the plan swerves right. Every robot does it, so two
            # meeting head-on pass each other on the same side instead of jamming. It is
            # a deadlock-resolution device: off with deadlock_resolution off.
            rel = nb - x[None, None, :2]
            dist = np.maximum(np.linalg.norm(rel, axis=2, keepdims=True), 1e-6)
            left = np.stack([-rel[..., 1], rel[..., 0]], axis=2) / dist
            nb = nb + cfg.mpc_avoid_pass_bias_m * left
        d_nb, d_ob = clearances(cfg)
        nb_radius = d_nb + cfg.mpc_avoid_buffer_m
        pts = np.zeros((0, 2))
        vel = np.zeros((0, 2))
        if obstacles is not None and len(obstacles.points):
            op = np.asarray(obstacles.points, dtype=float).reshape(-1, 2)
            ov = np.asarray(obstacles.velocities, dtype=float).reshape(-1, 2)
            dist = np.linalg.norm(op - x[:2], axis=1)
            # Plain floats for the spacing test: numpy's per-call cost dominates here.
            spacing, rows, reach = cfg.mpc_avoid_spacing_m, op.tolist(), dist.tolist()
            chosen: list[int] = []
            for i in np.argsort(dist).tolist():
                if reach[i] > cfg.mpc_avoid_range_m or len(chosen) >= cfg.mpc_avoid_points:
                    break
                xi, yi = rows[i]
                if all(_distance(xi - rows[j][0], yi - rows[j][1], spacing) >= spacing for j in chosen):
                    chosen.append(i)
            pts, vel = op[chosen], ov[chosen]
        pt_radius = d_ob + cfg.mpc_avoid_buffer_m
        return AvoidSet(
            points=pts,
            velocities=np.where(np.isfinite(vel), vel, 0.0),
            point_radius=np.full(len(pts), pt_radius),
            neighbours=nb,
            neighbour_radius=np.full(len(nb), nb_radius),
        )

    def _observation(
        self, x: np.ndarray, neighbours: Mapping[str, NeighbourInfo], obstacles: Obstacles | None
    ) -> Observation:
        """The filter's view: neighbours within the sensing radius, and scan obstacles."""
        px, py = float(x[0]), float(x[1])
        radius = self.config.sensing_radius_m
        near, rows = [], []
        for info in neighbours.values():
            row = np.asarray(info.state, dtype=float).reshape(4).tolist()
            if _within(row[0] - px, row[1] - py, radius):
                near.append(info)
                rows.append(row)
        if obstacles is None:
            points, velocities = _NO_POINTS, _NO_POINTS
        else:
            points = np.asarray(obstacles.points, dtype=float).reshape(-1, 2)
            velocities = np.asarray(obstacles.velocities, dtype=float).reshape(-1, 2)
        return Observation(
            state=x,
            neighbour_states=np.array(rows, dtype=float).reshape(-1, 4),
            neighbour_velocities=world_velocities(near),
            obstacle_points=points,
            obstacle_velocities=velocities,
            yaw_rate_command=self._w_cmd,
            yaw_rate=self._w_robot,
        )

    def _command(self, x: np.ndarray, u: np.ndarray) -> tuple[float, float]:
        """Velocity command from the first input: v_cmd = v + a*dt (bounded), omega."""
        cfg = self.config
        # Below v_min only where the filter's fallback backs the robot away.
        v_lo = min(cfg.v_min, -cfg.reverse_speed_m_s)
        v_cmd = _clip(float(x[3] + u[0] * cfg.dt), v_lo, cfg.v_max)
        w_cmd = _clip(float(u[1]), -cfg.omega_max, cfg.omega_max)
        return _finite(v_cmd), _finite(w_cmd)

    def _slewed_yaw_rate(self, command: float) -> float:
        """The robot's yaw rate one tick after ``command`` (rad/s), slewing at
        ``turn_sweep_accel_rad_s2`` (the locomotion's own yaw slew)."""
        step = self.config.turn_sweep_accel_rad_s2 * self.config.dt
        if step <= 0:
            return command
        return self._w_robot + min(max(command - self._w_robot, -step), step)

    def _stop_output(self, reason: str, t0: float) -> ControlOutput:
        log.warning("controller %s: %s; commanding a stop", self.robot_id, reason)
        self._v_cmd, self._w_cmd = 0.0, 0.0
        self._w_robot = self._slewed_yaw_rate(0.0)
        status = ControlStatus(
            formation_error_m=0.0,
            j_clf=0.0,
            clf=0.0,
            slack=0.0,
            slack_active=False,
            h=0.0,
            filter_active=False,
            correction=0.0,
            filter_braking=True,
            mpc_fallback=True,
            mpc_status=reason,
            deadlock=False,
            deadlock_detected=False,
            deadlocks_detected=self.deadlock.detections,
            deadlocks_resolved=self.deadlock.resolutions,
            hold=True,
            at_goal=False,
            neighbours=0,
            mpc_solve_ms=0.0,
            filter_ms=0.0,
            control_step_ms=(time.perf_counter() - t0) * 1e3,
        )
        return ControlOutput(
            forward_speed=0.0,
            yaw_rate=0.0,
            u=np.array([self.config.a_min, 0.0]),
            u_nominal=np.array([self.config.a_min, 0.0]),
            plan=np.zeros((0, 4)),
            reference=None,
            status=status,
        )


class _Futures:
    """Neighbours' predicted states (N+1, 4) over the horizon from time t (agent.neighbours
    .predict), each computed at most once a tick: the nominal state and the MPC's
    avoidance set both use them."""

    def __init__(self, neighbours: Mapping[str, NeighbourInfo], t: float, config: ControllerConfig) -> None:
        self._neighbours, self._t, self._config = neighbours, t, config
        self._cache: dict[str, np.ndarray] = {}

    def __getitem__(self, robot_id: str) -> np.ndarray:
        future = self._cache.get(robot_id)
        if future is None:
            cfg = self._config
            future = predict(self._neighbours[robot_id], self._t, cfg.dt, cfg.horizon, cfg.plan_max_age_s)
            self._cache[robot_id] = future
        return future


# No scan obstacles (read-only: every Observation without obstacles shares it).
_NO_POINTS = np.zeros((0, 2))
_NO_POINTS.flags.writeable = False


def _within(dx: float, dy: float, radius: float) -> bool:
    """|(dx, dy)| <= radius (m), decided as np.linalg.norm decides (``_distance``)."""
    return _distance(dx, dy, radius) <= radius


def _distance(dx: float, dy: float, threshold: float) -> float:
    """|(dx, dy)| (m) for a comparison with ``threshold`` (m) that decides as
    np.linalg.norm would: plain floats (numpy's per-call cost dominates for a few
    vectors), and within a hair of the threshold np.linalg.norm itself (a BLAS dot, which
    may round the last bit differently)."""
    dist = math.sqrt(dx * dx + dy * dy)
    if abs(dist - threshold) <= 1e-9 * threshold:
        dist = float(np.linalg.norm(np.array([dx, dy])))
    return dist


def _standing(px: float, py: float, heading: float, horizon: int) -> np.ndarray:
    """A nominal state standing at (px, py) m with ``heading`` rad, over the horizon (N+1, 4)."""
    return np.tile(np.array([px, py, heading, 0.0]), (horizon + 1, 1))


def _finite(value: float, default: float = 0.0) -> float:
    value = float(value)
    return value if math.isfinite(value) else default


def _clip(value: float, lo: float, hi: float) -> float:
    """np.clip for one float (NaN and signed zeros alike), without numpy's per-call cost."""
    return min(max(value, lo), hi)


def _finite_copy(values: np.ndarray) -> np.ndarray:
    """np.nan_to_num(values): a copy, and only where something is not finite the slower
    call."""
    return values.copy() if np.isfinite(values).all() else np.nan_to_num(values)
