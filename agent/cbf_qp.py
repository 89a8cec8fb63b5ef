"""The classical decentralised CBF-QP (a peer baseline, ``cbf-qp``): pairwise distance
barriers with shared responsibility, as in the Robotarium's and GCBF+'s baselines.

For every other robot and obstacle point j within the sensing radius (world frame, m):
h_j = |p − p_j|² − D_j² (D_j: ``agent.safety.clearances``, centre to centre). A
distance has relative degree 2 in u = (a, ω) of the planning model (ṗ = v e(θ),
p̈ = a e(θ) + v ω e⊥(θ)), so the condition is the high-order CBF
ḧ_j + (k₁ + k₂) ḣ_j + k₁ k₂ h_j ≥ 0, with j moving at its observed velocity and not
accelerating. It is linear in u. Robots share it: each takes half of what the pair needs
(both run the same rule); an obstacle point, which does not cooperate, gets all of it.
The QP min (a − â)² + w (ω − ω̂)² over those constraints and the input box is solved
exactly on the ``filter_max_constraints`` most binding ones; without a feasible input the
robot brakes. No braking-distance look-ahead, no footprint, no learned part: the textbook
baseline the paper's filter is measured against.
"""

from __future__ import annotations


import numpy as np

from agent.config import ControllerConfig
from agent.safety import (FilterResult, Observation, SafetyFilter, blind_braking, braking_within, clearances,
                          filter_inputs, solve_filter_qp)


class CbfQpFilter(SafetyFilter):
    """Pairwise HOCBF-QP on neighbours (shared) and scan points (whole)."""

    name = "cbf-qp"

    def __init__(self, config: ControllerConfig) -> None:
        self.config = config

    def filter(self, obs: Observation, u_nom: np.ndarray) -> FilterResult:
        cfg = self.config
        inputs = filter_inputs(obs, u_nom, cfg)
        if inputs is None:
            return blind_braking(cfg, self.name)
        u_in, lo, hi, u_box = inputs.u_in, inputs.lo, inputs.hi, inputs.u_box
        G, c, h = self.constraints(obs)
        h_min = float(np.min(h)) if h.size else float(cfg.sensing_radius_m - cfg.safety_distance_m)
        if not len(c) or np.all(G @ u_box >= c - 1e-9):
            return FilterResult(u=u_box, h=h_min, active=False, correction=float(np.linalg.norm(u_box - u_in)),
                                braking=False)
        rows = np.argsort(G @ u_box - c)[: cfg.filter_max_constraints]
        u = solve_filter_qp(u_box, G[rows], c[rows], lo, hi, cfg.filter_weight_omega)
        braking = u is None
        if braking:
            u = braking_within(lo, hi)
        return FilterResult(u=u, h=h_min, active=True, correction=float(np.linalg.norm(u - u_in)), braking=braking)

    def constraints(self, obs: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(G (N, 2), c (N,), margins (N,) m): the HOCBF conditions G u >= c, one per other
        within the sensing radius, and each one's distance margin |p − p_j| − D_j."""
        cfg = self.config
        x, y, theta, v = (float(s) for s in obs.state)
        p = np.array([x, y])
        e = np.array([np.cos(theta), np.sin(theta)])
        e_perp = np.array([-e[1], e[0]])
        d_nb, d_ob = clearances(cfg)
        nb = np.asarray(obs.neighbour_states, dtype=float).reshape(-1, 4)
        nv = np.asarray(obs.neighbour_velocities, dtype=float).reshape(-1, 2)
        op = np.asarray(obs.obstacle_points, dtype=float).reshape(-1, 2)
        ov = np.asarray(obs.obstacle_velocities, dtype=float).reshape(-1, 2)
        pos = np.concatenate([nb[:, :2], op])
        vel = np.concatenate([nv, ov])
        vel = np.where(np.isfinite(vel), vel, 0.0)
        D = np.concatenate([np.full(len(nb), d_nb), np.full(len(op), d_ob)])
        share = np.concatenate([np.full(len(nb), 0.5), np.ones(len(op))])
        keep = np.all(np.isfinite(pos), axis=1)
        keep &= np.linalg.norm(np.where(np.isfinite(pos), pos, 0.0) - p, axis=1) <= cfg.sensing_radius_m
        pos, vel, D, share = pos[keep], vel[keep], D[keep], share[keep]
        dp = p - pos  # (N, 2)
        dv = v * e - vel
        h = np.einsum("ij,ij->i", dp, dp) - D**2
        h_dot = 2.0 * np.einsum("ij,ij->i", dp, dv)
        k = cfg.cbf_qp_gain
        # ḧ = 2|Δv|² + 2 Δp·(a e + v ω e⊥); the part in u is this robot's share.
        G = 2.0 * np.stack([dp @ e, v * (dp @ e_perp)], axis=1)
        rest = 2.0 * np.einsum("ij,ij->i", dv, dv) + 2.0 * k * h_dot + k * k * h
        c = -share * rest
        return G, c, np.sqrt(np.maximum(h + D**2, 0.0)) - D
