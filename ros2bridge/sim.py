"""``swarm sim --ros2``: every simulated robot presented as a ROS 2 robot.

Robot ``<id>`` subscribes ``/<id>/cmd_vel`` (``geometry_msgs/Twist``, reliable) and
publishes ``/<id>/odom`` (``nav_msgs/Odometry``) and ``/<id>/scan``
(``sensor_msgs/LaserScan``), both best effort, as a ROS 2 base does; the robot topics of
our own fleet (``robots/<id>/*``) are left to ``swarm driver ros2``. The simulator keeps
its Zenoh session for the ground truth (``world/status``, ``world/events``) and for
waiting on the fleet's agents.

Frames: a robot's odometry starts where it starts (REP-105: the odom frame is the start
pose), so the driver of robot ``<id>`` needs ``--frame-offset`` = its start pose in the
scenario, ``x,y,yaw`` (:func:`start_offset`); frame ids are ``<id>/odom`` and
``<id>/base_link``. A twist is taken as ``walk`` at that velocity (clamped to the robot's
limits), an all-zero twist as ``stand``; with no twist for ``cmd_vel_timeout_s`` the robot
stands, as ROS bases do. A non-finite twist is dropped and counted (``rejected``).
Stamps are the node's clock (wall time), which ROS tools expect.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from typing import Any

from ros2bridge.convert import FrameOffset, laserscan_from_scan, odometry_from_state, start_offset
from ros2bridge.driver import default_namespace
from ros2bridge.node import RosNode, command_qos, sensor_qos
from simhost.driver import CommandLimits, clamp_velocity
from simhost.host import SimConfig, SimRobotReader
from simhost.host import main as sim_main
from simhost.scan import ScanConfig
from simhost.world import World

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimRosConfig:
    """``cmd_vel_timeout_s``: sim seconds without a twist before the robot stands.
    ``limits``: the robot's own clamp on twists. ``range_min``: the LiDAR's, m."""

    cmd_vel_timeout_s: float = 0.5
    limits: CommandLimits = CommandLimits()
    range_min: float = ScanConfig().range_min


class SimRosRobot:
    """One simulated robot as a ROS 2 robot, with what the simulator reads of a driver
    (``service``, ``publish_state``, ``publish_scan``, counts)."""

    def __init__(self, ros: RosNode, world: World, robot_id: str, offset: FrameOffset, config: SimRosConfig) -> None:
        from geometry_msgs.msg import Twist
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import LaserScan

        self.robot_id = robot_id
        self._ros = ros
        self._world = world
        self._reader = SimRobotReader(world, robot_id)
        self._offset = offset
        self._config = config
        self._odometry, self._laserscan = Odometry, LaserScan
        self._lock = threading.Lock()
        self._twist: tuple[float, float, float, float] | None = None  # (vx, vy, wz, sim time received)
        self._standing = True
        self.rejected: dict[str, int] = {}
        self.accepted = 0
        self.clamped = 0
        self.commanders = 0  # ROS has no command streams to tell apart
        self.protective_stop = None  # the simulated ROS robot has none (the driver may)
        self.protective_stops = 0
        ns = default_namespace(robot_id)
        self._frame = ns.lstrip("/")
        node = ros.node
        self._subscription = node.create_subscription(Twist, f"{ns}/cmd_vel", self._on_twist, command_qos())
        self._odom_pub = node.create_publisher(Odometry, f"{ns}/odom", sensor_qos())
        self._scan_pub = node.create_publisher(LaserScan, f"{ns}/scan", sensor_qos())

    def _on_twist(self, msg: Any) -> None:
        values = (msg.linear.x, msg.linear.y, msg.angular.z)
        if not all(math.isfinite(v) for v in values):
            with self._lock:
                self.rejected["non_finite"] = self.rejected.get("non_finite", 0) + 1
            return
        vx, vy, wz, clamped = clamp_velocity(*values, self._config.limits)
        with self._lock:
            self._twist = (vx, vy, wz, self._world.time)
            self.accepted += 1
            self.clamped += clamped

    def latest_command(self) -> None:
        return None  # lockstep is not for ROS robots

    def rejected_counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self.rejected)

    def service(self) -> None:
        """Walk at the newest twist, or stand: zero twist, or none for the timeout."""
        with self._lock:
            twist = self._twist
        fresh = twist is not None and self._world.time - twist[3] < self._config.cmd_vel_timeout_s
        if not fresh or twist[:3] == (0.0, 0.0, 0.0):
            if not self._standing and not fresh:
                log.info("%s: no cmd_vel for %.2f s, standing", self.robot_id, self._config.cmd_vel_timeout_s)
            self._standing = True
            self._world.set_command(self.robot_id, "stand", 0.0, 0.0, 0.0)
            return
        self._standing = False
        self._world.set_command(self.robot_id, "walk", *twist[:3])

    def publish_state(self) -> None:
        odom = odometry_from_state(self._reader.state(), self._offset)
        msg = self._odometry()
        msg.header.stamp = self._ros.now_msg()
        msg.header.frame_id, msg.child_frame_id = f"{self._frame}/odom", f"{self._frame}/base_link"
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        p.x, p.y, p.z = odom.position
        q.x, q.y, q.z, q.w = odom.orientation
        v, w = msg.twist.twist.linear, msg.twist.twist.angular
        v.x, v.y, v.z = odom.linear
        w.x, w.y, w.z = odom.angular
        self._odom_pub.publish(msg)

    def publish_scan(self) -> None:
        fields = laserscan_from_scan(self._reader.scan(), self._config.range_min)
        msg = self._laserscan()
        msg.header.stamp = self._ros.now_msg()
        msg.header.frame_id = f"{self._frame}/base_link"
        msg.angle_min, msg.angle_max, msg.angle_increment = fields.angle_min, fields.angle_max, fields.angle_increment
        msg.range_min, msg.range_max = fields.range_min, fields.range_max
        msg.ranges = list(fields.ranges)
        self._scan_pub.publish(msg)


def ros_robots(world: World, scenario, config: SimRosConfig = SimRosConfig()) -> tuple[RosNode, dict[str, SimRosRobot]]:
    """The simulator's ROS node (the caller closes it) and every robot of ``world`` on it."""
    ros = RosNode("swarm_sim")
    try:
        robots = {rid: SimRosRobot(ros, world, rid, start_offset(scenario, rid), config) for rid in world.robot_ids}
    except BaseException:
        ros.close()
        raise
    log.info("ROS 2: %d robots on /<id>/{cmd_vel,odom,scan}", len(robots))
    return ros, robots


def main(config: SimConfig, stop: threading.Event | None = None, ros: SimRosConfig = SimRosConfig()) -> dict:
    """``swarm sim --ros2``: :func:`simhost.host.main` with ROS 2 robots; real time only."""
    if config.lockstep:
        raise ValueError("ROS 2 mode runs in real time: --ros2 and --lockstep do not go together")
    if config.driver.protective_stop.enabled:
        raise ValueError("in ROS 2 mode the protective stop is the driver's: give swarm driver ros2 "
                         "--protective-stop, not the simulator")
    return sim_main(config, stop, robots=lambda world: ros_robots(world, config.scenario, ros))
