"""Built-in parameterised scenario families (``swarm eval FAMILY -p key=value … --seed N``).

Each family is a plain function of typed keyword parameters with defaults that returns a
checked :class:`scenarios.model.Scenario`; :data:`FAMILIES` describes their parameters
(type, default, valid range) for the CLI and the docs, and :func:`build_family` coerces
``-p`` strings, rejects unknown names and out-of-range values with a :class:`ScenarioError`.

Geometry (world frame, m, rad, s): robots are Go1-sized (safety distance 0.6 m centre to
centre, obstacle clearance 0.35 m), formations cruise at 0.5 m/s, and the layout numbers
every family shares live in :class:`FamilyLayout`. Robot ids are ``r1``…``rN``; in a
formation ``r1`` is the leader.
"""

from __future__ import annotations

import inspect
import math
import random
from dataclasses import dataclass, field, replace
from typing import Any, Callable

from scenarios.perturb import perturbed
from scenarios.model import ROBOT_TYPES, Box, Cylinder, Formation, MovingObstacle, RobotSpec, Scenario, World
from scenarios.random_fields import RandomField, uniform
from scenarios.errors import ScenarioError
from scenarios.reader import add_random_fields
from scenarios.checks import check_scenario

__all__ = [
    "FamilyLayout",
    "Param",
    "Family",
    "FAMILIES",
    "FORMATION_SHAPES",
    "build_family",
    "coerce_params",
    "circle_swap",
    "crossing",
    "obstacle_field",
    "corridor",
    "doorway",
    "moving_obstacle",
    "random_goals",
    "formation_layout",
    "LAYOUT",
]

FORMATION_SHAPES = ("wedge", "line", "column")


@dataclass(frozen=True)
class FamilyLayout:
    """Layout constants shared by the families (m, m/s, s)."""

    cruise_speed: float = 0.5  # formation / nominal walking speed, m/s
    formation_spacing: float = 1.2  # neighbour spacing inside a formation, m
    group_spacing: float = 1.0  # spacing of robots queued in a group, m
    world_margin: float = 2.0  # free floor between the outermost robot/goal and the wall, m
    wall_thickness: float = 0.2  # m
    time_base_s: float = 30.0  # time limit = base + factor × (longest path / cruise speed) …
    time_factor: float = 3.0  # … rounded up to 10 s
    obstacle_radius: float = 0.3  # moving obstacle (a person / chair), m
    barrier_thickness: float = 0.3  # doorway wall, m


LAYOUT = FamilyLayout()


def _time_limit(path_length: float) -> float:
    raw = LAYOUT.time_base_s + LAYOUT.time_factor * path_length / LAYOUT.cruise_speed
    return float(10 * math.ceil(raw / 10))


def _world_around(points: list[tuple[float, float]], *, extra: float = 0.0, **kw: Any) -> World:
    """A walled world centred on the bounding box of ``points`` plus the margin."""
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    pad = LAYOUT.world_margin + LAYOUT.wall_thickness + extra
    size = (round(max(xs) - min(xs) + 2 * pad, 3), round(max(ys) - min(ys) + 2 * pad, 3))
    origin = (round((max(xs) + min(xs)) / 2, 3), round((max(ys) + min(ys)) / 2, 3))
    return World(size=size, origin=origin, walls=True, wall_thickness=LAYOUT.wall_thickness, **kw)


def _checked(scenario: Scenario) -> Scenario:
    check_scenario(scenario)
    return scenario


def _ids(n: int) -> list[str]:
    return [f"r{k + 1}" for k in range(n)]


