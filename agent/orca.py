"""ORCA (Optimal Reciprocal Collision Avoidance; van den Berg et al. 2011) as a peer
baseline (``orca``), through the RVO2 library's ``pyrvo`` bindings.

Each tick the robot builds ORCA's problem from its own view, as any ORCA user does on a
real robot: itself, its neighbours (from their published states, each assumed to run
ORCA too: reciprocal) and the scan's moving points (agents that keep their velocity —
ORCA still gives them half the avoidance, a known limit of the method) as discs of
radius D_nb / 2, and the static scan points as small squares grown so that a disc at
their edge keeps D_ob from the point (``agent.safety.clearances``; world frame, m).
The preferred velocity is the one the nominal input leads to after dt; ORCA's answer, a
planar velocity, goes to the legged robot as speed along its heading and a yaw rate that
turns it towards the answer in ``orca_turn_time_s``, as (a, ω) through the same input
box as every filter. No braking-distance look-ahead, no footprint: the method as users
run it.
"""

from __future__ import annotations

import math

import numpy as np

from agent.config import ControllerConfig
from agent.safety import (FilterResult, Observation, SafetyFilter, blind_braking, braking_input, clearances,
                          filter_inputs)


def _square(point: np.ndarray, half: float) -> list[tuple[float, float]]:
    """The square of half side ``half`` m round ``point``, counter-clockwise (RVO2's order)."""
    x, y = float(point[0]), float(point[1])
    return [(x - half, y - half), (x + half, y - half), (x + half, y + half), (x - half, y + half)]


class OrcaFilter(SafetyFilter):
    """ORCA on neighbours and scan points, its velocity turned into (a, ω)."""

    name = "orca"

    def __init__(self, config: ControllerConfig) -> None:
        import pyrvo  # loaded only when this filter is used

        self.config = config
        self._simulator = pyrvo.RVOSimulator

    def filter(self, obs: Observation, u_nom: np.ndarray) -> FilterResult:
        cfg = self.config
        inputs = filter_inputs(obs, u_nom, cfg)
        if inputs is None:
            return blind_braking(cfg, self.name)
        state, u_in, lo, hi, u_box = inputs.state, inputs.u_in, inputs.lo, inputs.hi, inputs.u_box
        velocity = self.velocity(obs, self.preferred_velocity(state, u_box))
        if velocity is None:
            u = braking_input(state, cfg, obs.yaw_rate_command)
            return FilterResult(u=u, h=-1.0, active=True, correction=float(np.linalg.norm(u - u_in)), braking=True)
        u = np.clip(self.unicycle_input(state, velocity), lo, hi)
        changed = float(np.linalg.norm(u - u_box)) > 1e-6
        return FilterResult(u=u, h=self.margin(obs), active=changed, correction=float(np.linalg.norm(u - u_in)),
                            braking=False)

    def preferred_velocity(self, state: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The planar velocity (2,) m/s that input ``u`` leads to after dt."""
        cfg = self.config
        speed = min(max(state[3] + cfg.dt * u[0], cfg.v_min), cfg.v_max)
        heading = state[2] + cfg.dt * u[1]
        return speed * np.array([math.cos(heading), math.sin(heading)])

    def velocity(self, obs: Observation, preferred: np.ndarray) -> np.ndarray | None:
        """ORCA's velocity (2,) m/s for this robot; None if it returned a non-finite one."""
        cfg = self.config
        d_nb, d_ob = clearances(cfg)
        radius = 0.5 * d_nb
        x, y, theta, v = (float(s) for s in obs.state)
        sim = self._simulator(cfg.dt, cfg.sensing_radius_m, cfg.orca_max_neighbours, cfg.orca_time_horizon_s,
                              cfg.orca_time_horizon_obstacle_s, radius, max(cfg.v_max, 1e-3))
        me = sim.add_agent((x, y))
        sim.set_agent_velocity(me, (v * math.cos(theta), v * math.sin(theta)))
        sim.set_agent_pref_velocity(me, (float(preferred[0]), float(preferred[1])))
        movers = []
        nb = np.asarray(obs.neighbour_states, dtype=float).reshape(-1, 4)
        nv = np.asarray(obs.neighbour_velocities, dtype=float).reshape(-1, 2)
        movers += [(s[:2], w) for s, w in zip(nb, nv)]
        points = np.asarray(obs.obstacle_points, dtype=float).reshape(-1, 2)
        point_v = np.asarray(obs.obstacle_velocities, dtype=float).reshape(-1, 2)
        moving = np.linalg.norm(np.where(np.isfinite(point_v), point_v, 0.0), axis=1) > 0.0
        movers += [(p, w) for p, w in zip(points[moving], point_v[moving])]
        for p, w in movers:
            if not (np.all(np.isfinite(p)) and np.all(np.isfinite(w))):
                continue
            if math.dist(p, (x, y)) > cfg.sensing_radius_m:
                continue
            other = sim.add_agent((float(p[0]), float(p[1])))
            sim.set_agent_velocity(other, (float(w[0]), float(w[1])))
            sim.set_agent_pref_velocity(other, (float(w[0]), float(w[1])))
        half = max(d_ob - radius, 0.01)
        for p in points[~moving]:
            if np.all(np.isfinite(p)) and math.dist(p, (x, y)) <= cfg.sensing_radius_m:
                sim.add_obstacle(_square(p, half))
        sim.process_obstacles()
        sim.do_step()
        out = sim.get_agent_velocity(me)
        answer = np.array([out.x, out.y], dtype=float)
        return answer if np.all(np.isfinite(answer)) else None

    def unicycle_input(self, state: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """(a, ω) that takes the robot towards planar ``velocity``: the heading error closed
        in ``orca_turn_time_s``, the speed ORCA's velocity has along the heading."""
        cfg = self.config
        speed = float(np.hypot(*velocity))
        if speed < 1e-6:
            return np.array([(0.0 - state[3]) / cfg.dt, 0.0])
        error = math.remainder(math.atan2(velocity[1], velocity[0]) - state[2], math.tau)
        omega = error / max(cfg.orca_turn_time_s, cfg.dt)
        along = speed * max(math.cos(error), 0.0)
        return np.array([(along - state[3]) / cfg.dt, omega])

    def margin(self, obs: Observation) -> float:
        """The smallest centre distance margin (m) to a neighbour or scan point in range."""
        d_nb, d_ob = clearances(self.config)
        p = np.asarray(obs.state[:2], dtype=float)
        nb = np.asarray(obs.neighbour_states, dtype=float).reshape(-1, 4)[:, :2]
        op = np.asarray(obs.obstacle_points, dtype=float).reshape(-1, 2)
        gaps = [np.linalg.norm(nb - p, axis=1) - d_nb, np.linalg.norm(op - p, axis=1) - d_ob]
        gaps = np.concatenate(gaps)
        gaps = gaps[np.isfinite(gaps)]
        return float(gaps.min()) if gaps.size else float(self.config.sensing_radius_m - self.config.safety_distance_m)
