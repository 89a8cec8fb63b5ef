"""Scenario files (TOML, format version 1): parsing, random obstacle fields, checks.

A scenario file is parsed with :mod:`tomllib`, read strictly (unknown keys are errors,
except inside ``[controller]``, which is passed through for the agent to validate),
resolved into a :class:`deploy.scenario.Scenario` and checked semantically by
:func:`check_scenario` (the families in :mod:`deploy.families` use the same checks).

Every problem raises :class:`ScenarioError`. ``tomllib`` reports no positions for the
values it returns, so :class:`_Locator` scans the text itself and maps each key path
(``("robots", 2, "type")``) to the line where it is written; errors then read
``scenario.toml:14: robots[2].type: unknown robot type 'xg-blu' (valid: xg, xg-black)``.

Units in files: metres, seconds, **degrees** for yaw (``yaw_deg``); the resolved
``Scenario`` holds radians. Positions are in the world frame; formation offsets in the
formation frame (x forward along the leader's heading, y to its left). The full format
is documented in ``docs/scenario-format.md``.
"""

from __future__ import annotations

import difflib
import math
import random
import re
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Iterable

from deploy.scenario import (
    ROBOT_TYPES,
    SCENARIO_FORMAT_VERSION,
    Box,
    Cylinder,
    Formation,
    MovingObstacle,
    RobotSpec,
    Scenario,
    World,
)

__all__ = [
    "ScenarioError",
    "RandomField",
    "load_scenario_file",
    "parse_scenario_text",
    "check_scenario",
    "resolve_random_field",
    "formation_slots",
    "goal_positions",
    "point_clearance",
    "moving_segments",
    "keep_clear_points",
    "add_random_fields",
    "format_field",
    "MOVING_SHAPES",
    "FIELD_SHAPES",
]

MOVING_SHAPES = ("cylinder", "box")
FIELD_SHAPES = ("cylinder", "box")
ROBOT_ID_PATTERN = re.compile(r"^[a-z0-9_-]{1,32}$")

Path_ = tuple[Any, ...]  # a key path: str keys and int array indices


# --------------------------------------------------------------------------- errors


def format_field(path: Iterable[Any]) -> str:
    """``("robots", 2, "type")`` -> ``"robots[2].type"`` (indices count from 0)."""
    text = ""
    for part in path:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            text += ("." if text else "") + str(part)
    return text


class ScenarioError(ValueError):
    """A scenario that cannot be used: bad syntax, bad field, failed semantic check.

    ``source`` is the file (or family name), ``line`` the 1-based line in the file where
    known, ``path`` the key path of the offending field and ``reason`` the bare message.
    ``str(err)`` is ``source:line: field: reason``.
    """

    def __init__(
        self,
        reason: str,
        *,
        path: Path_ = (),
        source: str | None = None,
        line: int | None = None,
    ) -> None:
        self.reason = reason
        self.path = tuple(path)
        self.source = source
        self.line = line
        super().__init__(self._render())

    @property
    def field(self) -> str:
        return format_field(self.path)

    def _render(self) -> str:
        head = ":".join(str(p) for p in (self.source, self.line) if p is not None)
        body = f"{self.field}: {self.reason}" if self.path else self.reason
        return f"{head}: {body}" if head else body

    def located(self, source: str | None, line: int | None, path: Path_ | None = None) -> ScenarioError:
        """The same error with its file, line (and optionally a remapped path) filled in."""
        return ScenarioError(
            self.reason,
            path=self.path if path is None else path,
            source=source,
            line=line,
        )


# ----------------------------------------------------------------- line locator


