"""Nominal state x̂_i (paper eq. "nominal state") and each robot's role in the task.

    x̂_i = ( Σ_j c_ij (x_j + Δ_ij) + s_i (x_r + Δ_ir) ) / ( Σ_j c_ij + s_i )

x = (px m, py m, theta rad, v m/s), world frame. Offsets Δ are given in the formation
frame (x forward along the formation heading, y to its left) and rotated into the world
with the formation heading psi: psi is the reference heading theta_r when the robot hears
the reference, else the weighted circular mean of its neighbours' headings. Δ has no
heading or speed part, so thetâ is the weighted circular mean of the headings and v̂ the
weighted mean of the speeds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.config import ControllerConfig
from scenarios.model import Scenario


@dataclass(frozen=True)
class Role:
    """What robot ``robot_id`` does in the scenario.

    is_leader: it owns the reference (tracks ``waypoints`` from ``start``).
    hears_leader: s_i = 1 (uses x_r). neighbours: ids j with c_ij = 1.
    offsets: formation-frame Δ of every robot in the task (m); own offset under robot_id.
    """

    robot_id: str
    leader_id: str
    is_leader: bool
    hears_leader: bool
    neighbours: tuple[str, ...]
    offsets: dict[str, tuple[float, float]]
    start: tuple[float, float, float]
    waypoints: tuple[tuple[float, float], ...]
    cruise_speed: float
    formation: bool

    @property
    def own_offset(self) -> np.ndarray:
        return np.array(self.offsets.get(self.robot_id, (0.0, 0.0)), dtype=float)

    def offset_between(self, other_id: str) -> np.ndarray:
        """Δ_ij = Δ_i - Δ_j in the formation frame, m."""
        return self.own_offset - np.array(self.offsets.get(other_id, (0.0, 0.0)), dtype=float)


def role_from_scenario(scenario: Scenario, robot_id: str, config: ControllerConfig) -> Role:
    """The role of ``robot_id``: a formation member, or its own leader towards its goal."""
    spec = scenario.robot(robot_id)
    formation = scenario.formation
    if formation is not None and (robot_id in formation.offsets or robot_id == formation.leader):
        leader_spec = scenario.robot(formation.leader)
        is_leader = robot_id == formation.leader
        neighbours = tuple(j for j in formation.topology.get(robot_id, ()) if j != robot_id)
        return Role(
            robot_id=robot_id,
            leader_id=formation.leader,
            is_leader=is_leader,
            hears_leader=is_leader or robot_id in formation.hears_leader,
            neighbours=neighbours,
            offsets=dict(formation.offsets),
            start=tuple(leader_spec.start),
            waypoints=tuple(formation.waypoints),
            cruise_speed=formation.cruise_speed,
            formation=True,
        )
    goal = spec.goal if spec.goal is not None else spec.start[:2]
    return Role(
        robot_id=robot_id,
        leader_id=robot_id,
        is_leader=True,
        hears_leader=True,
        neighbours=(),
        offsets={robot_id: (0.0, 0.0)},
        start=tuple(spec.start),
        waypoints=(tuple(goal),),
        cruise_speed=config.cruise_speed,
        formation=False,
    )


def rotation(psi: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 2, 2) from formation frame to world for headings psi rad."""
    c, s = np.cos(psi), np.sin(psi)
    out = np.empty(np.shape(c) + (2, 2))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, -s, s, c
    return out


def circular_mean(angles: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted circular mean over axis 0 of angles (n, T) rad -> (T,)."""
    w = weights[:, None]
    return np.arctan2(np.sum(w * np.sin(angles), axis=0), np.sum(w * np.cos(angles), axis=0))


def nominal_state(
    neighbour_states: np.ndarray,
    neighbour_offsets: np.ndarray,
    neighbour_weights: np.ndarray,
    reference: np.ndarray | None,
    reference_offset: np.ndarray,
    reference_weight: float,
    frame_heading: np.ndarray | float | None = None,
    formation_heading: bool = False,
) -> np.ndarray | None:
    """x̂_i over time from the paper's equation; None when there is no term at all.

    neighbour_states: (K, T, 4) states x_j at T time points (T = 1 for one instant).
    neighbour_offsets: (K, 2) Δ_ij, formation frame, m. neighbour_weights: (K,) c_ij.
    reference: (T, 4) x_r or None. reference_offset: (2,) Δ_ir. reference_weight: s_i.
    frame_heading: psi (T,) or scalar, rad, overriding the default formation heading.
    formation_heading: thetâ is psi instead of the mean of the headings.
    Returns (T, 4).
    """
    use_ref = reference is not None and reference_weight > 0
    neighbour_states = np.asarray(neighbour_states, dtype=float)
    if neighbour_states.size == 0:
        neighbour_states = np.zeros((0, 1, 4))
    K = neighbour_states.shape[0]
    if K == 0 and not use_ref:
        return None
    if use_ref:
        reference = np.asarray(reference, dtype=float).reshape(-1, 4)
    T = reference.shape[0] if use_ref else neighbour_states.shape[1]
    neighbour_offsets = np.asarray(neighbour_offsets, dtype=float).reshape(K, 2)
    reference_offset = np.asarray(reference_offset, dtype=float).reshape(2)
    weights = np.asarray(neighbour_weights, dtype=float).reshape(K)
    # Formation heading psi(t): the reference's when heard, else the neighbours' mean.
    if frame_heading is not None:
        psi = np.broadcast_to(np.asarray(frame_heading, dtype=float), (T,))
    elif use_ref:
        psi = reference[:, 2]
    else:
        psi = circular_mean(neighbour_states[:, :, 2], weights)
    R = rotation(psi)  # (T, 2, 2)
    # Every neighbour's terms at once (numpy's per-call cost dominates), summed in the
    # order of the neighbours from zero, as one by one.
    if K:
        w = weights[:, None]
        rotated = np.array([R @ neighbour_offsets[k] for k in range(K)])  # (K, T, 2)
        pos_sum = _in_order(w[:, :, None] * (neighbour_states[:, :, 0:2] + rotated), (T, 2))
        sin_sum = _in_order(w * np.sin(neighbour_states[:, :, 2]), (T,))
        cos_sum = _in_order(w * np.cos(neighbour_states[:, :, 2]), (T,))
        v_sum = _in_order(w * neighbour_states[:, :, 3], (T,))
    else:
        pos_sum, sin_sum, cos_sum, v_sum = np.zeros((T, 2)), np.zeros(T), np.zeros(T), np.zeros(T)
    total = 0.0
    for weight in weights.tolist():
        total += weight
    if use_ref:
        pos_sum += reference_weight * (reference[:, 0:2] + R @ reference_offset)
        sin_sum += reference_weight * np.sin(reference[:, 2])
        cos_sum += reference_weight * np.cos(reference[:, 2])
        v_sum += reference_weight * reference[:, 3]
        total += reference_weight
    out = np.empty((T, 4))
    out[:, 0:2] = pos_sum / total
    out[:, 2] = psi if formation_heading else np.arctan2(sin_sum, cos_sum)
    out[:, 3] = v_sum / total
    return out


def _in_order(terms: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """0 + terms[0] + terms[1] + ... of ``shape`` (each term broadcast to it), added in
    that order (a reduction over the leading axis runs row by row)."""
    if terms.shape[1:] != shape:
        terms = np.broadcast_to(terms, (len(terms),) + shape)
    return np.add.reduce(np.concatenate([np.zeros((1,) + shape), terms]), axis=0)
