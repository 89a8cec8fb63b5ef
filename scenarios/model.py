"""Scenario model: the resolved, validated description of one run.

This module holds the dataclasses every part reads (simhost builds its world from
``Scenario.world`` and ``Scenario.robots``; agents read ``formation``/``goals`` and
``controller``). Scenario files (:mod:`scenarios.reader`) and the parameterised families
(:mod:`scenarios.families`) both produce a ``Scenario``; :func:`scenarios.load_scenario`
is the one entry from a SCENARIO argument.

Frames and units: everything is in the world frame, metres, radians (yaw measured
counter-clockwise from +x), seconds. Formation offsets are in the *formation frame*:
x forward along the leader's heading, y to the leader's left.
"""

from __future__ import annotations

import math
import re
from dataclasses import MISSING, dataclass, field, fields
from typing import Any

import numpy as np

SCENARIO_FORMAT_VERSION = 1
ROBOT_TYPES = ("xg", "xg-black", "go2")
MOVING_SHAPES = ("cylinder", "box")
FIELD_SHAPES = ("cylinder", "box")
ROBOT_ID_PATTERN = re.compile(r"^[a-z0-9_-]{1,32}$")


@dataclass(frozen=True)
class Footprint:
    """The robot's plan-view extent about the trunk centre, body frame, m, legs included:
    ``front`` ahead (+x), ``rear`` behind (-x), ``half_width`` to each side (±y)."""

    front: float
    rear: float
    half_width: float

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) and v > 0.0 for v in (self.front, self.rear, self.half_width)):
            raise ValueError(f"footprint extents must be positive and finite, got {self}")

    def corners(self) -> np.ndarray:
        """(4,2) body-frame corners, m."""
        f, r, w = self.front, self.rear, self.half_width
        return np.array(((f, w), (f, -w), (-r, -w), (-r, w)))


# Standing footprints of the robot types, every collision geom (simhost measures them from
# the MJCF; a test keeps these within 15 mm above those): the knees point backwards, so the
# rear reaches much further than the front.
ROBOT_FOOTPRINTS = {
    "xg": Footprint(front=0.23, rear=0.40, half_width=0.155),
    "xg-black": Footprint(front=0.25, rear=0.435, half_width=0.19),
    # The Go2's head (a cylinder and a sphere ahead of the trunk box) reaches furthest forward.
    "go2": Footprint(front=0.345, rear=0.39, half_width=0.2),
}


@dataclass(frozen=True)
class Box:
    """Static axis-aligned-in-yaw box. centre (x, y) m, half sizes (hx, hy) m, yaw rad, height m."""

    centre: tuple[float, float]
    half_size: tuple[float, float]
    yaw: float = 0.0
    height: float = 1.0


@dataclass(frozen=True)
class Cylinder:
    """Static vertical cylinder. centre (x, y) m, radius m, height m."""

    centre: tuple[float, float]
    radius: float
    height: float = 1.0


@dataclass(frozen=True)
class MovingObstacle:
    """Kinematic obstacle driven along waypoints at a constant speed (m/s).

    ``shape`` is "cylinder" (uses ``radius``) or "box" (uses ``half_size``). It starts at
    ``waypoints[0]`` at ``start_time_s``; with ``loop`` it returns to the first waypoint,
    otherwise it stops at the last one.
    """

    waypoints: tuple[tuple[float, float], ...]
    speed: float
    shape: str = "cylinder"
    radius: float = 0.3
    half_size: tuple[float, float] = (0.3, 0.3)
    height: float = 1.0
    loop: bool = False
    start_time_s: float = 0.0


@dataclass(frozen=True)
class World:
    """The arena. ``size`` (x, y) m centred on ``origin``; ``walls`` adds a wall around it."""

    size: tuple[float, float] = (25.0, 35.0)
    origin: tuple[float, float] = (0.0, 0.0)
    walls: bool = True
    wall_thickness: float = 0.2
    wall_height: float = 1.0
    boxes: tuple[Box, ...] = ()
    cylinders: tuple[Cylinder, ...] = ()
    moving: tuple[MovingObstacle, ...] = ()


@dataclass(frozen=True)
class RobotSpec:
    """One robot: id (a short name, [a-z0-9_-]), type, start pose (x m, y m, yaw rad), goal."""

    id: str
    type: str = "xg"
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    goal: tuple[float, float] | None = None


@dataclass(frozen=True)
class Formation:
    """Formation task (paper eq. "nominal state").

    ``leader``: the robot that tracks ``waypoints`` (the last one is the goal).
    ``offsets[id]``: Δ of that robot relative to the formation reference (the leader's
    pose) in the formation frame, m; the leader's offset is (0, 0).
    ``topology[id]``: the neighbours j with c_ij = 1 (whose published states robot i uses).
    ``hears_leader``: robots with s_i = 1 (they also get the leader's reference x_r).
    """

    leader: str
    offsets: dict[str, tuple[float, float]]
    topology: dict[str, tuple[str, ...]]
    hears_leader: tuple[str, ...]
    waypoints: tuple[tuple[float, float], ...]
    cruise_speed: float = 0.5


@dataclass(frozen=True)
class Scenario:
    """A whole run. Either ``formation`` is set, or every robot has a ``goal``."""

    name: str
    robots: tuple[RobotSpec, ...]
    world: World = field(default_factory=World)
    formation: Formation | None = None
    safety_distance_m: float = 0.6
    obstacle_clearance_m: float = 0.35
    goal_tolerance_m: float = 0.3
    time_limit_s: float = 120.0
    seed: int = 0
    controller: dict[str, Any] = field(default_factory=dict)
    version: int = SCENARIO_FORMAT_VERSION
    # A one-line human description, and the resolved family parameters (empty for files).
    description: str = ""
    params: dict[str, Any] = field(default_factory=dict)

    def robot(self, robot_id: str) -> RobotSpec:
        for spec in self.robots:
            if spec.id == robot_id:
                return spec
        raise KeyError(f"scenario {self.name!r} has no robot {robot_id!r}")

    @property
    def robot_ids(self) -> tuple[str, ...]:
        return tuple(spec.id for spec in self.robots)


def default_of(cls: type, name: str) -> Any:
    """The default of dataclass field ``name`` of ``cls``, as a file would write it (tuples
    as lists). Readers of files take their defaults from here, never restate them."""
    for f in fields(cls):
        if f.name == name:
            if f.default is not MISSING:
                value = f.default
            elif f.default_factory is not MISSING:
                value = f.default_factory()
            else:
                raise KeyError(f"{cls.__name__}.{name} has no default")
            return list(value) if isinstance(value, tuple) else value
    raise KeyError(f"{cls.__name__} has no field {name!r}")
