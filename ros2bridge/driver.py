"""``swarm driver ros2``: one ROS 2 robot behind our robot interface.

A :class:`simhost.driver.RobotDriver` (command validation, limits, the 0.5 s command
watchdog, the optional protective stop, liveliness, publishing) whose robot is a ROS 2
robot in namespace ``NS`` (default ``/<robot id>``):

- commands go out as ``geometry_msgs/Twist`` on ``NS/cmd_vel`` (reliable) at the driver's
  rate, 50 Hz; with no fresh agent command it is a zero twist (``convert.twist_from_command``
  says what each mode becomes); a zero twist also goes out when the driver closes;
- ``nav_msgs/Odometry`` on ``NS/odom`` (best effort) becomes our RobotState in the world
  frame through the robot's fixed map→odom ``frame_offset``; odometry older than
  ``odom_timeout_s`` is a robot error (``ERROR_DRIVER``, last pose, zero velocity), never
  republished as fresh, and the agent treats such a state as stale (it commands a stop);
- ``sensor_msgs/LaserScan`` on ``NS/scan`` (best effort), any angles and count, becomes our
  Scan in ``scan_layout`` (REP-117 ranges, see :mod:`ros2bridge.convert`).

A malformed or non-finite ROS message is dropped and counted by reason (``dropped``); the
driver carries on. Times on our messages are the driver's monotonic clock at receipt, the
clock its watchdog and protective stop run on (ROS header stamps come from the robot's
clock, which may be unset or skewed).
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

from ros2bridge.convert import (FrameOffset, LaserScanFields, MalformedMessage, OdometryFields, ScanLayout,
                                scan_from_laserscan, state_from_odometry, twist_from_command)
from ros2bridge.node import RosNode, command_qos, sensor_qos
from simhost.driver import DriverConfig, RobotDriver
from simhost.protective_stop import Footprint
from swarmlink import LinkConfig, Session
from swarmlink.lifecycle import stop_on_signals
from swarmlink.messages import ERROR_DRIVER, RobotState, Scan

log = logging.getLogger(__name__)

ERROR_STATE_PERIOD_S = 0.1  # how often a stale-odometry error state goes out
ENV_NAMESPACE = "SWARM_ROS2_NAMESPACE"
ENV_FRAME_OFFSET = "SWARM_ROS2_FRAME_OFFSET"  # "x,y,yaw" m, m, rad


def ros_name(text: str) -> str:
    """``text`` as a ROS node name part: ROS names take letters, digits and ``_`` only."""
    return "".join(ch if ch.isalnum() or ch == "_" else "_" for ch in text)


def default_namespace(robot_id: str) -> str:
    """``/<robot id>``, where ``swarm sim --ros2`` puts each robot's topics."""
    return "/" + ros_name(robot_id)


@dataclass(frozen=True)
class Ros2DriverConfig:
    """One ROS 2 robot's driver. ``namespace``: its topics' ROS namespace (None:
    ``/<robot id>``; ``/`` for a robot with bare ``/cmd_vel``, ``/odom``, ``/scan``).
    ``frame_offset``: map→odom, the odom frame's pose in the world frame (m, m, rad).
    ``rate_hz``: driver cycle (commands out, states published). ``odom_timeout_s``:
    odometry older than this is a robot error. ``scan_layout``: our scan's layout.
    ``domain_id``: ROS domain (None: ``ROS_DOMAIN_ID``). ``footprint``: the robot's
    plan-view extent about the scan origin, for the protective stop. ``results_path``:
    write the driver's counts as JSON at exit."""

    robot_id: str
    link: LinkConfig = field(default_factory=LinkConfig)
    namespace: str | None = None
    frame_offset: FrameOffset = FrameOffset()
    rate_hz: float = 50.0
    odom_timeout_s: float = 0.3
    scan_layout: ScanLayout = ScanLayout()
    driver: DriverConfig = field(default_factory=DriverConfig)
    domain_id: int | None = None
    footprint: Footprint | None = None
    results_path: Path | None = None

    def __post_init__(self) -> None:
        if not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz}")
        if not self.odom_timeout_s > 0:
            raise ValueError(f"odom_timeout_s must be positive, got {self.odom_timeout_s}")

    @property
    def ros_namespace(self) -> str:
        return self.namespace if self.namespace is not None else default_namespace(self.robot_id)