def formation_layout(
    shape: str, n: int, spacing: float
) -> tuple[dict[str, tuple[float, float]], dict[str, tuple[str, ...]], tuple[str, ...]]:
    """Offsets (formation frame, m), topology and hears_leader for ``n`` robots in ``shape``.

    wedge: a V behind the leader; line: abreast (side by side) with the leader in the
    middle; column: single file behind the leader. Followers are ranked outward from the
    leader on each side: rank-1 robots hear the leader, rank-r robots use the robot of
    rank r-1 on their side, and the two robots of equal rank are linked laterally (both
    ways). A column is a chain: r2 hears the leader, r(k) uses r(k-1).
    """
    ids = _ids(n)
    offsets = {ids[0]: (0.0, 0.0)}
    topology: dict[str, tuple[str, ...]] = {ids[0]: ()}
    hears: list[str] = []
    if shape == "column":
        for k in range(1, n):
            offsets[ids[k]] = (-k * spacing, 0.0)
            topology[ids[k]] = () if k == 1 else (ids[k - 1],)
            if k == 1:
                hears.append(ids[k])
        return offsets, topology, tuple(hears)
    rank_side: dict[tuple[int, int], str] = {}
    for k in range(1, n):
        rank, side = (k + 1) // 2, (1 if k % 2 else -1)
        rank_side[(rank, side)] = ids[k]
        back = -rank * spacing if shape == "wedge" else 0.0
        offsets[ids[k]] = (back, side * rank * spacing)
    for (rank, side), rid in rank_side.items():
        links = []
        if rank == 1:
            hears.append(rid)
        else:
            links.append(rank_side[(rank - 1, side)])
        if (rank, -side) in rank_side:
            links.append(rank_side[(rank, -side)])
        topology[rid] = tuple(links)
    topology = {rid: topology[rid] for rid in ids}
    return offsets, topology, tuple(hears)


def _formation_scenario(
    name: str,
    *,
    shape: str,
    n: int,
    spacing: float,
    leader_start: tuple[float, float],
    goal: tuple[float, float],
    robot_type: str,
    boxes: tuple[Box, ...] = (),
    cylinders: tuple[Cylinder, ...] = (),
    moving: tuple[MovingObstacle, ...] = (),
    extra_points: tuple[tuple[float, float], ...] = (),
    seed: int,
    description: str,
    params: dict[str, Any],
) -> Scenario:
    """A formation starting in its slots at ``leader_start`` heading to ``goal`` (one waypoint)."""
    offsets, topology, hears = formation_layout(shape, n, spacing)
    heading = math.atan2(goal[1] - leader_start[1], goal[0] - leader_start[0])
    c, s = math.cos(heading), math.sin(heading)

    def at(p: tuple[float, float], off: tuple[float, float]) -> tuple[float, float]:
        return (round(p[0] + c * off[0] - s * off[1], 6), round(p[1] + s * off[0] + c * off[1], 6))

    robots = tuple(
        RobotSpec(id=rid, type=robot_type, start=(*at(leader_start, off), heading))
        for rid, off in offsets.items()
    )
    goals = [at(goal, off) for off in offsets.values()]
    points = [r.start[:2] for r in robots] + goals + list(extra_points)
    world = _world_around(points, boxes=boxes, cylinders=cylinders, moving=moving)
    formation = Formation(
        leader="r1", offsets=offsets, topology=topology, hears_leader=hears,
        waypoints=(goal,), cruise_speed=LAYOUT.cruise_speed,
    )
    return Scenario(
        name=name, description=description, robots=robots, world=world, formation=formation,
        time_limit_s=_time_limit(math.dist(leader_start, goal)), seed=seed, params=params,
    )


# ------------------------------------------------------------------ families


CIRCLE_SWAP_RADIUS_M = 4.0


