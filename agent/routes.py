"""Routes round the known map's static obstacles (world frame, m).

A robot with its own goal walks the straight line to it unless the map's boxes and
cylinders are in the way (a wall with a door): then ``plan_route`` finds the cheapest
path on a grid whose free cells keep ``clearance_m`` from every static obstacle, where a
step costs more the closer it passes than ``prefer_m``, and shortens it to the few
waypoints that still see each other without coming closer to the obstacles than the
path they replace (or ``prefer_m``). So a route goes through the middle of a door, not
along the edge of what the filter allows, where it would fight the filter all the way
through. Every agent plans from the scenario it loads, so each can also compute the
others' routes.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from scenarios.geometry import clearance_field, static_obstacles
from scenarios.model import Box, Cylinder, World

Point = tuple[float, float]

# Grid cell size, m, and the spacing of the samples that check a segment's clearance, m.
RESOLUTION_M = 0.1
SAMPLE_M = 0.05
# A step at clearance c < prefer_m costs (1 + PROXIMITY_WEIGHT * (prefer_m - c) / prefer_m)
# times its length; a shortcut may come this much closer than the path it replaces (the
# cells' clearance is sampled, the segment's finer), m.
PROXIMITY_WEIGHT = 2.0
SHORTCUT_TOLERANCE_M = 0.02


def segment_clearance(obstacles: list[Box | Cylinder], a: Point, b: Point) -> float:
    """The least clearance (m) of the samples of segment a-b from the obstacles."""
    n = max(1, math.ceil(math.dist(a, b) / SAMPLE_M))
    s = np.linspace(0.0, 1.0, n + 1)[:, None]
    pts = np.asarray(a) + s * (np.asarray(b) - np.asarray(a))
    return float(np.min(clearance_field(obstacles, pts)))


def segment_is_free(obstacles: list[Box | Cylinder], a: Point, b: Point, clearance_m: float) -> bool:
    """Whether every sample of a-b keeps ``clearance_m`` from the obstacles."""
    return segment_clearance(obstacles, a, b) >= clearance_m


def plan_route(world: World, start: Point, goal: Point, clearance_m: float,
               prefer_m: float | None = None) -> tuple[Point, ...]:
    """Waypoints (the goal last, the start not included) from ``start`` to ``goal`` keeping
    ``clearance_m`` from the static obstacles where the map allows, and up to ``prefer_m``
    (default ``clearance_m``) where it costs little: ``(goal,)`` when the straight line
    keeps ``clearance_m``, or when no such path exists (the filter then does what it can)."""
    obstacles = [o for _, o in static_obstacles(world)]
    if not obstacles or segment_is_free(obstacles, start, goal, clearance_m):
        return (tuple(goal),)
    prefer = max(clearance_m, prefer_m if prefer_m is not None else clearance_m)
    grid = _Grid(world, obstacles, clearance_m, prefer)
    cells = grid.shortest_path(grid.cell_of(start), grid.cell_of(goal))
    if cells is None:
        return (tuple(goal),)
    path = [tuple(start)] + [grid.centre(c) for c in cells[1:-1]] + [tuple(goal)]
    kept = [math.inf] + [float(grid.clearance[c]) for c in cells[1:-1]] + [math.inf]
    return tuple(_shortcut(obstacles, path, kept, clearance_m, prefer)[1:])


def _shortcut(obstacles: list[Box | Cylinder], path: list[Point], kept: list[float], clearance_m: float,
              prefer_m: float) -> list[Point]:
    """The path with every run of points that see each other replaced by its ends, where
    the straight segment keeps ``clearance_m`` and comes no closer to the obstacles than
    the run's own points (``kept``, m) or ``prefer_m``, whichever is less."""
    out = [path[0]]
    i = 0
    while i < len(path) - 1:
        j = len(path) - 1
        while j > i + 1:
            need = max(clearance_m, min(prefer_m, min(kept[i + 1:j])) - SHORTCUT_TOLERANCE_M)
            if segment_clearance(obstacles, path[i], path[j]) >= need:
                break
            j -= 1
        out.append(path[j])
        i = j
    return out


