"""Typed messages of the fleet. Plain frozen dataclasses; the codec validates every field.

Frames: *world* is the fixed arena frame (x, y on the floor, z up, yaw counter-clockwise
from +x). *body* is the robot's frame (x forward, y left, z up). Units: m, rad, s, m/s,
rad/s unless a field says otherwise. Times named ``*_time_s`` are the simulation (or
robot) clock of the sender; the envelope also carries the sender's wall stamp.
"""

from __future__ import annotations

from dataclasses import dataclass

ROBOT_MODES = ("stand", "walk", "damp", "stand-up", "stand-down", "recovery")
ERROR_NONE = 0
ERROR_FALLEN = 1
ERROR_ESTOP = 2
ERROR_DRIVER = 3


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


@dataclass(frozen=True)
class RobotState:
    """Published by a robot driver on ``robots/<id>/state`` (50 Hz).

    position: world m. quaternion: world-from-body (w, x, y, z). rpy: roll, pitch, yaw rad.
    body_velocity: body-frame linear velocity m/s. yaw_rate: rad/s. foot_contacts: FL, FR,
    RL, RR. joint_*: 12 joints (rad, rad/s), hip-thigh-calf per leg in FL, FR, RL, RR order.
    battery: state of charge 0..1. error: ERROR_* code.
    """

    SCHEMA = "swarm.RobotState"
    VERSION = 1

    robot_id: str
    sim_time_s: float
    mode: str
    error: int
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    rpy: tuple[float, float, float]
    body_velocity: tuple[float, float, float]
    yaw_rate: float
    foot_contacts: tuple[bool, ...] = ()
    joint_positions: tuple[float, ...] = ()
    joint_velocities: tuple[float, ...] = ()
    battery: float = 1.0

    def __post_init__(self) -> None:
        _require(self.mode in ROBOT_MODES, f"mode {self.mode!r} not in {ROBOT_MODES}")


@dataclass(frozen=True)
class Scan:
    """Planar 360° range scan on ``robots/<id>/scan`` (10 Hz), body frame.

    Beam k points at ``angle_min + k * angle_increment`` rad; ``ranges`` in m, a beam that
    hits nothing reads ``range_max``.
    """

    SCHEMA = "swarm.Scan"
    VERSION = 1

    robot_id: str
    sim_time_s: float
    angle_min: float
    angle_increment: float
    range_max: float
    ranges: tuple[float, ...]

    def __post_init__(self) -> None:
        _require(self.range_max > 0, "range_max must be positive")
        _require(all(0.0 <= r <= self.range_max for r in self.ranges), "ranges outside [0, range_max]")


@dataclass(frozen=True)
class Command:
    """Velocity command on ``robots/<id>/cmd``: body-frame vx, vy (m/s), yaw rate wz (rad/s).

    ``tick``: the lockstep tick this answers (-1 in real time). The driver clamps to its
    limits; the codec has already rejected NaN/inf.
    """

    SCHEMA = "swarm.Command"
    VERSION = 1

    robot_id: str
    mode: str
    vx: float = 0.0
    vy: float = 0.0
    wz: float = 0.0
    tick: int = -1
    sim_time_s: float = 0.0

    def __post_init__(self) -> None:
        _require(self.mode in ROBOT_MODES, f"mode {self.mode!r} not in {ROBOT_MODES}")


@dataclass(frozen=True)
class AgentState:
    """An agent's planning state on ``agents/<id>/state``, for its neighbours.

    state: (px m, py m, θ rad, v m/s) world frame. velocity: world-frame m/s.
    reference: the formation reference x_r the leader tracks (px, py, θ, v), only set by
    the leader. stale: the agent's own robot data is stale (it is commanding a stop).
    tick: the lockstep tick this state belongs to (-1 in real time).
    """

    SCHEMA = "swarm.AgentState"
    VERSION = 1

    robot_id: str
    sim_time_s: float
    state: tuple[float, float, float, float]
    velocity: tuple[float, float]
    reference: tuple[float, float, float, float] | None = None
    stale: bool = False
    tick: int = -1