class _Locator:
    """Maps key paths of a (syntactically valid) TOML text to the line that writes them.

    Handles tables, arrays of tables, dotted and quoted keys, inline tables and
    (multi-line) arrays, whose elements get their own paths (``waypoints[3]``).
    """

    def __init__(self, text: str) -> None:
        self.text = text
        self.lines: dict[Path_, int] = {}
        self.i = 0
        self.line = 1
        self._aot_counts: dict[Path_, int] = {}
        self._scan()

    def line_of(self, path: Path_) -> int | None:
        """The line of ``path`` or of its longest written prefix (None if none)."""
        path = tuple(path)
        while path:
            if path in self.lines:
                return self.lines[path]
            path = path[:-1]
        return None

    # -- scanning primitives (the text is valid TOML: tomllib parsed it already)
    def _peek(self, k: int = 0) -> str:
        j = self.i + k
        return self.text[j] if j < len(self.text) else ""

    def _advance(self, k: int = 1) -> None:
        for _ in range(k):
            if self._peek() == "\n":
                self.line += 1
            self.i += 1

    def _skip_ws(self, newlines: bool) -> None:
        while self.i < len(self.text):
            ch = self._peek()
            if ch in " \t\r" or (newlines and ch == "\n"):
                self._advance()
            elif ch == "#":
                while self.i < len(self.text) and self._peek() != "\n":
                    self._advance()
            else:
                return

    def _string(self) -> str:
        quote = self._peek()
        if self.text.startswith(quote * 3, self.i):
            self._advance(3)
            while not self.text.startswith(quote * 3, self.i):
                if quote == '"' and self._peek() == "\\":
                    self._advance()
                self._advance()
            self._advance(3)
            while self._peek() == quote:  # up to two quotes may end the content
                self._advance()
            return ""
        self._advance()
        out = []
        while self._peek() != quote:
            if quote == '"' and self._peek() == "\\":
                self._advance()
            out.append(self._peek())
            self._advance()
        self._advance()
        return "".join(out)

    def _key(self) -> list[str]:
        parts = []
        while True:
            self._skip_ws(newlines=False)
            if self._peek() in "\"'":
                parts.append(self._string())
            else:
                start = self.i
                while self._peek() and (self._peek().isalnum() or self._peek() in "_-"):
                    self._advance()
                parts.append(self.text[start : self.i])
            self._skip_ws(newlines=False)
            if self._peek() == ".":
                self._advance()
                continue
            return parts

    def _record(self, path: Path_, line: int) -> None:
        self.lines.setdefault(path, line)

    def _value(self, path: Path_) -> None:
        ch = self._peek()
        if ch in "\"'":
            self._string()
        elif ch == "[":
            self._advance()
            index = 0
            while True:
                self._skip_ws(newlines=True)
                if self._peek() == "]":
                    self._advance()
                    return
                self._record(path + (index,), self.line)
                self._value(path + (index,))
                self._skip_ws(newlines=True)
                if self._peek() == ",":
                    self._advance()
                    index += 1
        elif ch == "{":
            self._advance()
            while True:
                self._skip_ws(newlines=True)
                if self._peek() == "}":
                    self._advance()
                    return
                line = self.line
                sub = path + tuple(self._key())
                self._record(sub, line)
                self._advance()  # '='
                self._skip_ws(newlines=False)
                self._value(sub)
                self._skip_ws(newlines=True)
                if self._peek() == ",":
                    self._advance()
        else:
            while self._peek() and self._peek() not in ",]}\n#":
                self._advance()

    def _header(self, names: list[str], array: bool, line: int) -> Path_:
        path: Path_ = ()
        for k, name in enumerate(names):
            path = path + (name,)
            last = k == len(names) - 1
            if last and array:
                count = self._aot_counts.get(path, 0) + 1
                self._aot_counts[path] = count
                self._record(path, line)
                path = path + (count - 1,)
            elif path in self._aot_counts:
                path = path + (self._aot_counts[path] - 1,)
        self._record(path, line)
        return path

    def _scan(self) -> None:
        table: Path_ = ()
        while True:
            self._skip_ws(newlines=True)
            if self.i >= len(self.text):
                return
            line = self.line
            if self._peek() == "[":
                array = self._peek(1) == "["
                self._advance(2 if array else 1)
                names = self._key()
                self._advance(2 if array else 1)
                table = self._header(names, array, line)
            else:
                path = table + tuple(self._key())
                self._record(path, line)
                self._advance()  # '='
                self._skip_ws(newlines=False)
                self._value(path)


# --------------------------------------------------------------- strict reading


_REQUIRED = object()


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


class _Table:
    """Strict reader over one parsed TOML table at ``path``; raises ScenarioError."""

    def __init__(self, data: Any, path: Path_) -> None:
        if not isinstance(data, dict):
            raise ScenarioError(f"expected a table, got {_describe(data)}", path=path)
        self.data = data
        self.path = path
        self.seen: set[str] = set()

    def _raw(self, key: str, default: Any) -> Any:
        self.seen.add(key)
        if key in self.data:
            return self.data[key]
        if default is _REQUIRED:
            raise ScenarioError(f"missing required key {key!r}", path=self.path + (key,))
        return default

    def _fail(self, key: str, what: str, value: Any) -> ScenarioError:
        return ScenarioError(f"expected {what}, got {_describe(value)}", path=self.path + (key,))

    def has(self, key: str) -> bool:
        return key in self.data

    def number(self, key: str, default: Any = _REQUIRED, *, minimum: float | None = None,
               positive: bool = False) -> float:
        value = self._raw(key, default)
        if not _is_number(value) or not math.isfinite(value):
            raise self._fail(key, "a number", value)
        if positive and value <= 0:
            raise ScenarioError(f"must be > 0, got {value}", path=self.path + (key,))
        if minimum is not None and value < minimum:
            raise ScenarioError(f"must be >= {minimum}, got {value}", path=self.path + (key,))
        return float(value)

    def integer(self, key: str, default: Any = _REQUIRED, *, minimum: int | None = None) -> int | None:
        value = self._raw(key, default)
        if value is None and default is None:
            return None
        if not isinstance(value, int) or isinstance(value, bool):
            raise self._fail(key, "an integer", value)
        if minimum is not None and value < minimum:
            raise ScenarioError(f"must be >= {minimum}, got {value}", path=self.path + (key,))
        return value

    def string(self, key: str, default: Any = _REQUIRED, *, choices: tuple[str, ...] | None = None,
               what: str = "value") -> str:
        value = self._raw(key, default)
        if not isinstance(value, str):
            raise self._fail(key, "a string", value)
        if choices is not None and value not in choices:
            raise ScenarioError(
                f"unknown {what} {value!r} (valid: {', '.join(choices)})", path=self.path + (key,)
            )
        return value

    def boolean(self, key: str, default: Any = _REQUIRED) -> bool:
        value = self._raw(key, default)
        if not isinstance(value, bool):
            raise self._fail(key, "true or false", value)
        return value

    def point(self, key: str, default: Any = _REQUIRED) -> tuple[float, float]:
        return _point(self._raw(key, default), self.path + (key,))

    def points(self, key: str, default: Any = _REQUIRED, *, min_count: int = 1) -> tuple[tuple[float, float], ...]:
        value = self._raw(key, default)
        path = self.path + (key,)
        if not isinstance(value, list):
            raise ScenarioError(f"expected a list of [x, y] points, got {_describe(value)}", path=path)
        if len(value) < min_count:
            raise ScenarioError(f"needs at least {min_count} point(s), got {len(value)}", path=path)
        return tuple(_point(item, path + (k,)) for k, item in enumerate(value))

    def strings(self, key: str, default: Any = _REQUIRED) -> tuple[str, ...]:
        value = self._raw(key, default)
        path = self.path + (key,)
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ScenarioError(f"expected a list of strings, got {_describe(value)}", path=path)
        return tuple(value)

    def range_(self, key: str, default: Any) -> tuple[float, float]:
        value = self._raw(key, default)
        path = self.path + (key,)
        lo, hi = _point(value, path, what="[min, max]")
        if not 0 < lo <= hi:
            raise ScenarioError(f"needs 0 < min <= max, got [{lo}, {hi}]", path=path)
        return lo, hi

    def table(self, key: str, default: Any = _REQUIRED) -> _Table:
        return _Table(self._raw(key, default), self.path + (key,))

    def tables(self, key: str) -> list[_Table]:
        value = self._raw(key, [])
        path = self.path + (key,)
        if not isinstance(value, list):
            raise ScenarioError(
                f"expected an array of tables ([[{format_field(path)}]]), got {_describe(value)}", path=path
            )
        return [_Table(item, path + (k,)) for k, item in enumerate(value)]

    def finish(self) -> None:
        """Reject keys this table does not define, suggesting the closest valid one."""
        valid = sorted(self.seen)
        for key in self.data:
            if key not in self.seen:
                close = difflib.get_close_matches(key, valid, n=1)
                hint = f"did you mean {close[0]!r}? " if close else ""
                raise ScenarioError(
                    f"unknown key {key!r} ({hint}valid: {', '.join(valid)})", path=self.path + (key,)
                )