class _Grid:
    """Cells of the arena; a cell is free when its centre keeps the clearance."""

    def __init__(self, world: World, obstacles: list[Box | Cylinder], clearance_m: float, prefer_m: float) -> None:
        self.lo = np.asarray(world.origin, dtype=float) - 0.5 * np.asarray(world.size, dtype=float)
        self.shape = tuple(int(math.ceil(s / RESOLUTION_M)) for s in world.size)
        ix, iy = np.meshgrid(np.arange(self.shape[0]), np.arange(self.shape[1]), indexing="ij")
        centres = self.lo + (np.stack([ix, iy], axis=-1) + 0.5) * RESOLUTION_M
        self.clearance = clearance_field(obstacles, centres)
        self.free = self.clearance >= clearance_m
        # What a unit step into a cell costs: 1 at ``prefer_m`` or more, more when closer.
        self.step_cost = 1.0 + PROXIMITY_WEIGHT * np.clip(prefer_m - self.clearance, 0.0, None) / prefer_m

    def cell_of(self, p: Point) -> tuple[int, int]:
        i = int(np.clip((p[0] - self.lo[0]) // RESOLUTION_M, 0, self.shape[0] - 1))
        j = int(np.clip((p[1] - self.lo[1]) // RESOLUTION_M, 0, self.shape[1] - 1))
        return i, j

    def centre(self, cell: tuple[int, int]) -> Point:
        return (float(self.lo[0] + (cell[0] + 0.5) * RESOLUTION_M), float(self.lo[1] + (cell[1] + 0.5) * RESOLUTION_M))

    def shortest_path(self, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]] | None:
        """A* over 8-connected cells. The start and goal cells may be blocked (a robot
        standing within the clearance), every other cell on the path is free."""
        moves = [(di, dj, math.hypot(di, dj)) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]
        best = {start: 0.0}
        came: dict[tuple[int, int], tuple[int, int]] = {}
        frontier = [(0.0, 0.0, start)]
        while frontier:
            _, cost, cell = heapq.heappop(frontier)
            if cell == goal:
                path = [cell]
                while cell in came:
                    cell = came[cell]
                    path.append(cell)
                return path[::-1]
            if cost > best.get(cell, math.inf):
                continue
            for di, dj, step in moves:
                nxt = (cell[0] + di, cell[1] + dj)
                if not (0 <= nxt[0] < self.shape[0] and 0 <= nxt[1] < self.shape[1]):
                    continue
                if nxt != goal and not self.free[nxt]:
                    continue
                new = cost + step * float(self.step_cost[nxt])
                if new < best.get(nxt, math.inf):
                    best[nxt], came[nxt] = new, cell
                    heapq.heappush(frontier, (new + math.hypot(goal[0] - nxt[0], goal[1] - nxt[1]), new, nxt))
        return None


def planning_clearance(config) -> float:
    """The clearance (m) that plans made on the map keep from its static obstacles: the
    filter's obstacle distance plus ``map_margin_m`` (an agent.config.ControllerConfig)."""
    from agent.safety import clearances  # here: agent.safety imports the config only

    return clearances(config)[1] + config.map_margin_m


def formation_route(scenario, config) -> tuple[Point, ...] | None:
    """The formation leader's waypoints round the map's static obstacles
    (``config.formation_routes``; a scenarios.model.Scenario and an
    agent.config.ControllerConfig): every leg of the formation's path planned as
    ``plan_route`` plans a robot's own route, at the leader's own clearance. None without a
    formation, the option, or a static obstacle; every agent computes the same route."""
    formation = scenario.formation
    if formation is None or not config.formation_routes or not scenario.world.boxes and not scenario.world.cylinders:
        return None
    clearance = planning_clearance(config)
    obstacles = [o for _, o in static_obstacles(scenario.world)]
    here = tuple(scenario.robot(formation.leader).start[:2])
    # The formation ends at the heading of the task's last leg (its slots are laid out
    # in that frame): a detour's last leg runs along it, for the formation's depth and a
    # metre more, where that stretch is free.
    depth = max([-dx for dx, _ in formation.offsets.values()] + [0.0]) + 1.0
    route: list[Point] = []
    for i, waypoint in enumerate(formation.waypoints):
        goal = tuple(waypoint)
        if i == len(formation.waypoints) - 1:
            leg = np.asarray(goal) - np.asarray(here)
            length = float(np.hypot(*leg))
            if length > depth and not segment_is_free(obstacles, here, goal, clearance):
                approach = tuple(float(c) for c in np.asarray(goal) - leg * (depth / length))
                if segment_is_free(obstacles, approach, goal, clearance):
                    route.extend(plan_route(scenario.world, here, approach, clearance,
                                            config.route_prefer_clearance_m))
                    here = approach
        route.extend(plan_route(scenario.world, here, goal, clearance, config.route_prefer_clearance_m))
        here = goal
    return tuple(route)


def map_routes(scenario, config) -> dict[str, tuple[Point, ...]]:
    """{robot id: waypoints} of every robot with its own goal in a map with static
    obstacles (``config.map_routes``; a scenarios.model.Scenario and an
    agent.config.ControllerConfig): ``(goal,)`` where the straight line keeps the
    clearance, else a planned route. Every agent computes the same dict."""
    if not config.map_routes or not scenario.world.boxes and not scenario.world.cylinders:
        return {}
    formation = scenario.formation
    members = set(formation.offsets) | {formation.leader} if formation is not None else set()
    clearance = planning_clearance(config)
    routes = {}
    for spec in scenario.robots:
        if spec.id in members or spec.goal is None:
            continue
        routes[spec.id] = plan_route(scenario.world, tuple(spec.start[:2]), tuple(spec.goal), clearance,
                                     config.route_prefer_clearance_m)
    return routes
