"""Scenario geometry (world frame, m, rad): clearances, swept paths, formation slots, goals."""

from __future__ import annotations

import math

import numpy as np

from scenarios.model import Box, Cylinder, Formation, MovingObstacle, Scenario, World
from scenarios.errors import KeyPath

# ------------------------------------------------------------------- geometry


def wrap_angle(angle):
    """``angle`` (rad, a float or an array) wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def bounding_radius(obstacle: Box | Cylinder) -> float:
    if isinstance(obstacle, Cylinder):
        return obstacle.radius
    return math.hypot(*obstacle.half_size)


def clearance_to(point: tuple[float, float], obstacle: Box | Cylinder) -> float:
    """Signed distance (m) from a world point to the obstacle's surface; < 0 inside."""
    dx, dy = point[0] - obstacle.centre[0], point[1] - obstacle.centre[1]
    if isinstance(obstacle, Cylinder):
        return math.hypot(dx, dy) - obstacle.radius
    c, s = math.cos(obstacle.yaw), math.sin(obstacle.yaw)
    lx, ly = c * dx + s * dy, -s * dx + c * dy  # into the box frame
    qx, qy = abs(lx) - obstacle.half_size[0], abs(ly) - obstacle.half_size[1]
    return math.hypot(max(qx, 0.0), max(qy, 0.0)) + min(max(qx, qy), 0.0)


def clearance_field(obstacles: list[Box | Cylinder], points: np.ndarray) -> np.ndarray:
    """``clearance_to`` for many points at once: signed distance (m) from each point
    (..., 2) to the nearest of ``obstacles``' surfaces (inf for none)."""
    best = np.full(points.shape[:-1], np.inf)
    for o in obstacles:
        dx, dy = points[..., 0] - o.centre[0], points[..., 1] - o.centre[1]
        if isinstance(o, Cylinder):
            d = np.hypot(dx, dy) - o.radius
        else:
            c, s = math.cos(o.yaw), math.sin(o.yaw)
            qx = np.abs(c * dx + s * dy) - o.half_size[0]
            qy = np.abs(-s * dx + c * dy) - o.half_size[1]
            d = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0)) + np.minimum(np.maximum(qx, qy), 0.0)
        best = np.minimum(best, d)
    return best


def segment_distance(p: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
    """Distance (m) from point ``p`` to the segment a-b."""
    ax, ay = b[0] - a[0], b[1] - a[1]
    length2 = ax * ax + ay * ay
    t = 0.0 if length2 == 0 else max(0.0, min(1.0, ((p[0] - a[0]) * ax + (p[1] - a[1]) * ay) / length2))
    return math.hypot(p[0] - a[0] - t * ax, p[1] - a[1] - t * ay)


# Step (m) and most samples per segment when measuring a path's clearance to an obstacle.
PATH_SAMPLE_STEP_M = 0.05
PATH_MAX_SAMPLES = 2000


def segment_clearance(a: tuple[float, float], b: tuple[float, float], obstacle: Box | Cylinder) -> float:
    """Smallest surface distance (m) from points along a-b to ``obstacle`` (sampled)."""
    if segment_distance(obstacle.centre, a, b) > bounding_radius(obstacle) + 10.0:
        return math.inf  # far away: skip the sampling
    n = min(max(1, math.ceil(math.dist(a, b) / PATH_SAMPLE_STEP_M)), PATH_MAX_SAMPLES)
    return min(
        clearance_to((a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n), obstacle)
        for k in range(n + 1)
    )


def moving_segments(obstacle: MovingObstacle) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """The straight pieces of a moving obstacle's path (closed when it loops)."""
    points = list(obstacle.waypoints)
    if obstacle.loop and len(points) > 2:
        points.append(points[0])
    return list(zip(points, points[1:]))


def moving_radius(obstacle: MovingObstacle) -> float:
    return obstacle.radius if obstacle.shape == "cylinder" else math.hypot(*obstacle.half_size)


def moving_footprint(obstacle: MovingObstacle, position: tuple[float, float]) -> Box | Cylinder:
    if obstacle.shape == "box":
        return Box(centre=position, half_size=obstacle.half_size, height=obstacle.height)
    return Cylinder(centre=position, radius=obstacle.radius, height=obstacle.height)


def static_obstacles(world: World) -> list[tuple[KeyPath, Box | Cylinder]]:
    items: list[tuple[KeyPath, Box | Cylinder]] = []
    items += [(("world", "boxes", k), b) for k, b in enumerate(world.boxes)]
    items += [(("world", "cylinders", k), c) for k, c in enumerate(world.cylinders)]
    return items


def point_clearance(point: tuple[float, float], world: World) -> tuple[float, KeyPath | None]:
    """Smallest centre-to-surface distance (m) from ``point`` to a static obstacle, and which."""
    best, which = math.inf, None
    for path, obstacle in static_obstacles(world):
        d = clearance_to(point, obstacle)
        if d < best:
            best, which = d, path
    return best, which


def formation_slots(
    formation: Formation, position: tuple[float, float], heading: float
) -> dict[str, tuple[float, float]]:
    """World positions (m) of every robot's slot when the leader is at ``position`` with ``heading`` (rad)."""
    c, s = math.cos(heading), math.sin(heading)
    return {
        rid: (position[0] + c * dx - s * dy, position[1] + s * dx + c * dy)
        for rid, (dx, dy) in formation.offsets.items()
    }


def _final_heading(start: tuple[float, float, float], waypoints: tuple[tuple[float, float], ...]) -> float:
    """Heading (rad) of the leader's last path segment of non-zero length (its start yaw if none)."""
    points = (start[:2],) + tuple(waypoints)
    for a, b in zip(reversed(points[:-1]), reversed(points[1:])):
        if math.dist(a, b) > 1e-6:
            return math.atan2(b[1] - a[1], b[0] - a[0])
    return start[2]


def goal_positions(scenario: Scenario) -> dict[str, tuple[float, float]]:
    """Where each robot should end (world frame, m).

    Per-robot goals, or with a formation: every robot's slot when the leader stands at
    the last waypoint heading along its last path segment (start -> waypoints; the
    leader's start yaw if that path has no length). Same rule as ``scenarios.scoring``.
    """
    formation = scenario.formation
    if formation is None:
        return {r.id: r.goal for r in scenario.robots if r.goal is not None}
    leader = scenario.robot(formation.leader)
    heading = _final_heading(leader.start, formation.waypoints)
    return formation_slots(formation, formation.waypoints[-1], heading)