def circle_swap(robots: int = 8, radius: float | None = None, robot_type: str = "xg", seed: int = 0) -> Scenario:
    """``robots`` on a circle of ``radius`` m about the origin, each going to its antipode.

    Exactly symmetric (no noise): robot k starts at angle 2πk/N facing the centre. The
    default radius is 4 m, or for more than 32 robots the least radius that starts them
    0.7 m apart (rounded up to 0.1 m).
    """
    gap = Scenario.safety_distance_m + 0.1
    if radius is None:
        least = gap / (2 * math.sin(math.pi / robots)) if robots > 1 else 0.0
        radius = max(CIRCLE_SWAP_RADIUS_M, math.ceil(least * 10) / 10)
    chord = 2 * radius * math.sin(math.pi / robots)
    if robots > 1 and chord < gap:
        need = gap / (2 * math.sin(math.pi / robots))
        raise ScenarioError(
            f"{robots} robots on radius {radius} m start {chord:.2f} m apart; use radius >= {need:.2f}",
            path=("radius",), source="circle-swap",
        )
    specs = []
    for k, rid in enumerate(_ids(robots)):
        a = 2 * math.pi * k / robots
        start = (round(radius * math.cos(a), 6), round(radius * math.sin(a), 6))
        specs.append(RobotSpec(id=rid, type=robot_type, start=(*start, a + math.pi),
                               goal=(-start[0], -start[1])))
    points = [(radius, radius), (-radius, -radius)]
    return _checked(Scenario(
        name="circle-swap",
        description=f"{robots} robots on a {radius} m circle swap to their antipodes",
        robots=tuple(specs), world=_world_around(points),
        time_limit_s=_time_limit(2 * radius), seed=seed,
        params={"robots": robots, "radius": radius, "robot_type": robot_type},
    ))


def crossing(groups: int = 4, per_group: int = 1, arm_length: float = 5.0,
             robot_type: str = "xg", seed: int = 0) -> Scenario:
    """``groups`` columns of ``per_group`` robots on arms at angles 2πg/G, meeting at the origin.

    The group's front robot stands ``arm_length`` m from the origin, the others queue
    behind it 1 m apart; each robot's goal is its mirror image through the origin.
    """
    specs = []
    gap = LAYOUT.group_spacing
    for g in range(groups):
        a = 2 * math.pi * g / groups
        for q in range(per_group):
            r = arm_length + q * gap
            start = (round(r * math.cos(a), 6), round(r * math.sin(a), 6))
            specs.append(RobotSpec(id=f"r{len(specs) + 1}", type=robot_type,
                                   start=(*start, a + math.pi), goal=(-start[0], -start[1])))
    far = arm_length + (per_group - 1) * gap
    scenario = Scenario(
        name="crossing",
        description=f"{groups} groups of {per_group} cross at the origin from {arm_length} m out",
        robots=tuple(specs), world=_world_around([(far, far), (-far, -far)]),
        time_limit_s=_time_limit(2 * far), seed=seed,
        params={"groups": groups, "per_group": per_group, "arm_length": arm_length, "robot_type": robot_type},
    )
    return _checked(scenario)


def obstacle_field(robots: int = 5, obstacles: int = 12, seed: int | None = None, shape: str = "wedge",
                   spacing: float = 1.2, robot_type: str = "xg", *, scenario_seed: int = 0) -> Scenario:
    """A formation crosses a seeded random field of cylinders (r 0.2–0.4 m) along +x.

    The field spans 8 m across and at least 8 m along the path (0.5 m more per obstacle
    over 16), starting 1.5 m ahead of the leader; ``seed`` pins the layout, otherwise
    ``scenario_seed`` (the scenario's seed, ``--seed``) decides it.
    """
    offsets, _, _ = formation_layout(shape, robots, spacing)
    depth = max(-dx for dx, _ in offsets.values())
    half_width = max(abs(dy) for _, dy in offsets.values())
    length = max(8.0, 0.5 * obstacles)
    field_half = max(4.0, half_width + 1.0)
    lead = (-length / 2 - 1.5, 0.0)
    goal = (length / 2 + 1.5 + depth, 0.0)
    field_spec = RandomField(region_min=(-length / 2, -field_half), region_max=(length / 2, field_half),
                             count=obstacles, shapes=("cylinder",), radius=(0.2, 0.4), seed=seed)
    params = {"robots": robots, "obstacles": obstacles, "seed": seed, "shape": shape,
              "spacing": spacing, "robot_type": robot_type}
    base = _formation_scenario(
        "obstacle-field", shape=shape, n=robots, spacing=spacing, leader_start=lead, goal=goal,
        robot_type=robot_type, extra_points=((0.0, field_half), (0.0, -field_half)), seed=scenario_seed,
        description=f"{robots} robots in a {shape} through {obstacles} random obstacles", params=params,
    )
    check_scenario(base)
    scenario, _ = add_random_fields(base, [field_spec])
    return _checked(scenario)


