"""Closed-loop simulation of several controllers on the planning model (no MuJoCo, no Zenoh).

For tests and the control benchmark: every robot runs its own ``Controller``; each tick
the robots exchange states, velocities, plans and the leader's reference perfectly (no
delay), then every robot executes its velocity command with ideal speed tracking over dt.
Static cylinders and boxes and the moving obstacles of the scenario's world are seen as
surface points within the sensing radius (a stand-in for the scan; moving ones with their
true velocity). Walls are not modelled. World frame, SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np

from agent.config import ControllerConfig
from agent.controller import ControlOutput, Controller
from agent.neighbours import NeighbourInfo
from agent.perception import Obstacles
from scenarios.model import MovingObstacle, Scenario


@dataclass
class SimResult:
    """Trajectories (T+1, R, 4), outputs per tick, and the safety figures of the run."""

    robot_ids: tuple[str, ...]
    times: np.ndarray
    states: np.ndarray
    min_separation_m: float
    min_clearance_m: float
    outputs: list[dict[str, ControlOutput]] = field(default_factory=list)

    def final_positions(self) -> dict[str, np.ndarray]:
        return {rid: self.states[-1, i, :2].copy() for i, rid in enumerate(self.robot_ids)}


def obstacle_surface_points(scenario: Scenario, spacing: float) -> np.ndarray:
    """Points (M, 2) on the surfaces of the static cylinders and boxes, every ``spacing`` m."""
    pts = []
    for cyl in scenario.world.cylinders:
        n = max(8, int(np.ceil(2 * np.pi * cyl.radius / spacing)))
        a = np.linspace(0, 2 * np.pi, n, endpoint=False)
        pts.append(np.stack([cyl.centre[0] + cyl.radius * np.cos(a), cyl.centre[1] + cyl.radius * np.sin(a)], 1))
    for box in scenario.world.boxes:
        hx, hy = box.half_size
        edge = []
        for xs, ys in (((-hx, hx), (-hy, -hy)), ((hx, hx), (-hy, hy)), ((hx, -hx), (hy, hy)), ((-hx, -hx), (hy, -hy))):
            n = max(2, int(np.ceil(np.hypot(xs[1] - xs[0], ys[1] - ys[0]) / spacing)))
            s = np.linspace(0, 1, n, endpoint=False)
            edge.append(np.stack([xs[0] + s * (xs[1] - xs[0]), ys[0] + s * (ys[1] - ys[0])], 1))
        local = np.vstack(edge)
        c, s_ = np.cos(box.yaw), np.sin(box.yaw)
        pts.append(local @ np.array([[c, s_], [-s_, c]]) + np.array(box.centre))
    return np.vstack(pts) if pts else np.zeros((0, 2))


def moving_obstacle_position(mover: MovingObstacle, t: float) -> np.ndarray:
    """Centre (2,) world m of a kinematic obstacle at time t s (scenario semantics)."""
    pts = np.array(mover.waypoints, dtype=float)
    if mover.loop and len(pts) > 1:
        pts = np.vstack([pts, pts[:1]])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    total = float(np.sum(seg))
    travelled = max(0.0, t - mover.start_time_s) * mover.speed
    if total <= 0:
        return pts[0]
    travelled = travelled % total if mover.loop else min(travelled, total)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    i = int(np.clip(np.searchsorted(cum, travelled, side="right") - 1, 0, len(seg) - 1))
    frac = (travelled - cum[i]) / seg[i] if seg[i] > 0 else 0.0
    return pts[i] + frac * (pts[i + 1] - pts[i])


def _moving_points(scenario: Scenario, t: float, dt: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Surface points (M,2) of the moving obstacles at t and their velocities (M,2)."""
    pts, vels = [], []
    for mover in scenario.world.moving:
        c0 = moving_obstacle_position(mover, t)
        c1 = moving_obstacle_position(mover, t + dt)
        radius = mover.radius if mover.shape == "cylinder" else float(np.hypot(*mover.half_size))
        n = max(8, int(np.ceil(2 * np.pi * radius / spacing)))
        a = np.linspace(0, 2 * np.pi, n, endpoint=False)
        pts.append(np.stack([c0[0] + radius * np.cos(a), c0[1] + radius * np.sin(a)], 1))
        vels.append(np.tile((c1 - c0) / dt, (n, 1)))
    if not pts:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.vstack(pts), np.vstack(vels)