@dataclass(frozen=True)
class Plan:
    """Predicted states over the MPC horizon on ``agents/<id>/plan``.

    states[k] = (px, py, θ, v) world frame at ``sim_time_s + k * dt``.
    """

    SCHEMA = "swarm.Plan"
    VERSION = 1

    robot_id: str
    sim_time_s: float
    dt: float
    states: tuple[tuple[float, ...], ...]
    tick: int = -1

    def __post_init__(self) -> None:
        _require(self.dt > 0, "dt must be positive")
        _require(all(len(s) == 4 for s in self.states), "each plan state has 4 entries")


@dataclass(frozen=True)
class AgentStatus:
    """Controller health on ``agents/<id>/status`` (for dashboard and recorder).

    formation_error_m: ‖p − p̂‖. j_clf: the MPC's CLF cost. h: barrier value (≥ 0 safe).
    correction: ‖ǔ − û‖. rejected: dropped-message counts by reason.

    Real time only (agent.timing; 0 / None in lockstep): ``late_ticks`` and
    ``scheduled_ticks`` so far (a tick is late when its command went out more than one
    control period after its scheduled time; skipped ticks count as late);
    ``command_latency_ms``: the age of the robot state this tick's command was computed
    from when the command was published (None: no robot state); ``tick_delay_ms``: the
    command's publish time after the tick's scheduled time. Lockstep only:
    ``neighbour_timeouts``, the ticks so far that went ahead without some neighbour's
    state or plan (the wait for them ran out, ``AgentConfig.neighbour_wait_s``).
    """

    SCHEMA = "swarm.AgentStatus"
    VERSION = 1

    robot_id: str
    sim_time_s: float
    filter: str
    formation_error_m: float
    j_clf: float
    slack: float
    slack_active: bool
    h: float
    filter_active: bool
    correction: float
    deadlock: bool
    deadlocks_detected: int
    deadlocks_resolved: int
    mpc_solve_ms: float
    filter_ms: float
    control_step_ms: float
    neighbours: int = 0
    robot_stale: bool = False
    at_goal: bool = False
    rejected: dict[str, int] | None = None
    late_ticks: int = 0
    scheduled_ticks: int = 0
    command_latency_ms: float | None = None
    tick_delay_ms: float | None = None
    neighbour_timeouts: int = 0


@dataclass(frozen=True)
class WorldStatus:
    """Simulator ground truth on ``world/status``: what the benchmarks score.

    min_separation_m: closest robot centres so far. min_clearance_m: closest robot centre
    to an obstacle surface so far. real_time_factor: sim seconds per wall second.
    protective_stops: driver protective-stop activations so far, summed over robots.
    """

    SCHEMA = "swarm.WorldStatus"
    VERSION = 1

    sim_time_s: float
    tick: int
    robots: int
    collisions: int
    falls: int
    min_separation_m: float
    min_clearance_m: float
    real_time_factor: float
    lockstep: bool = False
    rejected: dict[str, int] | None = None
    protective_stops: int = 0


CONTACT_KINDS = ("robot-robot", "robot-obstacle")
CONTACT_PARTS = ("trunk", "leg")


@dataclass(frozen=True)
class ContactEvent:
    """One contact episode, the simulator's ground truth of a collision, on ``world/events``
    (reliable, sent once, when the episode begins).

    index: the event's number in the run, from 0 (its place in the evaluation's
    ``contact_events``). a: a robot id; b: a robot id or an obstacle's name. kind: one of
    CONTACT_KINDS. position: (x, y) world m of the first contact point. part: the part of
    robot a that touched, one of CONTACT_PARTS (leg: thigh, calf or foot); geom_a, geom_b:
    the two geoms.
    """

    SCHEMA = "swarm.ContactEvent"
    VERSION = 1

    sim_time_s: float
    index: int
    a: str
    b: str
    kind: str
    position: tuple[float, float]
    part: str
    geom_a: str = ""
    geom_b: str = ""

    def __post_init__(self) -> None:
        _require(self.kind in CONTACT_KINDS, f"kind {self.kind!r} not in {CONTACT_KINDS}")
        _require(self.part in CONTACT_PARTS, f"part {self.part!r} not in {CONTACT_PARTS}")


@dataclass(frozen=True)
class Tick:
    """Lockstep clock on ``world/tick``: agents compute the command for ``tick`` now."""

    SCHEMA = "swarm.Tick"
    VERSION = 1

    tick: int
    sim_time_s: float
    dt: float


MESSAGE_TYPES: tuple[type, ...] = (
    RobotState, Scan, Command, AgentState, Plan, AgentStatus, WorldStatus, ContactEvent, Tick,
)
