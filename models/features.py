"""SAPIE-CBF input layout and element features, shared by training (torch) and run time (numpy).

One source of truth for three things, so training and the deployed filter cannot drift:

* :class:`FeatureSpec` — sensing radius, fade band, normalisation scales and the padded
  element counts; it is written into the model's metadata and checked when loading.
* :func:`pack_observation` — raw world-frame arrays -> the padded-and-masked network inputs
  (nearest elements first, positions taken relative to the robot so float32 stays exact).
* :func:`element_features` / :func:`own_features` — the differentiable feature map, written
  against an array namespace ``xp`` (``numpy`` or ``torch``). It returns each feature's
  value *and* its exact partial derivatives with respect to the element's relative
  position (rx, ry), the robot heading theta and speed v, so the network's dh/dx is
  exact (chain rule: dh/dfeature from the network, dfeature/dx from here).

Frames: inputs are world frame; features are in the robot's BODY frame (x forward, y left),
so h is invariant to translation and rotation of the whole scene. Units: m, rad, s.

Fading: every element feature is multiplied by a C2 weight w(d) that is 1 up to
``sensing_radius - fade_band`` and 0 at and beyond the sensing radius. An element at the
radius therefore has the all-zero ("neutral") feature vector, which is also the feature of
a padded slot and of the always-present neutral slot in the network's max pooling, so h
is continuous (C2) as an element enters or leaves range.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

# Order of the tangent axis returned by element_features: d/d(rx, ry, theta, v).
TANGENT_NAMES = ("rx", "ry", "theta", "v")

# Element feature names (each multiplied by the fade weight w). Neighbours use all of
# them; obstacle points leave out the relative heading (a scan point has none).
NEIGHBOUR_FEATURES = (
    "w", "bx", "by", "dist", "ux", "uy", "rvx", "rvy", "closing", "tangential",
    "wbx", "wby", "cos_dheading", "sin_dheading",
)
OBSTACLE_FEATURES = NEIGHBOUR_FEATURES[:-2]


@dataclass(frozen=True)
class FeatureSpec:
    """Geometry and normalisation of the SAPIE-CBF inputs (all SI units).

    sensing_radius_m: elements at or beyond it are neutral (ignored), m.
    fade_band_m: width of the fade-out ring inside the sensing radius, m.
    length_scale_m: positions/distances are divided by this, m.
    speed_scale_m_s: velocities are divided by this, m/s.
    distance_eps_m: regularises |r| near 0 so unit vectors stay finite, m.
    max_neighbours / max_obstacle_points: padded slots per channel at run time (nearest
    kept). The exported graph has a dynamic element dimension; these fix the buffers.
    """

    sensing_radius_m: float = 3.0
    fade_band_m: float = 0.75
    length_scale_m: float = 1.0
    speed_scale_m_s: float = 1.0
    distance_eps_m: float = 1.0e-3
    max_neighbours: int = 16
    max_obstacle_points: int = 32

    def __post_init__(self) -> None:
        if not 0 < self.fade_band_m <= self.sensing_radius_m:
            raise ValueError("need 0 < fade_band_m <= sensing_radius_m")
        if self.length_scale_m <= 0 or self.speed_scale_m_s <= 0 or self.distance_eps_m <= 0:
            raise ValueError("scales must be > 0")
        if self.max_neighbours < 1 or self.max_obstacle_points < 1:
            raise ValueError("need at least one padded slot per channel")

    @property
    def n_neighbour_features(self) -> int:
        return len(NEIGHBOUR_FEATURES)

    @property
    def n_obstacle_features(self) -> int:
        return len(OBSTACLE_FEATURES)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "FeatureSpec":
        return cls(**data)


# --- the differentiable feature map (xp-generic) ---------------------------------------------


class _Dual:
    """A value with its 4 partials d/d(rx, ry, theta, v); python 0.0 stands for a zero partial.

    Only the handful of operations the feature map needs; works for numpy and torch.
    """

    __slots__ = ("v", "d")

    def __init__(self, value: Any, partials: tuple[Any, Any, Any, Any]) -> None:
        self.v = value
        self.d = partials

    def __add__(self, o: "_Dual") -> "_Dual":
        return _Dual(self.v + o.v, tuple(a + b for a, b in zip(self.d, o.d)))

    def __sub__(self, o: "_Dual") -> "_Dual":
        return _Dual(self.v - o.v, tuple(a - b for a, b in zip(self.d, o.d)))

    def __mul__(self, o: "_Dual") -> "_Dual":
        return _Dual(self.v * o.v, tuple(a * o.v + self.v * b for a, b in zip(self.d, o.d)))

    def scale(self, k: float) -> "_Dual":
        return _Dual(self.v * k, tuple(a * k for a in self.d))

    def div(self, o: "_Dual") -> "_Dual":
        inv = 1.0 / o.v
        q = self.v * inv
        return _Dual(q, tuple((a - q * b) * inv for a, b in zip(self.d, o.d)))


def fade_weight(xp: Any, dist: Any, spec: FeatureSpec) -> tuple[Any, Any]:
    """w(d) and dw/dd: 1 for d <= R - band, 0 for d >= R, quintic smoothstep between (C2)."""
    t = xp.clip((spec.sensing_radius_m - dist) / spec.fade_band_m, 0.0, 1.0)
    w = t * t * t * (10.0 + t * (-15.0 + 6.0 * t))
    dw_dt = 30.0 * t * t * (1.0 - t) * (1.0 - t)
    return w, dw_dt * (-1.0 / spec.fade_band_m)


def element_features(
    xp: Any,
    rel: Any,
    vel: Any,
    theta: Any,
    v: Any,
    mask: Any,
    spec: FeatureSpec,
    heading: Any = None,
    with_jacobian: bool = True,
) -> tuple[Any, Any]:
    """Body-frame features of elements and their partials.

    rel: (..., E, 2) element position minus robot position, world frame, m.
    vel: (..., E, 2) element velocity, world frame, m/s.
    theta, v: (..., 1) robot heading rad and speed m/s (broadcast over E).
    mask: (..., E) 1 for a real element, 0 for a padded slot.
    heading: (..., E) element heading rad (neighbours) or None (obstacle points).
    Returns features (..., E, F) and jacobian (..., E, F, 4) w.r.t. (rx, ry, theta, v)
    (None when with_jacobian is False); both are exactly 0 for padded slots and for
    elements at/after the sensing radius.
    """
    rx, ry = rel[..., 0], rel[..., 1]
    wx, wy = vel[..., 0], vel[..., 1]
    c, s = xp.cos(theta), xp.sin(theta)
    bx_v = c * rx + s * ry  # body frame: x forward, y left
    by_v = -s * rx + c * ry
    bx = _Dual(bx_v, (c, s, by_v, 0.0))
    by = _Dual(by_v, (-s, c, -bx_v, 0.0))
    dist_v = xp.sqrt(bx_v * bx_v + by_v * by_v + spec.distance_eps_m**2)
    dist = _Dual(dist_v, (rx / dist_v, ry / dist_v, 0.0, 0.0))  # |r| is rotation invariant
    w_v, dw = fade_weight(xp, dist_v, spec)
    w = _Dual(w_v, tuple(dw * p for p in dist.d))
    wbx_v = c * wx + s * wy
    wby_v = -s * wx + c * wy
    wbx = _Dual(wbx_v, (0.0, 0.0, wby_v, 0.0))
    wby = _Dual(wby_v, (0.0, 0.0, -wbx_v, 0.0))
    own = _Dual(v, (0.0, 0.0, 0.0, 1.0))  # own body-frame velocity is (v, 0)
    rvx = wbx - own
    rvy = wby
    ux, uy = bx.div(dist), by.div(dist)
    closing = (ux * rvx + uy * rvy).scale(-1.0)  # > 0 when approaching, m/s
    tangential = ux * rvy - uy * rvx
    L, V = 1.0 / spec.length_scale_m, 1.0 / spec.speed_scale_m_s
    raw = [
        bx.scale(L), by.scale(L), dist.scale(L), ux, uy, rvx.scale(V), rvy.scale(V),
        closing.scale(V), tangential.scale(V), wbx.scale(V), wby.scale(V),
    ]
    if heading is not None:
        cd, sd = xp.cos(heading - theta), xp.sin(heading - theta)
        raw.append(_Dual(cd, (0.0, 0.0, sd, 0.0)))
        raw.append(_Dual(sd, (0.0, 0.0, -cd, 0.0)))
    faded = [w] + [w * q for q in raw]
    zero = 0.0 * rx
    m = mask * 1.0
    feats = xp.stack([q.v * m for q in faded], -1)
    if not with_jacobian:
        return feats, None
    jac = xp.stack(
        [xp.stack([(p + zero) * m for p in q.d], -1) for q in faded], -2
    )
    return feats, jac


def own_features(v: Any, spec: FeatureSpec) -> Any:
    """Own-state features (..., 1): speed / speed scale. d/dv = 1 / speed_scale.

    Position and heading do not appear: h is translation and rotation invariant.
    """
    return v * (1.0 / spec.speed_scale_m_s)


# --- packing (numpy) ---------------------------------------------------------------------------


@dataclass
class PackedInputs:
    """Preallocated network inputs for one robot (batch of 1), float32.

    state: (1, 4) robot state with px = py = 0 (element positions are relative to it).
    nb_state: (1, K, 4) neighbour (rx, ry, theta, v); nb_vel: (1, K, 2); nb_mask: (1, K).
    ob_pos: (1, M, 2) obstacle point positions relative to the robot; ob_vel: (1, M, 2);
    ob_mask: (1, M).
    """

    state: np.ndarray
    nb_state: np.ndarray
    nb_vel: np.ndarray
    nb_mask: np.ndarray
    ob_pos: np.ndarray
    ob_vel: np.ndarray
    ob_mask: np.ndarray

    @classmethod
    def allocate(cls, spec: FeatureSpec) -> "PackedInputs":
        k, m = spec.max_neighbours, spec.max_obstacle_points
        f = np.float32
        return cls(
            state=np.zeros((1, 4), f),
            nb_state=np.zeros((1, k, 4), f),
            nb_vel=np.zeros((1, k, 2), f),
            nb_mask=np.zeros((1, k), f),
            ob_pos=np.zeros((1, m, 2), f),
            ob_vel=np.zeros((1, m, 2), f),
            ob_mask=np.zeros((1, m), f),
        )

    def feeds(self) -> dict[str, np.ndarray]:
        """Inputs by ONNX input name (see models.export.INPUT_NAMES)."""
        return {
            "state": self.state, "nb_state": self.nb_state, "nb_vel": self.nb_vel,
            "nb_mask": self.nb_mask, "ob_pos": self.ob_pos, "ob_vel": self.ob_vel,
            "ob_mask": self.ob_mask,
        }


def _nearest_in_range(rel: np.ndarray, limit: int, radius: float) -> np.ndarray:
    """Indices of finite rows of rel (N,2) strictly inside radius, nearest first, at most limit."""
    if rel.shape[0] == 0:
        return np.zeros(0, dtype=np.intp)
    d2 = np.einsum("ij,ij->i", rel, rel)
    ok = np.flatnonzero(np.isfinite(d2) & (d2 < radius * radius))
    if ok.size > limit:
        ok = ok[np.argpartition(d2[ok], limit - 1)[:limit]]
    return ok


def pack_observation(
    spec: FeatureSpec,
    out: PackedInputs,
    state: np.ndarray,
    neighbour_states: np.ndarray,
    neighbour_velocities: np.ndarray,
    obstacle_points: np.ndarray,
    obstacle_velocities: np.ndarray,
) -> tuple[int, int]:
    """Fill ``out`` from world-frame arrays; returns (neighbours used, points used).

    Elements outside the sensing radius are dropped (their features would be neutral
    anyway); if more remain than there are slots, the nearest are kept. Non-finite
    element rows are dropped, non-finite velocities read as 0. Positions are made
    relative to the robot in float64 before the float32 cast.
    """
    p = state[:2]
    nb = np.asarray(neighbour_states, dtype=float).reshape(-1, 4)
    nv = np.asarray(neighbour_velocities, dtype=float).reshape(-1, 2)
    op = np.asarray(obstacle_points, dtype=float).reshape(-1, 2)
    ov = np.asarray(obstacle_velocities, dtype=float).reshape(-1, 2)
    out.state[0, 0] = 0.0
    out.state[0, 1] = 0.0
    out.state[0, 2] = state[2]
    out.state[0, 3] = state[3]
    r = spec.sensing_radius_m
    nb_rel = nb[:, :2] - p
    keep = _nearest_in_range(nb_rel, spec.max_neighbours, r)
    keep = keep[np.all(np.isfinite(nb[keep, 2:]), axis=1)]
    k = keep.size
    out.nb_state[0, :k, :2] = nb_rel[keep]
    out.nb_state[0, :k, 2:] = nb[keep, 2:]
    out.nb_state[0, k:] = 0.0
    out.nb_vel[0, :k] = np.nan_to_num(nv[keep], nan=0.0, posinf=0.0, neginf=0.0)
    out.nb_vel[0, k:] = 0.0
    out.nb_mask[0, :k] = 1.0
    out.nb_mask[0, k:] = 0.0
    ob_rel = op - p
    keep = _nearest_in_range(ob_rel, spec.max_obstacle_points, r)
    m = keep.size
    out.ob_pos[0, :m] = ob_rel[keep]
    out.ob_pos[0, m:] = 0.0
    out.ob_vel[0, :m] = np.nan_to_num(ov[keep], nan=0.0, posinf=0.0, neginf=0.0)
    out.ob_vel[0, m:] = 0.0
    out.ob_mask[0, :m] = 1.0
    out.ob_mask[0, m:] = 0.0
    return k, m