def _barrier_boxes(x0: float, x1: float, gap_half: float, world: World) -> tuple[Box, Box]:
    """Two boxes spanning x0..x1 from |y| = gap_half out to the world's edge (m)."""
    y_lo = world.origin[1] - world.size[1] / 2
    y_hi = world.origin[1] + world.size[1] / 2
    cx, hx = (x0 + x1) / 2, (x1 - x0) / 2
    top = Box(centre=(cx, (gap_half + y_hi) / 2), half_size=(hx, (y_hi - gap_half) / 2))
    bottom = Box(centre=(cx, (y_lo - gap_half) / 2), half_size=(hx, (-gap_half - y_lo) / 2))
    return top, bottom


def corridor(width: float = 1.6, robots: int = 3, length: float = 6.0, shape: str = "wedge",
             robot_type: str = "xg", seed: int = 0) -> Scenario:
    """A formation passes a ``width`` m wide, ``length`` m long corridor (cuboid walls to the world's edge)."""
    spacing = 1.0
    offsets, _, _ = formation_layout(shape, robots, spacing)
    depth = max(-dx for dx, _ in offsets.values())
    lead = (-length / 2 - 2.0, 0.0)
    goal = (length / 2 + 2.0 + depth, 0.0)
    params = {"width": width, "robots": robots, "length": length, "shape": shape, "robot_type": robot_type}
    base = _formation_scenario(
        "corridor", shape=shape, n=robots, spacing=spacing, leader_start=lead, goal=goal,
        robot_type=robot_type, extra_points=((0.0, 3.0), (0.0, -3.0)), seed=seed,
        description=f"{robots} robots in a {shape} through a {width} m corridor", params=params,
    )
    walls = _barrier_boxes(-length / 2, length / 2, width / 2, base.world)
    scenario = replace(base, world=replace(base.world, boxes=walls))
    check_scenario(scenario)
    return scenario


def doorway(width: float = 1.2, per_side: int = 2, robot_type: str = "xg", seed: int = 0) -> Scenario:
    """``per_side`` robots on each side of a wall at x = 0 swap sides through a ``width`` m door."""
    stand_off = 3.0
    gap = LAYOUT.group_spacing
    specs = []
    for side in (-1, 1):
        for q in range(per_side):
            y = round((q - (per_side - 1) / 2) * gap, 6)
            heading = 0.0 if side < 0 else math.pi
            specs.append(RobotSpec(id=f"r{len(specs) + 1}", type=robot_type,
                                   start=(side * stand_off, y, heading), goal=(-side * stand_off, y)))
    half_y = max((per_side - 1) * gap / 2, 1.0)
    world = _world_around([(stand_off, half_y), (-stand_off, -half_y)])
    t = LAYOUT.barrier_thickness / 2
    scenario = Scenario(
        name="doorway",
        description=f"{per_side} robots per side swap through a {width} m doorway",
        robots=tuple(specs), world=replace(world, boxes=_barrier_boxes(-t, t, width / 2, world)),
        time_limit_s=_time_limit(2 * stand_off + 2 * half_y), seed=seed,
        params={"width": width, "per_side": per_side, "robot_type": robot_type},
    )
    check_scenario(scenario)
    return scenario