def simulate(
    scenario: Scenario,
    config: ControllerConfig,
    duration_s: float,
    initial_speed: float = 0.0,
    on_start: Callable[[Mapping[str, Controller]], None] | None = None,
) -> SimResult:
    """Run every robot of ``scenario`` for ``duration_s`` s at the control period.

    ``on_start``: called with the controllers (by robot id) before the first tick, e.g. to
    instrument them (the control benchmark records every MPC problem)."""
    ids = scenario.robot_ids
    # Simulated time stands still while the controllers compute, as in lockstep: a loaded
    # machine must not change the run through the MPC's wall-clock deadline.
    config = config.replace(solve_deadline_s=math.inf)
    controllers = {rid: Controller(config, rid, scenario) for rid in ids}
    if on_start is not None:
        on_start(controllers)
    dt = config.dt
    steps = int(round(duration_s / dt))
    states = np.array([[*scenario.robot(r).start, initial_speed] for r in ids], dtype=float)
    surface = obstacle_surface_points(scenario, config.scan_voxel_m)
    history = [states.copy()]
    outputs: list[dict[str, ControlOutput]] = []
    published: dict[str, NeighbourInfo] = {}
    min_sep, min_clear = np.inf, np.inf
    for k in range(steps):
        t = k * dt
        # Everyone publishes their state (and last plan/reference) first: perfect exchange.
        for i, rid in enumerate(ids):
            prev = published.get(rid)
            published[rid] = NeighbourInfo(
                state=states[i].copy(),
                time_s=t,
                plan=None if prev is None else prev.plan,
                plan_time_s=0.0 if prev is None else prev.plan_time_s,
                plan_dt=dt,
                reference=None if prev is None else prev.reference,
            )
        tick: dict[str, ControlOutput] = {}
        moving, moving_vel = _moving_points(scenario, t, dt, config.scan_voxel_m)
        points = np.vstack([surface, moving])
        point_vel = np.vstack([np.zeros_like(surface), moving_vel])
        for i, rid in enumerate(ids):
            others = {j: info for j, info in published.items() if j != rid}
            near = np.linalg.norm(points - states[i, :2], axis=1) <= config.sensing_radius_m
            obs = Obstacles(points=points[near], velocities=point_vel[near])
            tick[rid] = controllers[rid].step(states[i], others, obs, t)
        for i, rid in enumerate(ids):
            out = tick[rid]
            published[rid] = NeighbourInfo(
                state=states[i].copy(), time_s=t, plan=out.plan, plan_time_s=t, plan_dt=dt, reference=out.reference
            )
            states[i] = _execute(states[i], out.forward_speed, out.yaw_rate, dt)
        outputs.append(tick)
        history.append(states.copy())
        if len(ids) > 1:
            d = np.linalg.norm(states[:, None, :2] - states[None, :, :2], axis=2)
            min_sep = min(min_sep, float(np.min(d[np.triu_indices(len(ids), 1)])))
        moving_after, _ = _moving_points(scenario, t + dt, dt, config.scan_voxel_m)
        all_surface = np.vstack([surface, moving_after])
        if len(all_surface):
            d = np.linalg.norm(states[:, None, :2] - all_surface[None, :, :], axis=2)
            min_clear = min(min_clear, float(np.min(d)))
    return SimResult(
        robot_ids=ids,
        times=dt * np.arange(steps + 1),
        states=np.array(history),
        min_separation_m=min_sep,
        min_clearance_m=min_clear,
        outputs=outputs,
    )


def _execute(x: np.ndarray, v_cmd: float, w_cmd: float, dt: float) -> np.ndarray:
    """Ideal velocity tracking: the speed becomes v_cmd over the step, heading turns at w_cmd."""
    theta_mid = x[2] + 0.5 * dt * w_cmd
    v_mean = 0.5 * (x[3] + v_cmd)
    return np.array([x[0] + dt * v_mean * np.cos(theta_mid), x[1] + dt * v_mean * np.sin(theta_mid), x[2] + dt * w_cmd, v_cmd])
