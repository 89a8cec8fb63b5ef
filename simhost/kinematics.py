"""Analytic leg kinematics of the XG legs, vectorised over robots and legs.

Each leg: abduction joint about body x at the hip offset, then a lateral offset ``l_ab``
(sign = side) to the thigh plane, thigh joint about y, thigh ``l1``, calf joint about y,
calf ``l2`` to the foot centre. With all angles zero the leg points straight down;
positive thigh angle swings the foot backwards; the knee angle is negative (knee behind
the hip). All positions are in the body frame (m), relative to the trunk centre.
Array shapes: ``(..., 4)`` per-leg parameters, ``(..., 4, 3)`` joint angles / positions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simhost.robots import LEG_FRONT, LEG_SIDE, RobotType


@dataclass(frozen=True)
class LegGeometry:
    """Per-robot, per-leg geometry arrays of shape (N, 4) (m)."""

    hip_x: np.ndarray
    hip_y: np.ndarray
    l_ab: np.ndarray  # signed: + on the left legs
    l1: np.ndarray
    l2: np.ndarray

    @classmethod
    def from_types(cls, types: list[RobotType]) -> "LegGeometry":
        front = np.asarray(LEG_FRONT)
        side = np.asarray(LEG_SIDE)
        return cls(
            hip_x=np.array([front * t.hip_offset[0] for t in types], dtype=float),
            hip_y=np.array([side * t.hip_offset[1] for t in types], dtype=float),
            l_ab=np.array([side * t.abduction_length for t in types], dtype=float),
            l1=np.array([[t.thigh_length] * 4 for t in types], dtype=float),
            l2=np.array([[t.calf_length] * 4 for t in types], dtype=float),
        )


def forward(q: np.ndarray, g: LegGeometry) -> np.ndarray:
    """Foot-centre positions (N, 4, 3) in the body frame for joint angles q (N, 4, 3) rad."""
    q0, q1, q2 = q[..., 0], q[..., 1], q[..., 2]
    # Sagittal plane of the thigh (before abduction).
    x = -g.l1 * np.sin(q1) - g.l2 * np.sin(q1 + q2)
    z = -g.l1 * np.cos(q1) - g.l2 * np.cos(q1 + q2)
    y = g.l_ab
    c, s = np.cos(q0), np.sin(q0)
    return np.stack((g.hip_x + x, g.hip_y + y * c - z * s, y * s + z * c), axis=-1)


def inverse(p: np.ndarray, g: LegGeometry) -> np.ndarray:
    """Joint angles (N, 4, 3) rad putting the foot centres at p (N, 4, 3), body frame.

    Unreachable targets are pulled back onto the workspace boundary (never NaN).
    """
    px = p[..., 0] - g.hip_x
    py = p[..., 1] - g.hip_y
    pz = p[..., 2]
    r_yz2 = np.maximum(py * py + pz * pz - g.l_ab * g.l_ab, 1e-6)
    r = np.sqrt(r_yz2)
    q0 = np.arctan2(pz, py) - np.arctan2(-r, g.l_ab)
    q0 = (q0 + np.pi) % (2.0 * np.pi) - np.pi
    reach = (g.l1 + g.l2) * 0.999
    d = np.sqrt(px * px + r_yz2)
    scale = np.minimum(1.0, reach / np.maximum(d, 1e-9))
    px, r = px * scale, r * scale
    cos_knee = (px * px + r * r - g.l1**2 - g.l2**2) / (2.0 * g.l1 * g.l2)
    q2 = -np.arccos(np.clip(cos_knee, -1.0, 1.0))
    q1 = np.arctan2(-px, r) - np.arctan2(g.l2 * np.sin(q2), g.l1 + g.l2 * np.cos(q2))
    return np.stack((q0, q1, q2), axis=-1)


def jacobian(q: np.ndarray, g: LegGeometry) -> np.ndarray:
    """Foot Jacobians d p / d q (N, 4, 3, 3) (rows x, y, z; columns hip, thigh, calf)."""
    q0, q1, q2 = q[..., 0], q[..., 1], q[..., 2]
    s1, c1 = np.sin(q1), np.cos(q1)
    s12, c12 = np.sin(q1 + q2), np.cos(q1 + q2)
    x = -g.l1 * s1 - g.l2 * s12
    z = -g.l1 * c1 - g.l2 * c12
    y = g.l_ab
    s0, c0 = np.sin(q0), np.cos(q0)
    jac = np.empty(q.shape[:-1] + (3, 3))
    jac[..., 0, 0] = 0.0
    jac[..., 1, 0] = -y * s0 - z * c0
    jac[..., 2, 0] = y * c0 - z * s0
    jac[..., 0, 1] = z
    jac[..., 1, 1] = x * s0
    jac[..., 2, 1] = -x * c0
    jac[..., 0, 2] = -g.l2 * c12
    jac[..., 1, 2] = -g.l2 * s12 * s0
    jac[..., 2, 2] = g.l2 * s12 * c0
    return jac