def moving_obstacle(formation_size: int = 2, obstacle_speed: float = 1.0, crossing_angle_deg: float = 90.0,
                    shape: str = "line", robot_type: str = "xg", seed: int = 0) -> Scenario:
    """A formation walks +x from (-6, 0) to (6, 0) while a 0.3 m cylinder crosses the origin.

    The obstacle moves in a straight line at ``crossing_angle_deg`` from the formation's
    heading (90 = from its right to its left, 180 = head-on) and is timed to reach the
    origin when the leader does; it waits at its first waypoint until then, and stops
    5 m past the origin.
    """
    spacing = 1.0
    t_cross = 6.0 / LAYOUT.cruise_speed
    approach = min(5.0, obstacle_speed * t_cross)
    a = math.radians(crossing_angle_deg)
    d = (math.cos(a), math.sin(a))
    first = (round(-approach * d[0], 6), round(-approach * d[1], 6))
    last = (round(5.0 * d[0], 6), round(5.0 * d[1], 6))
    mover = MovingObstacle(waypoints=(first, last), speed=obstacle_speed, shape="cylinder",
                           radius=LAYOUT.obstacle_radius, start_time_s=round(t_cross - approach / obstacle_speed, 6))
    params = {"formation_size": formation_size, "obstacle_speed": obstacle_speed,
              "crossing_angle_deg": crossing_angle_deg, "shape": shape, "robot_type": robot_type}
    scenario = _formation_scenario(
        "moving-obstacle", shape=shape, n=formation_size, spacing=spacing, leader_start=(-6.0, 0.0),
        goal=(6.0, 0.0), robot_type=robot_type, moving=(mover,), extra_points=(first, last), seed=seed,
        description=f"{formation_size} robots in a {shape}; an obstacle crosses at {crossing_angle_deg}° "
                    f"and {obstacle_speed} m/s",
        params=params,
    )
    check_scenario(scenario)
    return scenario


RANDOM_GOALS_ATTEMPTS_PER_ROBOT = 2000  # rejection-sampling tries per robot before giving up


def random_goals(robots: int = 8, density: float = 10.0, obstacles: int = 0, min_spacing: float = 1.0,
                 seed: int | None = None, robot_type: str = "xg", *, scenario_seed: int = 0) -> Scenario:
    """``robots`` with random starts and random goals in a square (the learned-CBF
    literature's random-goal task), each start facing its goal.

    The square's side is 10·sqrt(robots / density) m (``density``: robots per 100 m²),
    centred on the origin; starts are at least ``min_spacing`` m apart, and so are goals,
    each at least 0.5 m inside the square. ``obstacles`` random cylinders (r 0.2–0.4 m)
    stand in it, at least ``min_spacing`` apart and 1 m clear of every start and goal.
    ``seed`` pins the layout, otherwise ``scenario_seed`` (``--seed``) draws it.
    """
    side = 10.0 * math.sqrt(robots / density)
    half = side / 2 - 0.5
    layout_seed = scenario_seed if seed is None else seed
    rng = random.Random(f"swarm-random-goals:{layout_seed}")

    def draw(what: str) -> list[tuple[float, float]]:
        points: list[tuple[float, float]] = []
        for _ in range(RANDOM_GOALS_ATTEMPTS_PER_ROBOT * robots):
            p = (round(uniform(rng, -half, half), 6), round(uniform(rng, -half, half), 6))
            if all(math.dist(p, q) >= min_spacing for q in points):
                points.append(p)
                if len(points) == robots:
                    return points
        raise ScenarioError(
            f"could not place {robots} {what} {min_spacing} m apart in a {side:.1f} m square; "
            "lower density or min_spacing", path=("density",), source="random-goals",
        )

    starts, goals = draw("starts"), draw("goals")
    specs = tuple(
        RobotSpec(id=rid, type=robot_type, start=(*start, round(math.atan2(goal[1] - start[1], goal[0] - start[0]), 6)),
                  goal=goal)
        for rid, start, goal in zip(_ids(robots), starts, goals)
    )
    longest = max(math.dist(r.start[:2], r.goal) for r in specs)
    params = {"robots": robots, "density": density, "obstacles": obstacles, "min_spacing": min_spacing,
              "seed": seed, "robot_type": robot_type}
    base = Scenario(
        name="random-goals",
        description=f"{robots} robots to random goals in a {side:.1f} m square"
                    + (f" with {obstacles} obstacles" if obstacles else ""),
        robots=specs, world=_world_around([(half, half), (-half, -half)]),
        time_limit_s=_time_limit(longest), seed=scenario_seed, params=params,
    )
    check_scenario(base)
    if not obstacles:
        return base
    field_spec = RandomField(region_min=(-half, -half), region_max=(half, half), count=obstacles,
                             shapes=("cylinder",), radius=(0.2, 0.4), min_gap_m=min_spacing, seed=layout_seed)
    scenario, _ = add_random_fields(base, [field_spec])
    return _checked(scenario)


