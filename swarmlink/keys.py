"""The fleet's key space. Every key expression is built here, never by hand elsewhere.

Layout under ``swarm/<fleet>/``::

    robots/<id>/{state,scan,cmd}     robot driver <-> its agent
    agents/<id>/{state,plan,status}  agent -> neighbours, dashboard, recorder
    world/{status,events}            simulator ground truth
    alive/<role>/<id>                liveliness tokens (membership)
"""

from __future__ import annotations

from dataclasses import dataclass

from swarmlink.config import check_name

ROOT = "swarm"
ROBOT_TOPICS = ("state", "scan", "cmd")
AGENT_TOPICS = ("state", "plan", "status")
WORLD_TOPICS = ("status", "events", "tick")
ROLES = ("robot", "agent", "sim", "dash", "recorder", "tool")


@dataclass(frozen=True)
class Keys:
    """Key expressions for one fleet."""

    fleet: str

    def __post_init__(self) -> None:
        check_name("fleet", self.fleet)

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
        if topic not in AGENT_TOPICS:
            raise ValueError(f"unknown agent topic {topic!r}")
        return f"{self.prefix}/agents/*/{topic}"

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


def _id(robot_id: str) -> str:
    return check_name("id", robot_id)


def _role(role: str) -> str:
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r} (valid: {', '.join(ROLES)})")
    return role