def _point(value: Any, path: Path_, what: str = "[x, y]") -> tuple[float, float]:
    if (
        not isinstance(value, list)
        or len(value) != 2
        or not all(_is_number(v) and math.isfinite(v) for v in value)
    ):
        raise ScenarioError(f"expected {what} (two numbers), got {_describe(value)}", path=path)
    return float(value[0]), float(value[1])


# -------------------------------------------------------------- random fields


@dataclass(frozen=True)
class RandomField:
    """A seeded random obstacle field, resolved into boxes/cylinders at load time.

    ``region_min``/``region_max``: the axis-aligned region (world frame, m) that wholly
    contains every obstacle. ``count`` obstacles; each picks a shape from ``shapes``
    uniformly; cylinders draw a radius in ``radius`` (m), boxes two edge lengths in
    ``box_size`` (m) and a yaw in [0, pi/2). Obstacles keep ``min_gap_m`` between their
    bounding circles (and from the swept paths of moving obstacles), and
    ``clear_radius_m`` between their surface and every robot start,
    goal, formation waypoint and formation goal slot. ``seed`` pins the layout; None means
    the scenario's seed decides it.
    """

    region_min: tuple[float, float]
    region_max: tuple[float, float]
    count: int
    shapes: tuple[str, ...] = ("cylinder",)
    radius: tuple[float, float] = (0.2, 0.4)
    box_size: tuple[float, float] = (0.4, 0.8)
    height: float = 1.0
    min_gap_m: float = 1.0
    clear_radius_m: float = 1.0
    seed: int | None = None


# Placement tries per requested obstacle, and in all, before giving up (bounds the loop).
FIELD_ATTEMPTS_PER_OBSTACLE = 400
FIELD_MAX_ATTEMPTS = 40_000
FIELD_MAX_COUNT = 500


def _uniform(rng: random.Random, lo: float, hi: float) -> float:
    # Only Random.random() is guaranteed reproducible across Python versions.
    return lo + (hi - lo) * rng.random()


def _bounding_radius(obstacle: Box | Cylinder) -> float:
    if isinstance(obstacle, Cylinder):
        return obstacle.radius
    return math.hypot(*obstacle.half_size)


def resolve_random_field(
    spec: RandomField,
    *,
    seed: int,
    index: int,
    keep_clear: Iterable[tuple[float, float]],
    existing: Iterable[Box | Cylinder] = (),
    moving: Iterable[MovingObstacle] = (),
    path: Path_ = ("world", "random_fields", 0),
) -> tuple[tuple[Box, ...], tuple[Cylinder, ...]]:
    """Place ``spec.count`` obstacles deterministically from (``spec.seed`` or ``seed``, ``index``).

    Rejection sampling with Python's ``random.Random`` seeded from a string, so the same
    seed gives the same field on every platform and Python version. Raises ScenarioError
    when the obstacles do not fit.
    """
    field_seed = seed if spec.seed is None else spec.seed
    rng = random.Random(f"swarm-random-field:{field_seed}:{index}")
    clear = [tuple(p) for p in keep_clear]
    # Swept paths of moving obstacles: (segment start, end, obstacle bounding radius).
    swept = [(a, b, _moving_radius(m)) for m in moving for a, b in moving_segments(m)]
    placed: list[Box | Cylinder] = list(existing)
    n_existing = len(placed)
    (x0, y0), (x1, y1) = spec.region_min, spec.region_max
    attempts = min(FIELD_ATTEMPTS_PER_OBSTACLE * max(spec.count, 1), FIELD_MAX_ATTEMPTS)
    for _ in range(attempts):
        if len(placed) - n_existing >= spec.count:
            break
        shape = spec.shapes[int(rng.random() * len(spec.shapes)) % len(spec.shapes)]
        if shape == "cylinder":
            radius = _uniform(rng, *spec.radius)
            bound = radius
        else:
            half = (_uniform(rng, *spec.box_size) / 2, _uniform(rng, *spec.box_size) / 2)
            yaw = _uniform(rng, 0.0, math.pi / 2)
            bound = math.hypot(*half)
        if x1 - x0 < 2 * bound or y1 - y0 < 2 * bound:
            continue
        centre = (_uniform(rng, x0 + bound, x1 - bound), _uniform(rng, y0 + bound, y1 - bound))
        if shape == "cylinder":
            candidate: Box | Cylinder = Cylinder(centre=centre, radius=radius, height=spec.height)
        else:
            candidate = Box(centre=centre, half_size=half, yaw=yaw, height=spec.height)
        if any(_clearance_to(p, candidate) < spec.clear_radius_m for p in clear):
            continue
        if any(
            math.dist(centre, other.centre) - bound - _bounding_radius(other) < spec.min_gap_m
            for other in placed
        ):
            continue
        if any(_segment_distance(centre, a, b) - bound - r < spec.min_gap_m for a, b, r in swept):
            continue
        placed.append(candidate)
    new = placed[n_existing:]
    if len(new) < spec.count:
        raise ScenarioError(
            f"placed only {len(new)} of {spec.count} obstacles in {attempts} attempts; "
            "lower count or min_gap_m/clear_radius_m, or enlarge the region",
            path=path,
        )
    boxes = tuple(o for o in new if isinstance(o, Box))
    cylinders = tuple(o for o in new if isinstance(o, Cylinder))
    return boxes, cylinders


