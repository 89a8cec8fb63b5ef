"""The fleet as Foxglove's standard messages: a 3D scene, frames and scans.

:class:`SceneStream` turns fleet messages (``swarmlink.messages``) into Foxglove
messages (``foxglove.messages``), each on a Foxglove topic:

- ``/scene`` (``foxglove.SceneUpdate``): every robot's footprint box with its heading, its
  id, its safety distance as a ring, and its published plan as a line, and the moving
  obstacles where they are now (from the scenario's kinematics at the fleet's sim time),
  in one update every ``scene_period_s``; the world's walls, boxes and cylinders and each
  robot's goal every ``static_period_s``, so a viewer that connects late sees them.
- ``/tf`` (``foxglove.FrameTransforms``): ``world`` -> ``<robot id>`` from each RobotState.
- ``/<robot id>/scan`` (``foxglove.LaserScan``): the scan in the robot's frame.
- ``/<robot id>/status`` (JSON): the AgentStatus fields (formation error, h, filter
  activity, solve times, deadlocks), for Foxglove's plot panels.

World frame ``world`` (x east, y north, m); robot frames are body frames (x forward).
Timestamps are the caller's clock (ns), the same as the messages' log times, so a
recording's raw and Foxglove channels share one timeline.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

from foxglove import messages as fm

from scenarios.geometry import goal_positions
from scenarios.model import ROBOT_FOOTPRINTS, Scenario
from simhost.world import moving_obstacle_xy
from swarmlink.messages import AgentStatus, Plan, RobotState, Scan, WorldStatus

WORLD_FRAME = "world"
SCENE_TOPIC = "/scene"
TF_TOPIC = "/tf"
FOXGLOVE_TYPES = (fm.SceneUpdate, fm.FrameTransforms, fm.LaserScan)
"""The Foxglove message types the stream emits (besides the JSON status)."""
SCENE_INPUTS = (RobotState, Scan, Plan, AgentStatus, WorldStatus)
"""The fleet message types the stream reads."""

STATUS_FIELDS = ("sim_time_s", "formation_error_m", "h", "filter_active", "correction", "deadlock",
                 "deadlocks_detected", "deadlocks_resolved", "mpc_solve_ms", "filter_ms",
                 "control_step_ms", "neighbours", "at_goal")
STATUS_SCHEMA = {
    "type": "object",
    "properties": {name: {"type": "boolean" if name in ("filter_active", "deadlock", "at_goal") else "number"}
                   for name in STATUS_FIELDS} | {"robot_id": {"type": "string"}},
}
"""JSON Schema of the ``/<robot id>/status`` messages."""
STATUS_SCHEMA_NAME = "swarm.StatusSeries"

_ROBOT_COLOUR = fm.Color(r=0.95, g=0.55, b=0.1, a=0.9)
_RING_COLOUR = fm.Color(r=0.95, g=0.3, b=0.2, a=0.6)
_PLAN_COLOUR = fm.Color(r=0.2, g=0.6, b=1.0, a=0.9)
_OBSTACLE_COLOUR = fm.Color(r=0.55, g=0.55, b=0.6, a=0.9)
_MOVING_COLOUR = fm.Color(r=0.85, g=0.2, b=0.6, a=0.9)
_GOAL_COLOUR = fm.Color(r=0.2, g=0.8, b=0.3, a=0.7)
_TEXT_COLOUR = fm.Color(r=1.0, g=1.0, b=1.0, a=1.0)
_RING_SEGMENTS = 32
_BODY_HEIGHT_M = 0.15


def status_topic(robot_id: str) -> str:
    return f"/{robot_id}/status"


def scan_topic(robot_id: str) -> str:
    return f"/{robot_id}/scan"


def _timestamp(time_ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=time_ns // 1_000_000_000, nsec=time_ns % 1_000_000_000)


def _yaw_quaternion(yaw: float) -> fm.Quaternion:
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=_yaw_quaternion(yaw))


def _entity(entity_id: str, time_ns: int, frame: str = WORLD_FRAME, **primitives: Any) -> fm.SceneEntity:
    return fm.SceneEntity(timestamp=_timestamp(time_ns), frame_id=frame, id=entity_id, **primitives)


@functools.lru_cache(maxsize=4)
def _ring(radius: float, z: float) -> tuple[fm.Point3, ...]:
    """A closed circle about the origin (the same for every robot: computed once)."""
    return tuple(fm.Point3(x=radius * math.cos(a), y=radius * math.sin(a), z=z)
                 for a in (2 * math.pi * k / _RING_SEGMENTS for k in range(_RING_SEGMENTS + 1)))


@dataclass(frozen=True)
class Emitted:
    """One Foxglove message: ``topic``, the message (a ``foxglove.messages`` object, or a
    dict for JSON topics) and its time (ns, the caller's clock)."""

    topic: str
    message: Any
    time_ns: int


class SceneStream:
    """Fleet messages in, Foxglove messages out. ``scenario`` (optional) gives the static
    world, goals, robot types and the safety distance; without it only what the fleet
    publishes is drawn."""

    def __init__(self, scenario: Scenario | None = None, scene_period_s: float = 0.1,
                 static_period_s: float = 1.0) -> None:
        self.scenario = scenario
        self.scene_period_ns = int(scene_period_s * 1e9)
        self.static_period_ns = int(static_period_s * 1e9)
        self._scene_sent_ns: int | None = None
        self._static_sent_ns: int | None = None
        self._types = {r.id: r.type for r in scenario.robots} if scenario is not None else {}
        self._robots: dict[str, RobotState] = {}
        self._plans: dict[str, Plan] = {}
        self._sim_time_s = 0.0

    def feed(self, message: Any, time_ns: int) -> list[Emitted]:
        """The Foxglove messages due after one fleet message received at ``time_ns``: its
        own (a frame, a scan, a status), and the scene when one is due (every robot, plan
        and moving obstacle every ``scene_period_s``; the static world every
        ``static_period_s``)."""
        out: list[Emitted] = []
        if isinstance(message, RobotState):
            self._robots[message.robot_id] = message
            self._sim_time_s = max(self._sim_time_s, message.sim_time_s)
            out.append(Emitted(TF_TOPIC, fm.FrameTransforms(transforms=[self.transform(message, time_ns)]), time_ns))
        elif isinstance(message, Plan) and message.states:
            self._plans[message.robot_id] = message
        elif isinstance(message, Scan):
            out.append(Emitted(scan_topic(message.robot_id), self.laser_scan(message, time_ns), time_ns))
        elif isinstance(message, AgentStatus):
            out.append(Emitted(status_topic(message.robot_id), self.status(message), time_ns))
        elif isinstance(message, WorldStatus):
            self._sim_time_s = max(self._sim_time_s, message.sim_time_s)
        if self._static_sent_ns is None or time_ns - self._static_sent_ns >= self.static_period_ns:
            static = self.static_entities(time_ns)
            if static:
                self._static_sent_ns = time_ns
                out.append(Emitted(SCENE_TOPIC, fm.SceneUpdate(entities=static), time_ns))
        if self._robots and (self._scene_sent_ns is None or time_ns - self._scene_sent_ns >= self.scene_period_ns):
            self._scene_sent_ns = time_ns
            out.append(Emitted(SCENE_TOPIC, fm.SceneUpdate(entities=self.dynamic_entities(time_ns)), time_ns))
        return out

    def dynamic_entities(self, time_ns: int) -> list[fm.SceneEntity]:
        """Every robot heard, its latest plan, and the moving obstacles now."""
        entities = [self.robot_entity(self._robots[r], time_ns) for r in sorted(self._robots)]
        entities += [self.plan_entity(self._plans[r], time_ns) for r in sorted(self._plans)]
        return entities + self.moving_entities(time_ns)

    # -- robots
    def transform(self, state: RobotState, time_ns: int) -> fm.FrameTransform:
        w, x, y, z = state.quaternion
        px, py, pz = state.position
        return fm.FrameTransform(
            timestamp=_timestamp(time_ns), parent_frame_id=WORLD_FRAME, child_frame_id=state.robot_id,
            translation=fm.Vector3(x=px, y=py, z=pz), rotation=fm.Quaternion(x=x, y=y, z=z, w=w),
        )

    def robot_entity(self, state: RobotState, time_ns: int) -> fm.SceneEntity:
        """The robot's footprint box (legs included) at its pose and heading, its id above
        it, and its safety distance as a ring about its centre (radius: half the
        scenario's robot-robot safety distance, so two rings touch at that distance)."""
        px, py, _ = state.position
        yaw = state.rpy[2]
        fp = ROBOT_FOOTPRINTS.get(self._types.get(state.robot_id, "xg"), ROBOT_FOOTPRINTS["xg"])
        length, width = fp.front + fp.rear, 2 * fp.half_width
        ahead = (fp.front - fp.rear) / 2  # the box centre lies ahead of the trunk centre
        body = fm.CubePrimitive(
            pose=_pose(px + ahead * math.cos(yaw), py + ahead * math.sin(yaw), _BODY_HEIGHT_M, yaw),
            size=fm.Vector3(x=length, y=width, z=2 * _BODY_HEIGHT_M), color=_ROBOT_COLOUR,
        )
        label = fm.TextPrimitive(pose=_pose(px, py, 0.6), billboard=True, font_size=14.0, scale_invariant=True,
                                 color=_TEXT_COLOUR, text=state.robot_id)
        lines = []
        if self.scenario is not None:
            ring = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=_pose(px, py), thickness=0.02,
                                    points=list(_ring(self.scenario.safety_distance_m / 2, 0.02)), color=_RING_COLOUR)
            lines.append(ring)
        return _entity(f"robot/{state.robot_id}", time_ns, cubes=[body], texts=[label], lines=lines,
                       metadata=[fm.KeyValuePair(key="mode", value=state.mode)])

    def plan_entity(self, plan: Plan, time_ns: int) -> fm.SceneEntity:
        points = [fm.Point3(x=s[0], y=s[1], z=0.05) for s in plan.states]
        line = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=_pose(0.0, 0.0), thickness=0.03,
                                points=points, color=_PLAN_COLOUR)
        return _entity(f"plan/{plan.robot_id}", time_ns, lines=[line])

    def laser_scan(self, scan: Scan, time_ns: int) -> fm.LaserScan:
        n = len(scan.ranges)
        return fm.LaserScan(
            timestamp=_timestamp(time_ns), frame_id=scan.robot_id, pose=_pose(0.0, 0.0),
            start_angle=scan.angle_min, end_angle=scan.angle_min + scan.angle_increment * max(n - 1, 0),
            ranges=list(scan.ranges),
        )

    @staticmethod
    def status(status: AgentStatus) -> dict[str, Any]:
        return {"robot_id": status.robot_id} | {name: getattr(status, name) for name in STATUS_FIELDS}

    # -- the world
    def static_entities(self, time_ns: int) -> list[fm.SceneEntity]:
        """Walls, boxes, cylinders and goals of the scenario (none without one)."""
        if self.scenario is None:
            return []
        world = self.scenario.world
        entities = []
        cubes = [fm.CubePrimitive(pose=_pose(b.centre[0], b.centre[1], b.height / 2, b.yaw),
                                  size=fm.Vector3(x=2 * b.half_size[0], y=2 * b.half_size[1], z=b.height),
                                  color=_OBSTACLE_COLOUR) for b in world.boxes]
        if world.walls:
            (sx, sy), (ox, oy), t = world.size, world.origin, world.wall_thickness
            for cx, cy, lx, ly in ((ox, oy + (sy + t) / 2, sx + 2 * t, t), (ox, oy - (sy + t) / 2, sx + 2 * t, t),
                                   (ox + (sx + t) / 2, oy, t, sy), (ox - (sx + t) / 2, oy, t, sy)):
                cubes.append(fm.CubePrimitive(pose=_pose(cx, cy, world.wall_height / 2),
                                              size=fm.Vector3(x=lx, y=ly, z=world.wall_height), color=_OBSTACLE_COLOUR))
        cylinders = [fm.CylinderPrimitive(pose=_pose(c.centre[0], c.centre[1], c.height / 2),
                                          size=fm.Vector3(x=2 * c.radius, y=2 * c.radius, z=c.height),
                                          bottom_scale=1.0, top_scale=1.0, color=_OBSTACLE_COLOUR)
                     for c in world.cylinders]
        entities.append(_entity("world/obstacles", time_ns, cubes=cubes, cylinders=cylinders))
        goals = [fm.SpherePrimitive(pose=_pose(g[0], g[1], 0.05), size=fm.Vector3(x=0.15, y=0.15, z=0.15),
                                    color=_GOAL_COLOUR) for g in goal_positions(self.scenario).values()]
        if goals:
            entities.append(_entity("world/goals", time_ns, spheres=goals))
        return entities

    def moving_entities(self, time_ns: int) -> list[fm.SceneEntity]:
        """The moving obstacles where the scenario's kinematics put them at the fleet's
        latest sim time."""
        if self.scenario is None or not self.scenario.world.moving:
            return []
        cubes, cylinders = [], []
        for mob in self.scenario.world.moving:
            x, y = moving_obstacle_xy(mob, self._sim_time_s)
            if mob.shape == "box":
                cubes.append(fm.CubePrimitive(pose=_pose(x, y, mob.height / 2),
                                              size=fm.Vector3(x=2 * mob.half_size[0], y=2 * mob.half_size[1],
                                                              z=mob.height), color=_MOVING_COLOUR))
            else:
                cylinders.append(fm.CylinderPrimitive(pose=_pose(x, y, mob.height / 2),
                                                      size=fm.Vector3(x=2 * mob.radius, y=2 * mob.radius, z=mob.height),
                                                      bottom_scale=1.0, top_scale=1.0, color=_MOVING_COLOUR))
        return [_entity("world/moving", time_ns, cubes=cubes, cylinders=cylinders)]


def schema_of(message_type: type) -> tuple[str, str, bytes]:
    """(name, encoding, data) of a Foxglove message type's schema (protobuf)."""
    schema = message_type.get_schema()
    return schema.name, schema.encoding, bytes(schema.data)