# ------------------------------------------------------------------ registry


@dataclass(frozen=True)
class Param:
    """One family parameter: ``kind`` is int, float or str; numbers have an inclusive range.
    ``default`` comes from the builder's signature (:class:`Family` fills it in)."""

    name: str
    kind: type
    doc: str
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple[str, ...] | None = None
    optional: bool = False  # None is a valid value (the default)
    default: Any = None

    def describe_range(self) -> str:
        if self.choices:
            return "one of " + ", ".join(self.choices)
        if self.minimum is not None and self.maximum is not None:
            if self.kind is int:
                return f"[{int(self.minimum)}, {int(self.maximum)}]"
            return f"[{self.minimum:g}, {self.maximum:g}]"
        return "any"


@dataclass(frozen=True)
class Family:
    name: str
    summary: str
    build: Callable[..., Scenario]
    params: tuple[Param, ...] = field(default_factory=tuple)
    seed_param: str | None = None  # the builder's keyword taking the scenario seed

    def __post_init__(self) -> None:
        signature = inspect.signature(self.build).parameters
        filled = []
        for p in self.params:
            if p.name not in signature or signature[p.name].default is inspect.Parameter.empty:
                raise TypeError(f"family {self.name}: {p.name!r} is not a keyword with a default of its builder")
            filled.append(replace(p, default=signature[p.name].default))
        object.__setattr__(self, "params", tuple(filled))

    def param(self, name: str) -> Param:
        for p in self.params:
            if p.name == name:
                return p
        raise KeyError(name)


_TYPE = Param("robot_type", str, "robot type of every robot", choices=ROBOT_TYPES)
_SHAPE = Param("shape", str, "formation shape", choices=FORMATION_SHAPES)

FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family("circle-swap", "N robots on a circle swap to their antipodes", circle_swap, (
            Param("robots", int, "number of robots", 2, 128),
            Param("radius", float, "circle radius, m (needs 2·radius·sin(π/robots) >= 0.7; default 4, "
                  "or the least that fits)", 1.0, 24.0, optional=True),
            _TYPE,
        ), seed_param="seed"),
        Family("crossing", "groups of robots meet at a point and cross to the far side", crossing, (
            Param("groups", int, "number of groups (arms)", 2, 8),
            Param("per_group", int, "robots per group, queued 1 m apart", 1, 4),
            Param("arm_length", float, "distance of each group's front robot from the centre, m", 2.0, 10.0),
            _TYPE,
        ), seed_param="seed"),
        Family("obstacle-field", "a formation through a seeded random obstacle field", obstacle_field, (
            Param("robots", int, "robots in the formation", 1, 9),
            Param("obstacles", int, "number of cylinders", 0, 30),
            Param("seed", int, "layout seed (default: the scenario seed)", 0, 2**31 - 1, optional=True),
            _SHAPE,
            Param("spacing", float, "formation spacing, m", 0.8, 2.0),
            _TYPE,
        ), seed_param="scenario_seed"),
        Family("corridor", "a formation through a narrow corridor of cuboids", corridor, (
            Param("width", float, "corridor width, m", 1.0, 4.0),
            Param("robots", int, "robots in the formation", 1, 6),
            Param("length", float, "corridor length, m", 2.0, 12.0),
            _SHAPE,
            _TYPE,
        ), seed_param="seed"),
        Family("doorway", "two groups swap sides through one door", doorway, (
            Param("width", float, "door width, m", 0.8, 3.0),
            Param("per_side", int, "robots on each side", 1, 6),
            _TYPE,
        ), seed_param="seed"),
        Family("random-goals", "N robots from random starts to random goals in a square", random_goals, (
            Param("robots", int, "number of robots", 1, 128),
            Param("density", float, "robots per 100 m² of the square (side 10·sqrt(robots/density) m)", 1.0, 30.0),
            Param("obstacles", int, "random cylinders in the square (the most fit the largest squares)", 0, 64),
            Param("min_spacing", float, "least distance between two starts, and between two goals, m", 0.7, 2.0),
            Param("seed", int, "layout seed (default: the scenario seed)", 0, 2**31 - 1, optional=True),
            _TYPE,
        ), seed_param="scenario_seed"),
        Family("moving-obstacle", "a formation while an obstacle crosses its path", moving_obstacle, (
            Param("formation_size", int, "robots in the formation", 1, 6),
            Param("obstacle_speed", float, "obstacle speed, m/s", 0.2, 2.0),
            Param("crossing_angle_deg", float, "angle between obstacle and formation headings, deg", 30.0, 150.0),
            _SHAPE,
            _TYPE,
        ), seed_param="seed"),
    )
}