def resolve_config(robot_id: str, link: LinkConfig, *, file_namespace: str | None = None,
                   file_frame_offset: FrameOffset | None = None, namespace: str | None = None,
                   frame_offset: FrameOffset | None = None, env: Mapping[str, str] = os.environ,
                   **rest: Any) -> Ros2DriverConfig:
    """The driver's config, each setting from the first that gives it: the command line
    (``namespace``, ``frame_offset``), the environment (``SWARM_ROS2_NAMESPACE``,
    ``SWARM_ROS2_FRAME_OFFSET``), the fleet file (``file_*``), the defaults. ``rest``:
    further Ros2DriverConfig fields."""
    env_offset = FrameOffset.parse(env[ENV_FRAME_OFFSET]) if env.get(ENV_FRAME_OFFSET) else None
    chosen_namespace = next((v for v in (namespace, env.get(ENV_NAMESPACE) or None, file_namespace) if v is not None),
                            None)
    chosen_offset = next((v for v in (frame_offset, env_offset, file_frame_offset) if v is not None), FrameOffset())
    return Ros2DriverConfig(robot_id=robot_id, link=link, namespace=chosen_namespace, frame_offset=chosen_offset,
                            **rest)


def parse_footprint(text: str) -> Footprint:
    """``"front,rear,half_width"`` (m about the scan origin) as a Footprint; ValueError otherwise."""
    try:
        front, rear, half_width = (float(p) for p in text.split(","))
    except ValueError:
        raise ValueError(f"footprint expects FRONT,REAR,HALF_WIDTH in m, got {text!r}") from None
    return Footprint(front, rear, half_width)