# ------------------------------------------------------------------- geometry


def _clearance_to(point: tuple[float, float], obstacle: Box | Cylinder) -> float:
    """Signed distance (m) from a world point to the obstacle's surface; < 0 inside."""
    dx, dy = point[0] - obstacle.centre[0], point[1] - obstacle.centre[1]
    if isinstance(obstacle, Cylinder):
        return math.hypot(dx, dy) - obstacle.radius
    c, s = math.cos(obstacle.yaw), math.sin(obstacle.yaw)
    lx, ly = c * dx + s * dy, -s * dx + c * dy  # into the box frame
    qx, qy = abs(lx) - obstacle.half_size[0], abs(ly) - obstacle.half_size[1]
    return math.hypot(max(qx, 0.0), max(qy, 0.0)) + min(max(qx, qy), 0.0)


def _segment_distance(p: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
    """Distance (m) from point ``p`` to the segment a-b."""
    ax, ay = b[0] - a[0], b[1] - a[1]
    length2 = ax * ax + ay * ay
    t = 0.0 if length2 == 0 else max(0.0, min(1.0, ((p[0] - a[0]) * ax + (p[1] - a[1]) * ay) / length2))
    return math.hypot(p[0] - a[0] - t * ax, p[1] - a[1] - t * ay)


# Step (m) and most samples per segment when measuring a path's clearance to an obstacle.
PATH_SAMPLE_STEP_M = 0.05
PATH_MAX_SAMPLES = 2000


def _segment_clearance(a: tuple[float, float], b: tuple[float, float], obstacle: Box | Cylinder) -> float:
    """Smallest surface distance (m) from points along a-b to ``obstacle`` (sampled)."""
    if _segment_distance(obstacle.centre, a, b) > _bounding_radius(obstacle) + 10.0:
        return math.inf  # far away: skip the sampling
    n = min(max(1, math.ceil(math.dist(a, b) / PATH_SAMPLE_STEP_M)), PATH_MAX_SAMPLES)
    return min(
        _clearance_to((a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n), obstacle)
        for k in range(n + 1)
    )


def moving_segments(obstacle: MovingObstacle) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """The straight pieces of a moving obstacle's path (closed when it loops)."""
    points = list(obstacle.waypoints)
    if obstacle.loop and len(points) > 2:
        points.append(points[0])
    return list(zip(points, points[1:]))


def _moving_radius(obstacle: MovingObstacle) -> float:
    return obstacle.radius if obstacle.shape == "cylinder" else math.hypot(*obstacle.half_size)


def _moving_footprint(obstacle: MovingObstacle, position: tuple[float, float]) -> Box | Cylinder:
    if obstacle.shape == "box":
        return Box(centre=position, half_size=obstacle.half_size, height=obstacle.height)
    return Cylinder(centre=position, radius=obstacle.radius, height=obstacle.height)


def _static_obstacles(world: World) -> list[tuple[Path_, Box | Cylinder]]:
    items: list[tuple[Path_, Box | Cylinder]] = []
    items += [(("world", "boxes", k), b) for k, b in enumerate(world.boxes)]
    items += [(("world", "cylinders", k), c) for k, c in enumerate(world.cylinders)]
    return items


def point_clearance(point: tuple[float, float], world: World) -> tuple[float, Path_ | None]:
    """Smallest centre-to-surface distance (m) from ``point`` to a static obstacle, and which."""
    best, which = math.inf, None
    for path, obstacle in _static_obstacles(world):
        d = _clearance_to(point, obstacle)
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
    leader's start yaw if that path has no length). Same rule as ``deploy.scoring``.
    """
    formation = scenario.formation
    if formation is None:
        return {r.id: r.goal for r in scenario.robots if r.goal is not None}
    leader = scenario.robot(formation.leader)
    heading = _final_heading(leader.start, formation.waypoints)
    return formation_slots(formation, formation.waypoints[-1], heading)


# --------------------------------------------------------------- semantic checks


def _world_margin(scenario: Scenario) -> float:
    world = scenario.world
    return scenario.obstacle_clearance_m + (world.wall_thickness if world.walls else 0.0)


def _inside(point: tuple[float, float], world: World, margin: float) -> bool:
    return all(
        abs(point[k] - world.origin[k]) <= world.size[k] / 2 - margin for k in range(2)
    )


def _check_positive(value: float, path: Path_) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ScenarioError(f"must be > 0, got {value}", path=path)


def _check_world(world: World) -> None:
    for k, name in enumerate("xy"):
        _check_positive(world.size[k], ("world", "size"))
    if world.walls:
        _check_positive(world.wall_thickness, ("world", "wall_thickness"))
    for path, obstacle in _static_obstacles(world):
        sizes = obstacle.half_size if isinstance(obstacle, Box) else (obstacle.radius,)
        for v in (*sizes, obstacle.height):
            _check_positive(v, path)
        if not _inside(obstacle.centre, world, 0.0):
            raise ScenarioError(f"centre {obstacle.centre} is outside the world", path=path)
    for k, moving in enumerate(world.moving):
        path = ("world", "moving", k)
        if moving.shape not in MOVING_SHAPES:
            raise ScenarioError(
                f"unknown shape {moving.shape!r} (valid: {', '.join(MOVING_SHAPES)})", path=path + ("shape",)
            )
        if len(moving.waypoints) < 2:
            raise ScenarioError("needs at least 2 waypoints", path=path + ("waypoints",))
        for j, (a, b) in enumerate(zip(moving.waypoints, moving.waypoints[1:])):
            if math.dist(a, b) < 1e-6:
                raise ScenarioError("repeats the previous waypoint", path=path + ("waypoints", j + 1))
        for j, p in enumerate(moving.waypoints):
            if not _inside(p, world, 0.0):
                raise ScenarioError(f"waypoint {p} is outside the world", path=path + ("waypoints", j))
        _check_positive(moving.speed, path + ("speed",))
        size = moving.half_size if moving.shape == "box" else (moving.radius,)
        for v in (*size, moving.height):
            _check_positive(v, path)
        if not (math.isfinite(moving.start_time_s) and moving.start_time_s >= 0):
            raise ScenarioError("must be >= 0", path=path + ("start_time_s",))
        reach = _moving_radius(moving)
        for other_path, obstacle in _static_obstacles(world):
            for a, b in moving_segments(moving):
                if _segment_clearance(a, b, obstacle) < reach:
                    raise ScenarioError(
                        f"its path {a} -> {b} runs through obstacle {format_field(other_path)}",
                        path=path + ("waypoints",),
                    )


def _check_spacing(points: dict[int, tuple[float, float]], minimum: float, what: str, key: str) -> None:
    items = sorted(points.items())
    for a in range(len(items)):
        for b in range(a + 1, len(items)):
            (ia, pa), (ib, pb) = items[a], items[b]
            d = math.dist(pa, pb)
            if d < minimum:
                raise ScenarioError(
                    f"{what} {d:.2f} m from robots[{ia}]'s, closer than safety_distance_m = {minimum}",
                    path=("robots", ib, key),
                )


def _check_point_free(
    scenario: Scenario, point: tuple[float, float], path: Path_, what: str, *, moving_at: str | None
) -> None:
    world = scenario.world
    if not _inside(point, world, _world_margin(scenario)):
        raise ScenarioError(
            f"{what} {point} is outside the world or closer than obstacle_clearance_m"
            f" (+ wall thickness) to its edge",
            path=path,
        )
    clearance, which = point_clearance(point, world)
    limit = scenario.obstacle_clearance_m
    if clearance < limit:
        where = "inside" if clearance < 0 else f"{clearance:.2f} m from"
        raise ScenarioError(
            f"{what} {point} is {where} obstacle {format_field(which)}"
            f" (needs obstacle_clearance_m = {limit})",
            path=path,
        )
    if moving_at is None:
        return
    for k, moving in enumerate(world.moving):
        spot = moving.waypoints[0] if moving_at == "start" or moving.loop else moving.waypoints[-1]
        d = _clearance_to(point, _moving_footprint(moving, spot))
        if d < limit:
            raise ScenarioError(
                f"{what} {point} is {d:.2f} m from moving obstacle world.moving[{k}]"
                f" at its {'first' if moving_at == 'start' else 'last'} waypoint"
                f" (needs obstacle_clearance_m = {limit})",
                path=path,
            )


def _check_formation(scenario: Scenario, index: dict[str, int]) -> None:
    formation = scenario.formation
    assert formation is not None
    base: Path_ = ("formation",)
    if formation.leader not in index:
        raise ScenarioError(
            f"unknown robot {formation.leader!r} (robots: {', '.join(index)})", path=base + ("leader",)
        )
    for rid in formation.offsets:
        if rid not in index:
            raise ScenarioError(f"unknown robot {rid!r} (robots: {', '.join(index)})", path=base + ("offsets", rid))
    for rid in index:
        if rid not in formation.offsets:
            raise ScenarioError(f"robot {rid!r} has no offset", path=base + ("offsets",))
    if math.hypot(*formation.offsets[formation.leader]) > 1e-9:
        raise ScenarioError("the leader's offset must be [0, 0]", path=base + ("offsets", formation.leader))
    for rid, neighbours in formation.topology.items():
        if rid not in index:
            raise ScenarioError(f"unknown robot {rid!r} (robots: {', '.join(index)})", path=base + ("topology", rid))
        for j, other in enumerate(neighbours):
            where = base + ("topology", rid, j)
            if other not in index:
                raise ScenarioError(f"unknown robot {other!r} (robots: {', '.join(index)})", path=where)
            if other == rid:
                raise ScenarioError(f"robot {rid!r} lists itself as a neighbour", path=where)
            if other in neighbours[:j]:
                raise ScenarioError(f"neighbour {other!r} listed twice", path=where)
    for j, rid in enumerate(formation.hears_leader):
        where = base + ("hears_leader", j)
        if rid not in index:
            raise ScenarioError(f"unknown robot {rid!r} (robots: {', '.join(index)})", path=where)
        if rid == formation.leader:
            raise ScenarioError("the leader cannot hear itself", path=where)
        if rid in formation.hears_leader[:j]:
            raise ScenarioError(f"robot {rid!r} listed twice", path=where)
    # Information flows leader -> hears_leader and j -> i for j in topology[i]; every
    # follower needs a path from the leader, or its nominal state never sees the goal.
    reached = {formation.leader}
    frontier = [formation.leader]
    while frontier:
        src = frontier.pop()
        for rid in index:
            if rid in reached:
                continue
            hears = (src == formation.leader and rid in formation.hears_leader) or src in formation.topology.get(rid, ())
            if hears:
                reached.add(rid)
                frontier.append(rid)
    cut_off = [rid for rid in index if rid not in reached]
    if cut_off:
        raise ScenarioError(
            f"robot(s) {', '.join(cut_off)} get no information from the leader "
            "(add them to hears_leader or give them a neighbour that does)",
            path=base + ("topology",),
        )
    if not formation.waypoints:
        raise ScenarioError("needs at least one waypoint", path=base + ("waypoints",))
    margin = _world_margin(scenario)
    for j, p in enumerate(formation.waypoints):
        if not _inside(p, scenario.world, margin):
            raise ScenarioError(f"waypoint {p} is outside the world", path=base + ("waypoints", j))
    _check_positive(formation.cruise_speed, base + ("cruise_speed",))
    offsets = {index[rid]: off for rid, off in formation.offsets.items()}
    for (ia, pa) in offsets.items():
        for (ib, pb) in offsets.items():
            if ia < ib and math.dist(pa, pb) < scenario.safety_distance_m:
                rid = scenario.robots[ib].id
                raise ScenarioError(
                    f"slots of {scenario.robots[ia].id!r} and {rid!r} are {math.dist(pa, pb):.2f} m apart,"
                    f" closer than safety_distance_m = {scenario.safety_distance_m}",
                    path=base + ("offsets", rid),
                )
    for rid, slot in goal_positions(scenario).items():
        _check_point_free(
            scenario, slot, base + ("offsets", rid), f"goal slot of {rid!r}", moving_at="end"
        )


def check_scenario(scenario: Scenario) -> None:
    """Semantic checks every scenario must pass; raises ScenarioError naming the field.

    Checked: format version; positive sizes, distances and limits; obstacles and moving
    waypoints inside the world; robot ids unique and well formed, known types; starts
    (and goals) inside the world, clear of obstacles by ``obstacle_clearance_m`` and
    ``safety_distance_m`` apart; exactly one of formation / per-robot goals; a formation's
    leader, offsets, topology and hears_leader name known robots, every follower gets
    information from the leader, and its slots are safe and reachable at the goal.
    """
    if scenario.version != SCENARIO_FORMAT_VERSION:
        raise ScenarioError(
            f"unsupported format version {scenario.version} (this build reads {SCENARIO_FORMAT_VERSION})",
            path=("version",),
        )
    for key in ("safety_distance_m", "goal_tolerance_m", "time_limit_s"):
        _check_positive(getattr(scenario, key), (key,))
    if not (math.isfinite(scenario.obstacle_clearance_m) and scenario.obstacle_clearance_m >= 0):
        raise ScenarioError("must be >= 0", path=("obstacle_clearance_m",))
    if not isinstance(scenario.controller, dict) or not all(isinstance(k, str) for k in scenario.controller):
        raise ScenarioError("expected a table with string keys", path=("controller",))
    _check_world(scenario.world)
    if not scenario.robots:
        raise ScenarioError("needs at least one robot ([[robots]])", path=("robots",))
    index: dict[str, int] = {}
    for k, robot in enumerate(scenario.robots):
        path = ("robots", k)
        if not ROBOT_ID_PATTERN.match(robot.id):
            raise ScenarioError(
                f"bad robot id {robot.id!r} (use 1-32 of a-z, 0-9, _ and -)", path=path + ("id",)
            )
        if robot.id in index:
            raise ScenarioError(
                f"duplicate robot id {robot.id!r} (also robots[{index[robot.id]}])", path=path + ("id",)
            )
        index[robot.id] = k
        if robot.type not in ROBOT_TYPES:
            raise ScenarioError(
                f"unknown robot type {robot.type!r} (valid: {', '.join(ROBOT_TYPES)})", path=path + ("type",)
            )
        if not all(math.isfinite(v) for v in robot.start):
            raise ScenarioError("must be finite", path=path + ("start",))
        _check_point_free(scenario, robot.start[:2], path + ("start",), "start", moving_at="start")
    _check_spacing({k: r.start[:2] for k, r in enumerate(scenario.robots)},
                   scenario.safety_distance_m, "start is", "start")
    with_goal = [k for k, r in enumerate(scenario.robots) if r.goal is not None]
    if scenario.formation is not None:
        if with_goal:
            raise ScenarioError(
                "per-robot goals cannot be combined with a formation (its goal is the last waypoint)",
                path=("robots", with_goal[0], "goal"),
            )
        _check_formation(scenario, index)
        return
    if not with_goal:
        raise ScenarioError("the scenario has neither a [formation] nor per-robot goals", path=("robots",))
    for k, robot in enumerate(scenario.robots):
        if robot.goal is None:
            raise ScenarioError(
                "missing (without a [formation], every robot needs a goal)", path=("robots", k, "goal")
            )
        _check_point_free(scenario, robot.goal, ("robots", k, "goal"), "goal", moving_at="end")
    _check_spacing({k: r.goal for k, r in enumerate(scenario.robots)},
                   scenario.safety_distance_m, "goal is", "goal")


# ------------------------------------------------------------------- the reader


def _read_world(t: _Table) -> tuple[World, list[RandomField]]:
    size = t.point("size", [25.0, 35.0])
    origin = t.point("origin", [0.0, 0.0])
    walls = t.boolean("walls", True)
    wall_thickness = t.number("wall_thickness", 0.2, positive=True)
    wall_height = t.number("wall_height", 1.0, positive=True)
    boxes = []
    for b in t.tables("boxes"):
        sx, sy = b.point("size")
        boxes.append(Box(
            centre=b.point("centre"),
            half_size=(sx / 2, sy / 2),
            yaw=math.radians(b.number("yaw_deg", 0.0)),
            height=b.number("height", 1.0, positive=True),
        ))
        b.finish()
    cylinders = []
    for c in t.tables("cylinders"):
        cylinders.append(Cylinder(
            centre=c.point("centre"),
            radius=c.number("radius", positive=True),
            height=c.number("height", 1.0, positive=True),
        ))
        c.finish()
    moving = []
    for m in t.tables("moving"):
        shape = m.string("shape", "cylinder", choices=MOVING_SHAPES, what="shape")
        sx, sy = m.point("size", [0.6, 0.6])
        if shape == "cylinder" and m.has("size"):
            raise ScenarioError("a cylinder takes 'radius', not 'size'", path=m.path + ("size",))
        if shape == "box" and m.has("radius"):
            raise ScenarioError("a box takes 'size', not 'radius'", path=m.path + ("radius",))
        moving.append(MovingObstacle(
            waypoints=m.points("waypoints", min_count=2),
            speed=m.number("speed", positive=True),
            shape=shape,
            radius=m.number("radius", 0.3, positive=True),
            half_size=(sx / 2, sy / 2),
            height=m.number("height", 1.0, positive=True),
            loop=m.boolean("loop", False),
            start_time_s=m.number("start_time_s", 0.0, minimum=0.0),
        ))
        m.finish()
    fields = []
    for f in t.tables("random_fields"):
        lo, hi = f.point("region_min"), f.point("region_max")
        if not (lo[0] < hi[0] and lo[1] < hi[1]):
            raise ScenarioError("region_max must exceed region_min in x and y", path=f.path + ("region_max",))
        shapes = f.strings("shapes", ["cylinder"])
        for j, shape in enumerate(shapes):
            if shape not in FIELD_SHAPES:
                raise ScenarioError(
                    f"unknown shape {shape!r} (valid: {', '.join(FIELD_SHAPES)})", path=f.path + ("shapes", j)
                )
        if not shapes:
            raise ScenarioError("needs at least one shape", path=f.path + ("shapes",))
        fields.append(RandomField(
            region_min=lo,
            region_max=hi,
            count=_count(f),
            shapes=shapes,
            radius=f.range_("radius", [0.2, 0.4]),
            box_size=f.range_("box_size", [0.4, 0.8]),
            height=f.number("height", 1.0, positive=True),
            min_gap_m=f.number("min_gap_m", 1.0, minimum=0.0),
            clear_radius_m=f.number("clear_radius_m", 1.0, minimum=0.0),
            seed=f.integer("seed", None, minimum=0),
        ))
        f.finish()
    t.finish()
    world = World(
        size=size, origin=origin, walls=walls, wall_thickness=wall_thickness,
        wall_height=wall_height, boxes=tuple(boxes), cylinders=tuple(cylinders), moving=tuple(moving),
    )
    return world, fields


def _count(f: _Table) -> int:
    count = f.integer("count", minimum=0)
    if count > FIELD_MAX_COUNT:
        raise ScenarioError(f"at most {FIELD_MAX_COUNT} obstacles per field, got {count}", path=f.path + ("count",))
    return count


def _read_robot(t: _Table) -> RobotSpec:
    rid = t.string("id")
    rtype = t.string("type", "xg", choices=ROBOT_TYPES, what="robot type")
    x, y = t.point("start")
    yaw = math.radians(t.number("yaw_deg", 0.0))
    goal = t.point("goal") if t.has("goal") else None
    t.seen.add("goal")
    t.finish()
    return RobotSpec(id=rid, type=rtype, start=(x, y, yaw), goal=goal)


def _read_formation(t: _Table, robot_ids: list[str]) -> Formation:
    leader = t.string("leader")
    offsets_t = t.table("offsets")
    offsets = {rid: offsets_t.point(rid) for rid in offsets_t.data}
    topology_t = t.table("topology", {})
    topology = {rid: topology_t.strings(rid) for rid in topology_t.data}
    formation = Formation(
        leader=leader,
        offsets=offsets,
        topology=topology,
        hears_leader=t.strings("hears_leader"),
        waypoints=t.points("waypoints"),
        cruise_speed=t.number("cruise_speed", 0.5, positive=True),
    )
    t.finish()
    return _complete_formation(formation, robot_ids)


def _complete_formation(formation: Formation, robot_ids: list[str]) -> Formation:
    """Give every robot a topology entry and the leader its (0, 0) offset, in robot order."""
    offsets = dict(formation.offsets)
    offsets.setdefault(formation.leader, (0.0, 0.0))
    order = {rid: k for k, rid in enumerate(robot_ids)}
    offsets = dict(sorted(offsets.items(), key=lambda kv: order.get(kv[0], len(order))))
    topology = {rid: tuple(formation.topology.get(rid, ())) for rid in robot_ids}
    topology.update({rid: tuple(v) for rid, v in formation.topology.items() if rid not in topology})
    return replace(formation, offsets=offsets, topology=topology)


def keep_clear_points(scenario: Scenario) -> list[tuple[float, float]]:
    """Points a random field must leave free: starts, goals, formation waypoints and goal slots."""
    points = [r.start[:2] for r in scenario.robots]
    points += [r.goal for r in scenario.robots if r.goal is not None]
    if scenario.formation is not None:
        points += list(scenario.formation.waypoints)
        if scenario.formation.leader in scenario.robot_ids:
            points += list(goal_positions(scenario).values())
    return points


def add_random_fields(
    scenario: Scenario, fields: list[RandomField]
) -> tuple[Scenario, dict[Path_, Path_]]:
    """Resolve ``fields`` into the scenario's world (after its fixed obstacles).

    Returns the new scenario and a map from each generated obstacle's scenario path
    (``("world", "boxes", 7)``) to the field that made it (``("world", "random_fields", 0)``).
    """
    world = scenario.world
    keep_clear = keep_clear_points(scenario)
    boxes, cylinders = list(world.boxes), list(world.cylinders)
    origin: dict[Path_, Path_] = {}
    for k, spec in enumerate(fields):
        clear = replace(spec, clear_radius_m=max(spec.clear_radius_m, scenario.obstacle_clearance_m))
        new_boxes, new_cyls = resolve_random_field(
            clear, seed=scenario.seed, index=k, keep_clear=keep_clear,
            existing=boxes + cylinders, moving=world.moving, path=("world", "random_fields", k),
        )
        for b in new_boxes:
            origin[("world", "boxes", len(boxes))] = ("world", "random_fields", k)
            boxes.append(b)
        for c in new_cyls:
            origin[("world", "cylinders", len(cylinders))] = ("world", "random_fields", k)
            cylinders.append(c)
    world = replace(world, boxes=tuple(boxes), cylinders=tuple(cylinders))
    return replace(scenario, world=world), origin


def _scenario_from_data(data: dict[str, Any], default_name: str, seed: int | None) -> tuple[Scenario, list[RandomField]]:
    top = _Table(data, ())
    version = top._raw("version", _REQUIRED)
    if not isinstance(version, int) or isinstance(version, bool):
        raise ScenarioError(f"expected an integer, got {_describe(version)}", path=("version",))
    if version != SCENARIO_FORMAT_VERSION:
        raise ScenarioError(
            f"unsupported format version {version} (this build reads {SCENARIO_FORMAT_VERSION})",
            path=("version",),
        )
    name = top.string("name", default_name)
    description = top.string("description", "")
    file_seed = top.integer("seed", 0, minimum=0)
    world, fields = _read_world(top.table("world", {}))
    robots = [_read_robot(t) for t in top.tables("robots")]
    formation = None
    if top.has("formation"):
        formation = _read_formation(top.table("formation"), [r.id for r in robots])
    top.seen.add("formation")
    controller = top.table("controller", {}).data
    scenario = Scenario(
        name=name,
        description=description,
        robots=tuple(robots),
        world=world,
        formation=formation,
        safety_distance_m=top.number("safety_distance_m", 0.6, positive=True),
        obstacle_clearance_m=top.number("obstacle_clearance_m", 0.35, minimum=0.0),
        goal_tolerance_m=top.number("goal_tolerance_m", 0.3, positive=True),
        time_limit_s=top.number("time_limit_s", 120.0, positive=True),
        seed=file_seed if seed is None else seed,
        controller=dict(controller),
    )
    top.finish()
    return scenario, fields


def parse_scenario_text(text: str, source: str = "scenario.toml", *, seed: int | None = None) -> Scenario:
    """Parse and check scenario TOML ``text``; ``source`` names it in errors.

    ``seed`` overrides the file's ``seed`` (and so every random field without its own).
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        match = re.search(r"\(at line (\d+), column \d+\)", str(err))
        line = int(match.group(1)) if match else None
        reason = re.sub(r"\s*\(at line \d+, column \d+\)", "", str(err)) or "invalid TOML"
        raise ScenarioError(f"TOML syntax error: {reason}", source=source, line=line) from None
    locator = _Locator(text)
    default_name = Path(source).stem
    origin: dict[Path_, Path_] = {}
    try:
        scenario, fields = _scenario_from_data(data, default_name, seed)
        check_scenario(scenario)  # structure first, so fields get sane clear zones
        scenario, origin = add_random_fields(scenario, fields)
        check_scenario(scenario)
    except ScenarioError as err:
        path = err.path
        for prefix, field_path in origin.items():
            if path[: len(prefix)] == prefix:
                path = field_path
        line = locator.line_of(path) or 1
        raise err.located(source, line, path) from None
    return scenario


def load_scenario_file(path: str | Path, *, seed: int | None = None) -> Scenario:
    """Read, parse and check the scenario file at ``path`` (see :func:`parse_scenario_text`)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ScenarioError(f"cannot read scenario file: {err}", source=str(path)) from None
    return parse_scenario_text(text, str(path), seed=seed)
