"""Formation slots that respect the known map (world frame, m).

A follower's nominal position (its slot: neighbours' or the leader's position plus the
formation offset) can lie inside a wall or just beside it, where the robot cannot stand:
a wedge's wings in a corridor narrower than the wedge. Tracking such a slot stalls the
follower against the wall. ``FreeSlots`` moves a blocked slot the least distance towards
the formation's route (the leader's start and waypoints, which the scenario keeps free) to
the first point with the clearance, so the formation narrows through a bottleneck and
widens again after it. Every follower applies the same rule to its own slot, from the
scenario's static obstacles only (the map every agent loads), so no messages are needed.
"""

from __future__ import annotations

import numpy as np

from scenarios.geometry import clearance_field, static_obstacles
from scenarios.model import World

# Candidate points on the way from the slot to the route (fractions of that way).
STEPS = np.linspace(0.0, 1.0, 21)[1:]


class FreeSlots:
    """Moves nominal positions out of the static obstacles' ``clearance_m`` (m)."""

    def __init__(self, world: World, route: np.ndarray, clearance_m: float) -> None:
        self.obstacles = [obstacle for _, obstacle in static_obstacles(world)]
        self.route = np.asarray(route, dtype=float).reshape(-1, 2)
        self.clearance_m = float(clearance_m)

    def clearance(self, point: np.ndarray) -> float:
        """Distance (m) from ``point`` (2,) to the nearest static obstacle surface."""
        return float(clearance_field(self.obstacles, np.asarray(point, dtype=float)[:2]))

    def adjust(self, xhat: np.ndarray) -> np.ndarray:
        """x̂ (T, 4) with every blocked position moved towards the route until free (kept
        where no point on the way is free). Headings and speeds are left as they are."""
        if not self.obstacles or len(self.route) == 0:
            return xhat
        # One field evaluation for the whole horizon, and one for every blocked slot's
        # candidates together: this runs every tick.
        blocked = np.flatnonzero(clearance_field(self.obstacles, xhat[:, :2]) < self.clearance_m)
        if not len(blocked):
            return xhat
        p = xhat[blocked, :2]  # (B, 2)
        towards = nearest_on_polyline(self.route, p) - p
        candidates = p[:, None, :] + STEPS[None, :, None] * towards[:, None, :]  # (B, steps, 2)
        free = clearance_field(self.obstacles, candidates) >= self.clearance_m
        found = free.any(axis=1)
        if not found.any():
            return xhat
        out = xhat.copy()
        out[blocked[found], :2] = candidates[found, free.argmax(axis=1)[found]]
        return out


def nearest_on_polyline(points: np.ndarray, position: np.ndarray) -> np.ndarray:
    """The point (2,) of the polyline ``points`` (n, 2) nearest ``position`` (2,), m; for
    positions (B, 2), each one's (B, 2)."""
    position = np.asarray(position, dtype=float)
    many = position.reshape(-1, 2)
    if len(points) == 1:
        out = np.repeat(points[:1], len(many), axis=0)
        return out if position.ndim > 1 else out[0]
    a, b = points[:-1], points[1:]
    ab = b - a
    length2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    # Every position against every segment as rows of one (B * segments, 2) array: each
    # row computed as one position alone computes it.
    rows = len(many) * len(ab)
    rel = (many[:, None, :] - a[None, :, :]).reshape(rows, 2)
    ab_rows = np.tile(ab, (len(many), 1))
    s = np.clip(np.einsum("ij,ij->i", rel, ab_rows) / np.tile(length2, len(many)), 0.0, 1.0)
    foot = np.tile(a, (len(many), 1)) + s[:, None] * ab_rows
    gap = np.linalg.norm(foot - np.repeat(many, len(ab), axis=0), axis=1).reshape(len(many), len(ab))
    out = foot.reshape(len(many), len(ab), 2)[np.arange(len(many)), np.argmin(gap, axis=1)]
    return out if position.ndim > 1 else out[0]
