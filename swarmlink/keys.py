"""The fleet's key space. Every key expression is built here, never by hand elsewhere.

Layout under ``swarm/<fleet>/``::

    robots/<id>/{state,scan,cmd}     robot driver <-> its agent
    agents/<id>/{state,plan}/cell/<i>_<j>  agent -> neighbours (spatial), dashboard, recorder
    agents/<id>/status               agent -> dashboard, recorder
    world/{status,events}            simulator ground truth
    alive/<role>/<id>                liveliness tokens (membership)

Spatial topics (``SPATIAL_TOPICS``) carry the cell the sender stands in: the plane (world
frame) is cut into squares of side ``cell_m`` metres, cell (i, j) holding
i·cell_m <= x < (i+1)·cell_m and likewise for y. A neighbour subscribes to the cells near
it, so Zenoh's routing, not every receiver, drops the rest of the fleet. ``cell_m`` 0: no
cells (``agents/<id>/state``), every receiver gets the whole fleet. A key expression
ending in ``/**`` matches both layouts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from swarmlink.config import check_name

ROOT = "swarm"
ROBOT_TOPICS = ("state", "scan", "cmd")
AGENT_TOPICS = ("state", "plan", "status")
WORLD_TOPICS = ("status", "events", "tick")
ROLES = ("robot", "agent", "sim", "dash", "recorder", "tool")
SPATIAL_TOPICS = ("state", "plan")
_CELL = "/cell/"

Cell = tuple[int, int]


@dataclass(frozen=True)
class Keys:
    """Key expressions for one fleet."""

    fleet: str
    cell_m: float = 0.0

    def __post_init__(self) -> None:
        check_name("fleet", self.fleet)
        if not (math.isfinite(self.cell_m) and self.cell_m >= 0.0):
            raise ValueError(f"invalid cell size {self.cell_m!r}: a finite number of metres >= 0")

    @property
    def spatial(self) -> bool:
        """Spatial topics carry the sender's cell."""
        return self.cell_m > 0.0

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.fleet}"

    def everything(self) -> str:
        return f"{self.prefix}/**"

    def robot(self, robot_id: str, topic: str) -> str:
        if topic not in ROBOT_TOPICS:
            raise ValueError(f"unknown robot topic {topic!r} (valid: {', '.join(ROBOT_TOPICS)})")
        return f"{self.prefix}/robots/{_id(robot_id)}/{topic}"

    def agent(self, robot_id: str, topic: str) -> str:
        if topic not in AGENT_TOPICS:
            raise ValueError(f"unknown agent topic {topic!r} (valid: {', '.join(AGENT_TOPICS)})")
        return f"{self.prefix}/agents/{_id(robot_id)}/{topic}"

    def world(self, topic: str) -> str:
        if topic not in WORLD_TOPICS:
            raise ValueError(f"unknown world topic {topic!r} (valid: {', '.join(WORLD_TOPICS)})")
        return f"{self.prefix}/world/{topic}"

    def all_robots(self, topic: str) -> str:
        if topic not in ROBOT_TOPICS:
            raise ValueError(f"unknown robot topic {topic!r}")
        return f"{self.prefix}/robots/*/{topic}"

    def all_agents(self, topic: str) -> str:
        """Every agent's ``topic``, with or without a cell."""
        if topic not in AGENT_TOPICS:
            raise ValueError(f"unknown agent topic {topic!r}")
        return f"{self.prefix}/agents/*/{topic}/**"

    def agent_anywhere(self, robot_id: str, topic: str) -> str:
        """One agent's ``topic`` in whatever cell it stands."""
        return f"{self.agent(robot_id, topic)}/**"

    # --- cells --------------------------------------------------------------------------------
    def cell_of(self, x: float, y: float) -> Cell:
        """The cell holding world point (x, y) m; (0, 0) when not finite or without cells."""
        if not self.spatial or not (math.isfinite(x) and math.isfinite(y)):
            return (0, 0)
        return (math.floor(x / self.cell_m), math.floor(y / self.cell_m))

    def agent_in_cell(self, robot_id: str, topic: str, cell: Cell) -> str:
        """The key an agent publishes spatial ``topic`` on while it stands in ``cell``
        (the plain agent key without cells)."""
        key = self.agent(robot_id, topic)
        return f"{key}{_cell_chunk(topic, cell)}" if self.spatial else key

    def agents_in_cell(self, topic: str, cell: Cell) -> str:
        """Every agent's spatial ``topic`` sent from ``cell``."""
        return f"{self.prefix}/agents/*/{topic}{_cell_chunk(topic, cell)}"

    def cells_within(self, x: float, y: float, radius_m: float) -> frozenset[Cell]:
        """The cells whose square comes within ``radius_m`` of world point (x, y) m."""
        if not self.spatial:
            return frozenset({(0, 0)})
        c = self.cell_m
        ci, cj = self.cell_of(x, y)
        reach = int(math.ceil(radius_m / c)) + 1
        out = set()
        for i in range(ci - reach, ci + reach + 1):
            dx = max(i * c - x, 0.0, x - (i + 1) * c)
            for j in range(cj - reach, cj + reach + 1):
                dy = max(j * c - y, 0.0, y - (j + 1) * c)
                if dx * dx + dy * dy <= radius_m * radius_m:
                    out.add((i, j))
        return frozenset(out)

    def parse_cell(self, key: str) -> Cell | None:
        """The cell of a concrete spatial key, None for a key without one."""
        _, sep, tail = str(key).partition(_CELL)
        if not sep:
            return None
        i, _, j = tail.partition("_")
        try:
            return (int(i), int(j))
        except ValueError:
            return None

    @staticmethod
    def entity(key: str) -> str:
        """A concrete key without its cell: one agent's topic wherever it stands."""
        return key.partition(_CELL)[0]

    def alive(self, role: str, member_id: str) -> str:
        return f"{self.prefix}/alive/{_role(role)}/{_id(member_id)}"

    def alive_all(self, role: str | None = None) -> str:
        return f"{self.prefix}/alive/{_role(role)}/*" if role else f"{self.prefix}/alive/**"

    def parse_id(self, key: str) -> str | None:
        """The robot id in a concrete robots/ or agents/ key of this fleet, else None."""
        parts = str(key).split("/")
        if len(parts) >= 4 and parts[:2] == [ROOT, self.fleet] and parts[2] in ("robots", "agents"):
            return parts[3]
        return None

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        """(role, id) of a liveliness key of this fleet."""
        parts = str(key).split("/")
        if len(parts) == 5 and parts[:3] == [ROOT, self.fleet, "alive"]:
            return parts[3], parts[4]
        return None


def _cell_chunk(topic: str, cell: Cell) -> str:
    """The key suffix of spatial ``topic`` sent from ``cell``."""
    if topic not in SPATIAL_TOPICS:
        raise ValueError(f"agent topic {topic!r} has no cell (spatial: {', '.join(SPATIAL_TOPICS)})")
    return f"{_CELL}{cell[0]}_{cell[1]}"


def _id(robot_id: str) -> str:
    return check_name("id", robot_id)


def _role(role: str) -> str:
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r} (valid: {', '.join(ROLES)})")
    return role