def _coerce(family: str, p: Param, raw: Any) -> Any:
    where = dict(path=(p.name,), source=family)
    if p.optional and (raw is None or (isinstance(raw, str) and raw.strip().lower() in ("", "none"))):
        return None
    if p.kind is int:
        if isinstance(raw, str):
            try:
                value = int(raw.strip(), 10)
            except ValueError:
                raise ScenarioError(f"expected an integer, got {raw!r}", **where) from None
        elif isinstance(raw, int) and not isinstance(raw, bool):
            value = raw
        else:
            raise ScenarioError(f"expected an integer, got {raw!r}", **where)
    elif p.kind is float:
        if isinstance(raw, str):
            try:
                value = float(raw.strip())
            except ValueError:
                raise ScenarioError(f"expected a number, got {raw!r}", **where) from None
        elif isinstance(raw, (int, float)) and not isinstance(raw, bool):
            value = float(raw)
        else:
            raise ScenarioError(f"expected a number, got {raw!r}", **where)
        if not math.isfinite(value):
            raise ScenarioError(f"expected a finite number, got {raw!r}", **where)
    else:
        if not isinstance(raw, str):
            raise ScenarioError(f"expected a string, got {raw!r}", **where)
        value = raw.strip()
    if p.choices is not None and value not in p.choices:
        raise ScenarioError(f"unknown value {value!r} (valid: {', '.join(p.choices)})", **where)
    if p.minimum is not None and p.maximum is not None and not (p.minimum <= value <= p.maximum):
        raise ScenarioError(f"{value:g} is out of range {p.describe_range()}", **where)
    return value


def coerce_params(name: str, params: dict[str, Any] | None) -> dict[str, Any]:
    """Validate ``params`` for family ``name`` and fill in defaults (``-`` in names reads as ``_``)."""
    family = FAMILIES[name]
    valid = [p.name for p in family.params]
    out = {p.name: p.default for p in family.params}
    for key, raw in (params or {}).items():
        norm = key.strip().replace("-", "_")
        if norm not in valid:
            raise ScenarioError(
                f"unknown parameter {key!r} (valid: {', '.join(valid)})", source=name,
            )
        out[norm] = _coerce(name, family.param(norm), raw)
    return out


def build_family(name: str, params: dict[str, Any] | None = None, seed: int | None = None) -> Scenario:
    """Build family ``name`` from ``params`` (strings from ``-p`` or typed values) and ``seed``."""
    if name not in FAMILIES:
        raise ScenarioError(f"unknown family {name!r} (families: {', '.join(FAMILIES)})")
    family = FAMILIES[name]
    values = coerce_params(name, params)
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool) or seed < 0):
        raise ScenarioError(f"seed must be a non-negative integer, got {seed!r}", source=name)
    kwargs = dict(values)
    if family.seed_param is not None:
        kwargs[family.seed_param] = 0 if seed is None else seed
    try:
        return perturbed(family.build(**kwargs), seed)
    except ScenarioError as err:
        if err.source is None:
            raise err.located(name, None) from None
        raise