def odometry_fields(msg: Any) -> OdometryFields:
    """The fields we use of a ``nav_msgs/Odometry``."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    v, w = msg.twist.twist.linear, msg.twist.twist.angular
    return OdometryFields((p.x, p.y, p.z), (q.x, q.y, q.z, q.w), (v.x, v.y, v.z), (w.x, w.y, w.z))


def laserscan_fields(msg: Any) -> LaserScanFields:
    """The fields we use of a ``sensor_msgs/LaserScan``."""
    return LaserScanFields(msg.angle_min, msg.angle_max, msg.angle_increment, msg.range_min, msg.range_max,
                           msg.ranges)


class Ros2RobotDriver(RobotDriver):
    """The driver of one ROS 2 robot; ``ros`` its node, ``session`` the fleet's; a context
    manager. Call :meth:`step` once per cycle; :meth:`close` sends the robot a last zero
    twist and removes the driver's ROS publisher and subscriptions from the node."""

    def __init__(self, session: Session, ros: RosNode, config: Ros2DriverConfig) -> None:
        from geometry_msgs.msg import Twist
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import LaserScan

        self.ros_config = config
        self._ros = ros
        self._twist_type = Twist
        self._input_lock = threading.Lock()
        self._state: RobotState | None = None  # newest odometry as our state, world frame
        self._state_seq = 0
        self._published_seq = 0
        self._scan: Scan | None = None  # newest scan not yet published
        self._mode = "stand"
        self._last_error_state = -math.inf
        self._odom_stale = False
        self.dropped: Counter[str] = Counter()  # ROS messages dropped, by reason
        self.discarded_beams = 0  # single ranges discarded by REP-117 (NaN, out of range)
        self.received: Counter[str] = Counter()  # ROS messages taken, by topic
        self.stale_odometry = 0  # times the odometry went stale
        self.twists = 0
        node = ros.node
        self._twist_pub = node.create_publisher(Twist, "cmd_vel", command_qos())
        self._subs = [node.create_subscription(Odometry, "odom", self._on_odom, sensor_qos()),
                      node.create_subscription(LaserScan, "scan", self._on_scan, sensor_qos())]
        super().__init__(session, config.robot_id, clock=time.monotonic, config=config.driver,
                         footprint=config.footprint)
        log.info("%s: ROS 2 robot on %s/{cmd_vel,odom,scan}, odom frame at %s in the world",
                 config.robot_id, node.get_namespace().rstrip("/"), config.frame_offset)

    # ------------------------------------------------ ROS inputs (spin thread)
    def _on_odom(self, msg: Any) -> None:
        now = self._clock()
        try:
            state = state_from_odometry(odometry_fields(msg), self.ros_config.frame_offset, self.robot_id, now,
                                        mode=self._mode)
        except MalformedMessage as err:
            self._drop(err)
            return
        with self._input_lock:
            self._state = state
            self._state_seq += 1
        self.received["odom"] += 1

    def _on_scan(self, msg: Any) -> None:
        try:
            scan, discarded = scan_from_laserscan(laserscan_fields(msg), self.ros_config.scan_layout, self.robot_id,
                                                  self._clock())
        except MalformedMessage as err:
            self._drop(err)
            return
        with self._input_lock:
            self._scan = scan
            self.discarded_beams += discarded
        self.received["scan"] += 1

    def _drop(self, err: MalformedMessage) -> None:
        with self._input_lock:
            self.dropped[err.reason] += 1
            first = self.dropped[err.reason] == 1
        (log.warning if first else log.debug)("%s: dropped a ROS message (%s)", self.robot_id, err)

    # ------------------------------------------------ the RobotDriver interface
    def read_state(self) -> RobotState:
        """The newest odometry in the world frame; past ``odom_timeout_s`` the last pose
        with zero velocity and ``ERROR_DRIVER``, stamped with the odometry's own time."""
        with self._input_lock:
            state = self._state
        if state is None:
            raise LookupError("no odometry yet")
        if self._clock() - state.sim_time_s > self.ros_config.odom_timeout_s:
            return replace(state, error=ERROR_DRIVER, mode="stand", body_velocity=(0.0, 0.0, 0.0), yaw_rate=0.0)
        return state

    def read_scan(self) -> Scan | None:
        with self._input_lock:
            scan, self._scan = self._scan, None
        return scan

    def send_velocity(self, mode: str, vx: float, vy: float, wz: float) -> None:
        linear_x, linear_y, angular_z = twist_from_command(mode, vx, vy, wz)
        msg = self._twist_type()
        msg.linear.x, msg.linear.y, msg.angular.z = linear_x, linear_y, angular_z
        self._twist_pub.publish(msg)
        self._mode = "walk" if mode == "walk" else "stand"
        self.twists += 1

    # ------------------------------------------------ the cycle
    def step(self) -> None:
        """Command the robot (newest command or, past the watchdog, a zero twist), then
        publish new odometry as state (or the error state while it is stale) and a new scan."""
        self.service()
        with self._input_lock:
            state, seq = self._state, self._state_seq
        if state is not None:
            now = self._clock()
            stale = now - state.sim_time_s > self.ros_config.odom_timeout_s
            if stale != self._odom_stale:
                self._odom_stale = stale
                if stale:
                    self.stale_odometry += 1
                    log.warning("%s: odometry stale (none for %.2f s): reporting a robot error", self.robot_id,
                                self.ros_config.odom_timeout_s)
                else:
                    log.info("%s: odometry back", self.robot_id)
            if seq != self._published_seq and not stale:
                self._published_seq = seq
                self.publish_state()
            elif stale and now - self._last_error_state >= ERROR_STATE_PERIOD_S:
                self._last_error_state = now
                self.publish_state()
        self.publish_scan()

    def run(self, stop: threading.Event) -> None:
        """:meth:`step` at ``rate_hz`` until ``stop``."""
        period = 1.0 / self.ros_config.rate_hz
        next_t = time.monotonic()
        while not stop.is_set():
            self.step()
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # overran a whole cycle: resynchronise rather than burst
                next_t = time.monotonic()
            stop.wait(max(0.0, delay))

    def __enter__(self) -> "Ros2RobotDriver":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """A last zero twist, so a robot without its own cmd_vel timeout stops (idempotent)."""
        if self._subs is None:
            return
        self.send_velocity("stand", 0.0, 0.0, 0.0)
        node = self._ros.node
        for sub in self._subs:
            node.destroy_subscription(sub)
        node.destroy_publisher(self._twist_pub)
        self._subs = None

    def results(self) -> dict:
        with self._input_lock:
            dropped = dict(self.dropped)
            discarded = self.discarded_beams
        return {
            "robot": self.robot_id,
            "namespace": self._ros.node.get_namespace(),
            "frame_offset": [self.ros_config.frame_offset.x, self.ros_config.frame_offset.y,
                             self.ros_config.frame_offset.yaw],
            "received": dict(self.received),
            "dropped": dropped,
            "discarded_beams": discarded,
            "stale_odometry": self.stale_odometry,
            "twists": self.twists,
            "commands": {"accepted": self.accepted, "commanders": self.commanders, "clamped": self.clamped},
            "rejected": self.rejected_counts(),
            "protective_stops": self.protective_stops,
        }


def main(config: Ros2DriverConfig, stop: threading.Event | None = None) -> dict:
    """Bridge the robot until ``stop`` or SIGTERM/SIGINT (in the main thread); returns
    (and writes to ``results_path``) the driver's counts."""
    stop = stop or threading.Event()
    stop_on_signals(stop)
    node_name = f"swarm_driver_{ros_name(config.robot_id)}"
    try:
        ros = RosNode(node_name, config.ros_namespace, config.domain_id)
    except Exception as err:  # rclpy's invalid-namespace errors and the like
        raise ValueError(f"cannot start the ROS 2 node (namespace {config.ros_namespace!r}): {err}") from None
    with ros, Session(config.link, f"ros2-driver-{config.robot_id}") as session:
        with Ros2RobotDriver(session, ros, config) as driver:
            driver.run(stop)
        results = driver.results()
    log.info("%s: driver done: %s", config.robot_id, results)
    if config.results_path is not None:
        Path(config.results_path).parent.mkdir(parents=True, exist_ok=True)
        Path(config.results_path).write_text(json.dumps(results, indent=2) + "\n")
    return results
